"""The ``vsmatch`` command line: one click group, one function per command.

Every expected failure is a :class:`VsmatchError`; :class:`VsmatchGroup` is the single place
that turns it into ``error: <message>`` on stderr and the error's exit code. Add a command
by adding a function decorated with ``@main.command()``.
"""
from __future__ import annotations

import io
import json
import sys
from pathlib import Path

import click
import numpy as np

from vsmatch import __version__
from vsmatch.errors import ImageError, InputError, Interrupted, VsmatchError, WeightsError


class VsmatchGroup(click.Group):
    """click group that reports VsmatchError as one line and exits with its code.

    Ctrl-C (KeyboardInterrupt) is one line too, with the conventional exit code 130 (128 +
    SIGINT) instead of click's bare "Aborted!" and 1; batch says how to resume.
    """

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except KeyboardInterrupt:
            click.echo("error: interrupted", err=True)
            ctx.exit(Interrupted.exit_code)
        except Exception as exc:  # noqa: BLE001 - errors.as_known decides what is expected
            from vsmatch.errors import as_known, one_line

            known = as_known(exc)
            if known is None:
                raise  # a bug: keep the traceback
            click.echo(f"error: {one_line(known)}", err=True)
            ctx.exit(known.exit_code)


@click.group(cls=VsmatchGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(version=__version__, prog_name="vsmatch", message="%(prog)s %(version)s")
def main() -> None:
    """vsmatch: relative pose (R, t) of two photos: SIFT -> VSFormer -> E -> R, t.

    The intrinsics K come from a file (--K), else EXIF, else the focal length is estimated from
    the pair. Exit codes: 0 ok, 2 bad option or input file, 3 no pose, 4 some batch pairs
    failed, 130 interrupted (Ctrl-C), 1 other expected failures.
    """


def _names(text: str) -> list[str]:
    """A comma-separated option as its non-empty, stripped names ('' gives [])."""
    return [n.strip() for n in text.split(",") if n.strip()]


def _write_json(path: Path, obj: dict) -> None:
    from vsmatch.files import write_bytes_atomic

    write_bytes_atomic(path, (json.dumps(obj, indent=1) + "\n").encode())


def _write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    from vsmatch.files import write_bytes_atomic

    buf = io.BytesIO()
    np.savez(buf, **arrays)
    write_bytes_atomic(path, buf.getvalue())


def network_options(command=None, *, backend: str = "torch"):
    """The options that choose the network and where it runs (pair, batch, eval, reconstruct).

    ``backend``: the default of --backend. ``pair`` defaults to auto (one pose per process: not
    importing torch is most of its start, vsmatch.runtime.choose_backend); batch and eval keep
    torch, whose thread count their workers fix so that results do not depend on --workers.
    """
    if command is None:
        return lambda cmd: network_options(cmd, backend=backend)
    for option in reversed((
        click.option("--weights", default="default", show_default=True,
                     help="VSFormer weights for the vsformer methods: 'default' or a "
                          ".safetensors/.pth file."),
        click.option("--backend", type=click.Choice(["auto", "torch", "onnx"]), default=backend,
                     show_default=True,
                     help="auto: onnxruntime for float32 .safetensors weights on the CPU when "
                          "the weightless graph fits them (no torch import), else torch."),
        click.option("--onnx", "onnx_file", type=click.Path(path_type=Path), default=None,
                     help="ONNX graph for --backend onnx."),
        click.option("--device", type=click.Choice(["cpu", "cuda"]), default="cpu",
                     show_default=True),
    )):
        command = option(command)
    return command


# = pipeline.DEFAULT_METHOD (a test pins it), spelled out to keep the CLI import light
_DEFAULT_METHOD_NAME = "vsformer+poselib"


def _check_method(ctx: click.Context, param: click.Parameter, value: str | None) -> str | None:
    """--method: an unknown name is a bad option (one line, exit 2), found while the options are
    parsed, before anything loads."""
    if value is not None:
        from vsmatch.pipeline import parse_method

        parse_method(value)  # InputError
    return value


def method_option(command):
    """--method: the estimator (pair, batch, reconstruct)."""
    return click.option(
        "--method", default=None, callback=_check_method,
        help=f"Estimator (default: {_DEFAULT_METHOD_NAME}). One of: ransac, magsac, accurate, "
             "poselib, ratio+X, vsformer, vsformer+X (X one of the first four).")(command)


def ransac_options(command):
    """--prob and --max-iters: OpenCV's RANSAC settings (pair, batch)."""
    for option in reversed((
        click.option("--prob", default=0.999, show_default=True, type=float,
                     help="Confidence of OpenCV's RANSAC/USAC (cv2.findEssentialMat's prob); "
                          "PoseLib does not use it."),
        click.option("--max-iters", default=10000, show_default=True, type=int,
                     help="Iteration limit of OpenCV's RANSAC/USAC (cv2.findEssentialMat's "
                          "maxIters); PoseLib does not use it."),
    )):
        command = option(command)
    return command


def check_network_files(method: str | None, weights: str, backend: str, onnx_file: Path | None,
                        precision: str = "auto", device: str = "cpu") -> None:
    """The network's files and settings, checked before torch or the model loads (a missing
    --weights file otherwise took seconds to report). method None is the default method."""
    if method is not None and not method.strip().lower().startswith("vsformer"):
        return  # classic and ratio methods load no network
    if precision == "bf16" and device != "cpu":
        raise InputError("--precision bf16 is implemented for the CPU only")
    if backend == "auto":  # a weights file (torch, or the weightless graph filled) or a graph
        given_graph = onnx_file is not None or str(weights).endswith(".onnx")
        backend = "onnx" if given_graph else "torch"
    if backend == "torch":
        if weights != "default" and not Path(weights).is_file():
            raise WeightsError(f"weights file not found: {weights}")
        return
    if precision == "bf16":
        raise InputError("--precision bf16 is for the torch backend; the ONNX graph runs in float32")
    path = onnx_file if onnx_file is not None else (weights if str(weights).endswith(".onnx") else None)
    if path is None:
        raise WeightsError("the onnx backend needs an ONNX file: pass --onnx FILE")
    if not Path(path).is_file():
        raise WeightsError(f"ONNX file not found: {path}")


def check_image_files(*paths: Path) -> None:
    """Missing images, reported before anything heavy loads (same words as features.load_image)."""
    for p in paths:
        if not p.exists():
            raise ImageError(f"image not found: {p}")


def precision_option(command):
    """--precision: the network's arithmetic (vsmatch.runtime.precision; pair, batch, eval, reconstruct)."""
    return click.option(
        "--precision", type=click.Choice(["auto", "fp32", "bf16"]), default="auto", show_default=True,
        help="Network arithmetic: fp32, bf16 (bfloat16 matrix products, torch backend), or auto: "
             "bf16 only where the CPU has AMX/AVX512_BF16 and a passed accuracy check is recorded "
             "for these weights, else fp32.")(command)


def max_size_option(command=None, *, default: int = 1024):
    """--max-size: the longer side SIFT runs at (pair, batch, eval, reconstruct, adapt: 1024 =
    features.DEFAULT_MAX_SIZE; dataset: 2048 = training.build.TRAINING_MAX_SIZE; tests pin
    both, spelled out here to keep the CLI import light)."""
    if command is None:
        return lambda cmd: max_size_option(cmd, default=default)
    return click.option(
        "--max-size", default=default, show_default=True, type=click.IntRange(min=0),
        help="Shrink an image whose longer side exceeds PX (cv2.INTER_AREA) before SIFT; "
             "keypoints and K stay in the original pixels. 0: full size.")(command)


def load_pose_file(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth pose file: a 4×4 T_0to1 (16 numbers) or a 3×4 [R | t] (12 numbers).

    x_cam1 = R x_cam0 + t. Returns R (3, 3), t (3,).
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"pose file not found: {p}")
    try:
        text = p.read_text()
        vals = [float(v) for line in text.splitlines()
                for v in line.split("#", 1)[0].replace(",", " ").split()]
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise InputError(f"cannot parse pose file {p}: {exc}") from None
    if len(vals) not in (12, 16):
        raise InputError(f"pose file {p}: expected 12 (3x4) or 16 (4x4) numbers, got {len(vals)}")
    T = np.array(vals[:12]).reshape(3, 4)
    R, t = T[:, :3], T[:, 3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise InputError(f"pose file {p}: the 3x3 part is not a rotation")
    return R, t


@main.command()
@click.argument("img1", type=click.Path(dir_okay=True, path_type=Path))
@click.argument("img2", type=click.Path(dir_okay=True, path_type=Path))
@click.option("--K", "k_file", default=None, type=click.Path(path_type=Path),
              help="Intrinsics of image 1 (and of image 2 unless --K2): 3x3 text, "
                   "'fx fy cx cy [dist]', 3x4 projection, KITTI calib.txt (FILE#P2 picks P2), "
                   "COLMAP cameras.txt (FILE#ID), OpenCV YAML/XML/JSON, ROS camera_info YAML. "
                   "Without it: EXIF, else the focal length estimated from the pair.")
@click.option("--K2", "k2_file", type=click.Path(path_type=Path), default=None,
              help="Intrinsics of image 2 when they differ (alone: image 1 from EXIF/the pair).")
@click.option("--no-exif", is_flag=True,
              help="Without --K: ignore EXIF and estimate the focal length from the pair.")
@method_option
@click.option("--threshold", default=1.0, show_default=True, type=float,
              help="Inlier threshold in pixels (as OpenCV means it).")
@ransac_options
@network_options(backend="auto")
@click.option("--gt", "gt_file", type=click.Path(path_type=Path), default=None,
              help="Ground-truth pose (4x4 T_0to1 or 3x4 R|t) to print the errors against.")
@click.option("--json", "json_out", type=click.Path(path_type=Path), default=None,
              help="Write the result as JSON.")
@click.option("--npz", "npz_out", type=click.Path(path_type=Path), default=None,
              help="Write the result as .npz.")
@click.option("--viz", "viz_out", type=click.Path(path_type=Path), default=None,
              help="Write a picture of the inlier matches, coloured by the network's confidence "
                   "(blue low, red high), with a legend.")
@click.option("--viz-outliers", is_flag=True, help="Also draw the outliers (faint red) in --viz.")
@max_size_option
@precision_option
@click.option("--quiet", "-q", is_flag=True, help="Print nothing but errors (no warnings, no tables).")
def pair(img1: Path, img2: Path, k_file: Path, k2_file: Path | None, method: str | None,
         threshold: float, prob: float, max_iters: int, weights: str, backend: str,
         onnx_file: Path | None, device: str, gt_file: Path | None, json_out: Path | None,
         npz_out: Path | None, viz_out: Path | None, viz_outliers: bool, max_size: int,
         quiet: bool, no_exif: bool = False, precision: str = "auto") -> None:
    """Relative pose of IMG2 with respect to IMG1 (x2 = R x1 + t, |t| = 1)."""
    # Everything that can be checked without reading images or loading the network first.
    if threshold <= 0:
        raise InputError(f"--threshold must be positive, got {threshold}")
    check_image_files(img1, img2)
    for out in (json_out, npz_out, viz_out):
        if out is not None and not out.parent.is_dir():
            raise InputError(f"output folder does not exist: {out.parent}")
    check_network_files(method, weights, backend, onnx_file, precision, device)

    from vsmatch.camera import load_camera, load_cameras
    from vsmatch.geometry import rotation_error_deg, translation_error_deg
    from vsmatch.pipeline import DEFAULT_METHOD, TwoViewEstimator

    method = method or DEFAULT_METHOD
    if k_file is not None:
        cam0, cam1 = load_cameras(k_file, k2_file)
    else:  # None: from EXIF or the pair (pipeline.estimate_with_guesses)
        cam0, cam1 = None, (load_camera(k2_file) if k2_file is not None else None)
    gt = load_pose_file(gt_file) if gt_file is not None else None
    est = TwoViewEstimator(method=method, weights=weights, backend=backend, device=device,
                           threshold=threshold, prob=prob, max_iters=max_iters,
                           onnx=str(onnx_file) if onnx_file else None, max_size=max_size,
                           precision=precision)
    res = est.estimate(img1, img2, cam0, cam1, use_exif=not no_exif)
    for warning in [] if quiet else res.warnings:
        click.echo(f"warning: {warning}", err=True)

    errors = None
    if gt is not None:
        errors = {"rotation_error_deg": rotation_error_deg(res.R, gt[0]),
                  "translation_error_deg": translation_error_deg(res.t, gt[1])}
    if json_out is not None or npz_out is not None:
        doc = res.to_dict()
        doc.update({"image0": str(img1), "image1": str(img2)})
        if errors:
            doc.update(errors)
        if json_out is not None:
            _write_json(json_out, doc)
        if npz_out is not None:
            arrays = res.arrays()
            if errors:
                arrays.update({k: np.array(v) for k, v in errors.items()})
            _write_npz(npz_out, arrays)
    if viz_out is not None:
        from vsmatch.features import load_image
        from vsmatch.pipeline import is_vsformer
        from vsmatch.viz import draw_matches, legend, save_image

        scores = res.scores if is_vsformer(res.method) else None
        max_lines = 150  # a readable picture; the legend says how many are drawn
        canvas = draw_matches(load_image(img1), load_image(img2), res.keypoints0,
                              res.keypoints1, res.matches, res.inliers, max_lines=max_lines,
                              scores=scores, show_outliers=viz_outliers,
                              text=legend(res.method, res.num_inliers, res.num_matches, errors,
                                          shown=min(max_lines, res.num_inliers)))
        save_image(viz_out, canvas)
    if not quiet:
        _print_result(res, errors)


def _print_result(res, errors: dict | None) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console()
    pose = Table(title=f"relative pose ({res.method})", show_header=False)
    for i in range(3):
        pose.add_row(*(f"{v: .6f}" for v in res.R[i]), f"{res.t[i]: .6f}")
    console.print(pose)
    info = Table(show_header=False)
    info.add_row("matches", str(res.num_matches))
    info.add_row("inliers", str(res.num_inliers))
    for i, (K, src) in enumerate(((res.K0, res.K0_source), (res.K1, res.K1_source))):
        if K is not None:
            info.add_row(f"K{i} ({src})", f"fx {K[0, 0]:.2f}  fy {K[1, 1]:.2f}  "
                                          f"cx {K[0, 2]:.2f}  cy {K[1, 2]:.2f}")
    if errors:
        info.add_row("rotation error", f"{errors['rotation_error_deg']:.3f}°")
        info.add_row("translation error", f"{errors['translation_error_deg']:.3f}°")
    console.print(info)
    times = Table(title="time per stage", show_header=True)
    times.add_column("stage")
    times.add_column("seconds", justify="right")
    for k, v in res.timings.items():
        times.add_row(k, f"{v:.3f}")
    console.print(times)


@main.command("eval")
@click.argument("pairs_file", type=click.Path(path_type=Path))
@click.option("--root", required=True, type=click.Path(path_type=Path),
              help="Folder the image names in PAIRS_FILE are relative to.")
@click.option("--methods", default="ransac,magsac,poselib,ratio+magsac,vsformer+poselib", show_default=True,
              # = ",".join(evaluate.DEFAULT_METHODS), spelled out to keep the CLI import light
              help="Comma-separated methods, all run on the same NN matches "
                   "(also vsformer, vsformer+ransac, vsformer+poselib, ...).")
@network_options
@click.option("--threshold", default=1.0, show_default=True, type=float,
              help="Robust estimators' inlier threshold in pixels.")
@click.option("--cameras", type=click.Path(path_type=Path), default=None,
              help="cameras.txt whose '#' header notes the distortion (default: ROOT/cameras.txt).")
@click.option("--intrinsics", type=click.Choice(["gt", "exif", "estimated"]), default="gt",
              show_default=True,
              help="K the estimators get: the pairs file's (gt); EXIF, else estimated from the "
                   "pair (exif, as 'pair' without --K); always estimated from the pair "
                   "(estimated). The GT K still labels inliers and measures the focal error.")
@click.option("--pair-filter", default=None, help="Keep pairs whose 'name0 name1' matches this regex.")
@click.option("--every", default=1, show_default=True, type=int, help="Take every K-th pair.")
@click.option("--max-pairs", default=None, type=int, help="Stop after N pairs (after --every).")
@click.option("--workers", default=1, show_default=True, type=int,
              help="Processes (each loads the model once); results equal --workers 1.")
@click.option("--threads", default=1, show_default=True, type=int,
              help="torch threads per process for the network (its E changes in the last "
                   "digits with this, never with --workers).")
@click.option("--cache-dir", type=click.Path(path_type=Path), default=None,
              help="Keep SIFT features on disk between runs (.npz per image).")
@click.option("--json", "json_out", type=click.Path(path_type=Path), default=None,
              help="Write the report (summaries and per-pair errors) as JSON.")
@max_size_option
@precision_option
@click.option("--quiet", "-q", is_flag=True, help="No progress bar and no table.")
def eval_cmd(pairs_file: Path, root: Path, methods: str, weights: str, backend: str,
             onnx_file: Path | None, device: str, threshold: float, cameras: Path | None,
             pair_filter: str | None, every: int, max_pairs: int | None, workers: int,
             threads: int, cache_dir: Path | None, json_out: Path | None, max_size: int,
             quiet: bool, intrinsics: str = "gt", precision: str = "auto") -> None:
    """Evaluate methods on a pairs file with ground truth (AUC, mAP, errors, P/R/F, time)."""
    from rich.console import Console

    from vsmatch import evaluate as ev

    method_list = ev.parse_methods(methods)
    if any(m.startswith("vsformer") for m in method_list):
        check_network_files(None, weights, backend, onnx_file, precision, device)
    # Progress on stderr, the table on stdout; a log file gets the full-width table.
    err_console = Console(stderr=True)
    report = ev.evaluate_file(
        pairs_file, root, method_list, weights=weights, backend=backend, device=device,
        onnx=onnx_file, threshold=threshold, cameras=cameras, pair_filter=pair_filter,
        every=every, max_pairs=max_pairs, workers=workers, threads=threads, cache_dir=cache_dir,
        progress=not quiet, console=err_console, max_size=max_size, intrinsics=intrinsics,
        precision=precision,
    )
    if json_out is not None:
        ev.write_report(report, json_out)
    if not quiet:
        out = Console()
        if not out.is_terminal:
            out = Console(width=160)
        title = f"{pairs_file} ({report['num_pairs']} pairs)"
        out.print(ev.render_table(report, title=title))


@main.group("dataset")
def dataset() -> None:
    """Build training caches (real pairs with ground truth, synthetic scenes)."""


def _progress_printer(label: str):
    from rich.console import Console

    console = Console(stderr=True)
    state = {"last": -1}

    def cb(i: int, n: int) -> None:
        pct = int(100 * i / max(n, 1))
        if pct // 10 != state["last"] // 10 or i == n:
            state["last"] = pct
            console.print(f"{label}: {i}/{n}")

    return cb


@dataset.command("build")
@click.argument("pairs_file", type=click.Path(path_type=Path))
@click.option("--root", required=True, type=click.Path(path_type=Path),
              help="Folder the image names in PAIRS_FILE are relative to.")
@click.option("--out", "out_file", required=True, type=click.Path(path_type=Path),
              help="Cache file to write (.h5).")
@click.option("--cameras", type=click.Path(path_type=Path), default=None,
              help="cameras.txt whose '#' header notes the distortion (default: ROOT/cameras.txt).")
@click.option("--include", default=None, help="Keep pairs whose BOTH names match this regex.")
@click.option("--exclude", default=None, help="Drop pairs where EITHER name matches this regex.")
@click.option("--cache-dir", type=click.Path(path_type=Path), default=None,
              help="Keep SIFT features on disk between runs (.npz per image).")
@max_size_option(default=2048)
def dataset_build(pairs_file: Path, root: Path, out_file: Path, cameras: Path | None,
                  include: str | None, exclude: str | None, cache_dir: Path | None,
                  max_size: int) -> None:
    """Turn a SuperGlue-format pairs file with ground truth into a training cache."""
    from vsmatch.training.build import build_real

    path, n, skipped = build_real(pairs_file, root, out_file, cameras, include, exclude,
                                  cache_dir, progress=_progress_printer(str(out_file)),
                                  max_size=max_size)
    for s in skipped:
        click.echo(f"skipped {s}", err=True)
    click.echo(f"wrote {path}: {n} pairs ({len(skipped)} skipped)")


@dataset.command("synth")
@click.option("--out", "out_file", required=True, type=click.Path(path_type=Path))
@click.option("--pairs", "num_pairs", default=1000, show_default=True, type=int)
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--workers", default=1, show_default=True, type=int,
              help="Processes; the result does not depend on it.")
@click.option("--style", type=click.Choice(["default", "hard", "object"]), default="default", show_default=True,
              help="hard: one-plane scenes, indoor rooms with weak/repeated texture, strong roll, "
                   "wide baselines; object: boxes on a turntable before a dark backdrop; a quarter "
                   "of both at 1280x960.")
def dataset_synth(out_file: Path, num_pairs: int, seed: int, workers: int, style: str) -> None:
    """Render synthetic multi-plane pairs (exact ground truth) into a training cache."""
    from vsmatch.training.build import build_synth

    path, n = build_synth(out_file, num_pairs, seed, workers, progress=_progress_printer(str(out_file)),
                          style=style)
    click.echo(f"wrote {path}: {n} pairs")


@dataset.command("build-shared")
@click.option("--data-root", default="../shared/data", show_default=True, type=click.Path(path_type=Path))
@click.option("--out-dir", default="cache", show_default=True, type=click.Path(path_type=Path))
@click.option("--cache-dir", type=click.Path(path_type=Path), default=None)
@max_size_option(default=2048)
def dataset_build_shared(data_root: Path, out_dir: Path, cache_dir: Path | None, max_size: int) -> None:
    """Build the documented train/val split of ../shared/data (vsmatch/training/split.py)."""
    from vsmatch.training.build import build_real
    from vsmatch.training.split import SHARED_SPLIT

    for r in SHARED_SPLIT:
        src = data_root / r.source
        path, n, skipped = build_real(src / "pairs_gt.txt", src, out_dir / r.cache_name,
                                      include=r.include, exclude=r.exclude, feature_cache=cache_dir,
                                      max_size=max_size)
        click.echo(f"wrote {path}: {n} pairs ({r.side}; {len(skipped)} skipped)")


@main.command("train")
@click.option("--data", required=True,
              help="Comma-separated training caches or official dumps; PATH*K repeats one K times.")
@click.option("--val", default="", help="Comma-separated validation caches (AUC@5 picks the best).")
@click.option("--out", "out_dir", required=True, type=click.Path(path_type=Path))
@click.option("--resume", is_flag=True, help="Continue from OUT/state.pt (exactly).")
@click.option("--resume-from", default=None, type=click.Path(path_type=Path),
              help="When OUT has no state.pt: continue from a compact snapshot (OUT/snapshot.safetensors "
                   "of a run: weights + step), with fresh Adam moments and --lr-warmup steps of warm-up.")
@click.option("--lr-warmup", default=100, show_default=True, type=int,
              help="Linear learning-rate warm-up after --resume-from.")
@click.option("--steps", default=1000, show_default=True, type=int, help="Total optimiser steps.")
@click.option("--batch", default=4, show_default=True, type=int, help="Pairs per step per process.")
@click.option("--num-points", default=None, type=int, help="Subsample each pair to at most N.")
@click.option("--lr", default=None, type=float, help="Default: 1e-3 * global batch / 32 (official).")
@click.option("--essential-warmup", default=None, type=int,
              help="Real steps before the essential loss is on (default: 20% of --steps).")
@click.option("--essential-weight", default=0.5, show_default=True, type=float,
              help="Weight of the essential loss (official 0.5).")
@click.option("--label-px", default=None, type=click.FloatRange(min=0, min_open=True),
              help="Label a match correct when its symmetric epipolar distance is under this many "
                   "pixels at the pair's focal length (default: the official 1e-4 in normalised "
                   "units, 7-33 px on the shipped sources).")
@click.option("--virtual-points", type=click.Choice(["official", "matches"]), default="official",
              show_default=True,
              help="The essential loss's 20x20 grid: official (over [-1,1) in normalised units) or "
                   "matches (over the box of each pair's correspondences).")
@click.option("--point-scale", type=click.Choice(["focal", "extent"]), default="focal", show_default=True,
              help="The frame the network sees the coordinates in: focal (official: normalised with "
                   "K) or extent (each pair scaled to span [-1, 1], whatever the lens).")
@click.option("--augment", default="", show_default=True,
              help="Comma-separated exact flips of each training pair, each drawn with probability "
                   "1/2: mirror (both views left-right), rot180 (each view turned 180 degrees); "
                   "default none (official).")
@click.option("--lr-schedule", type=click.Choice(["constant", "cosine"]), default="constant",
              show_default=True,
              help="constant (official) or cosine: half a cosine from --lr at step 0 to 0 at --steps.")
@click.option("--val-every", default=250, show_default=True, type=int)
@click.option("--val-pairs", default=40, show_default=True, type=int, help="Per source; 0 = all.")
@click.option("--save-every", default=50, show_default=True, type=int)
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--device", default="cpu", show_default=True, help="cpu, cuda or cuda:K.")
@click.option("--max-minutes", default=None, type=float, help="Save and stop after M minutes.")
@click.option("--threads", default=None, type=int, help="torch CPU threads.")
@click.option("--variant", type=click.Choice(["default", "light"]), default="default", show_default=True)
@click.option("--image-root", default=None, help="Root of official dumps' relative image paths.")
@click.option("--side-inputs", default=None,
              help="Comma-separated side inputs of the first embedding: ratio, mutual; '' for none "
                   "(the official network). Default: those of --init's weights, else none.")
@click.option("--init", "init_weights", default=None,
              help="Start from these weights (default, a .safetensors or official .pth); side-input "
                   "columns they lack start at zero.")
@click.option("--select", type=click.Choice(["e_hat", "kept_poselib"]), default="e_hat", show_default=True,
              help="Validation figure that picks best.safetensors: the network's E, or PoseLib on "
                   "the kept matches (the default method).")
def train_cmd(data: str, val: str, out_dir: Path, resume: bool, steps: int, batch: int,
              num_points: int | None, lr: float | None, essential_warmup: int | None,
              val_every: int, val_pairs: int, save_every: int, seed: int, device: str,
              max_minutes: float | None, threads: int | None, variant: str,
              image_root: str | None, side_inputs: str | None, init_weights: str | None,
              select: str, resume_from: Path | None, lr_warmup: int, essential_weight: float,
              lr_schedule: str, label_px: float | None, virtual_points: str, augment: str,
              point_scale: str) -> None:
    """Train VSFormer (single process, or under torchrun for DDP)."""
    from rich.console import Console

    from vsmatch.training.train import TrainConfig, train

    cfg = TrainConfig(
        data=[d for d in data.split(",") if d], val=[v for v in val.split(",") if v],
        out=str(out_dir), steps=steps, batch=batch, num_points=num_points, lr=lr,
        essential_warmup=essential_warmup, val_every=val_every, val_pairs=val_pairs,
        save_every=save_every, seed=seed, device=device, max_minutes=max_minutes,
        threads=threads, variant=variant, image_root=image_root,
        side_inputs=None if side_inputs is None else _names(side_inputs),
        init=init_weights,
        select=select, lr_warmup=lr_warmup, essential_weight=essential_weight,
        lr_schedule=lr_schedule, label_px=label_px, virtual_points=virtual_points,
        augment=_names(augment), point_scale=point_scale,
    )
    summary = train(cfg, resume=resume, console=Console(stderr=True),
                    resume_from=None if resume_from is None else str(resume_from))
    click.echo(json.dumps(summary))


def _interrupted(out_dir: Path) -> Interrupted:
    """Ctrl-C in a resumable command: every finished pair is on disk, the rerun skips it."""
    return Interrupted(f"interrupted; every finished pair is kept in {out_dir}: run the same "
                       "command again to resume")


@main.command("batch")
@click.argument("source", type=click.Path(path_type=Path))
@click.option("--out", "out_dir", required=True, type=click.Path(path_type=Path),
              help="Output folder (results, summary.csv/json); rerun with the same one to resume.")
@click.option("--pairs", "pairs_file", type=click.Path(path_type=Path), default=None,
              help="With a folder SOURCE: take the pairs from this file (names relative to SOURCE).")
@click.option("--root", type=click.Path(path_type=Path), default=None,
              help="With a pairs-file SOURCE: the folder its names are relative to "
                   "(default: the pairs file's folder).")
@click.option("--K", "k_file", type=click.Path(path_type=Path), default=None,
              help="One intrinsics file for every image (any format `pair --K` reads).")
@click.option("--cameras", type=click.Path(path_type=Path), default=None,
              help="Per-image intrinsics: 'name width height fx fy cx cy ...' lines, or a "
                   "COLMAP cameras.txt (with images.txt beside it when it has several cameras).")
@click.option("--pairing", default="sequential:1", show_default=True,
              help="For a folder: sequential:W (each image with the next W) or exhaustive.")
@method_option
@click.option("--threshold", default=1.0, show_default=True, type=float,
              help="Inlier threshold in pixels.")
@ransac_options
@network_options
@click.option("--workers", default=1, show_default=True, type=int,
              help="Processes running pairs in parallel (each loads the model once).")
@click.option("--dask", "dask_address", default=None, metavar="ADDRESS",
              help="Run the images and pairs as tasks of this Dask scheduler (tcp://host:8786) "
                   "instead of local processes; workers must see SOURCE and OUT at the same "
                   "paths (docs/distributed.md).")
@click.option("--dask-scheduler-file", type=click.Path(path_type=Path), default=None,
              help="Like --dask, with the scheduler's address read from its scheduler file.")
@click.option("--cache-dir", type=click.Path(path_type=Path), default=None,
              help="Feature cache folder (default: OUT/features); may be shared between runs.")
@max_size_option
@precision_option
@click.option("--colmap", "colmap_db", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Also write the results as a COLMAP database (cameras, keypoints, matches, "
                   "two-view geometries) for COLMAP's own mapper.")
@click.option("--sfm-features", default=None, type=int,
              help="With --colmap: SIFT keypoints per image in the database, matched under each "
                   "pair's pose (as reconstruct; default 8000, 0 = the batch's own and inliers).")
@click.option("--quiet", "-q", is_flag=True, help="No progress bar and no table.")
def batch_cmd(source: Path, out_dir: Path, pairs_file: Path | None, root: Path | None,
              dask_address: str | None, dask_scheduler_file: Path | None,
              k_file: Path | None, cameras: Path | None, pairing: str, method: str | None,
              threshold: float, prob: float, max_iters: int, weights: str, backend: str,
              onnx_file: Path | None, device: str, workers: int, cache_dir: Path | None,
              max_size: int, precision: str, quiet: bool, colmap_db: Path | None = None,
              sfm_features: int | None = None) -> None:
    """Relative poses of many pairs: a folder of images (paired by --pairing) or a pairs file.

    Resumable (a rerun skips finished pairs); a failed pair is recorded with its reason and the
    run goes on. Exit code 0 when every pair succeeded, 4 when some failed.
    """
    from rich.console import Console

    from vsmatch.batch import BatchSettings, render_summary, run_batch
    from vsmatch.errors import PartialFailure

    if sfm_features is not None and colmap_db is None:
        raise InputError("--sfm-features is for the database: give --colmap DB too")
    if sfm_features is not None and sfm_features < 0:
        raise InputError(f"--sfm-features must be >= 0, got {sfm_features}")
    check_network_files(method, weights, backend, onnx_file, precision, device)
    settings = BatchSettings(method=method or "", weights=weights, backend=backend, device=device,
                             onnx=str(onnx_file) if onnx_file else None, threshold=threshold,
                             prob=prob, max_iters=max_iters, max_size=max_size, precision=precision)
    try:
        report = run_batch(source, out_dir, pairs_file=pairs_file, root=root, pairing=pairing,
                           k_file=k_file, cameras=cameras, settings=settings, workers=workers,
                           cache_dir=cache_dir, progress=not quiet, console=Console(stderr=True),
                           dask=dask_address, dask_scheduler_file=dask_scheduler_file)
    except KeyboardInterrupt:
        raise _interrupted(out_dir) from None
    if not quiet:
        out = Console()
        out.print(render_summary(report))
        out.print(f"results in {out_dir / 'pairs'}, summary in {out_dir / 'summary.csv'}")
    if colmap_db is not None:
        from vsmatch.colmap import MIN_NUM_INLIERS, SFM_FEATURES, export_database

        db, _ = export_database(out_dir, colmap_db,
                                sfm_features=SFM_FEATURES if sfm_features is None else sfm_features)
        if not quiet:
            Console().print(f"COLMAP database {db.path}: {db.num_images} images, {db.num_cameras} "
                            f"camera(s), {db.num_pairs} pairs ({db.num_verified} with {MIN_NUM_INLIERS}+ "
                            "inliers)")
    if report.num_failed:
        raise PartialFailure(f"{report.num_failed} of {len(report.records)} pairs failed; "
                             f"reasons in {out_dir / 'summary.csv'}")


@main.command("export-onnx")
@click.option("--weights", default="default", show_default=True,
              help="VSFormer weights: 'default' or a .safetensors/.pth file.")
@click.option("--out", "out_file", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="The .onnx file to write (one self-contained graph).")
@click.option("--opset", default=18, show_default=True, type=int, help="ONNX opset (18-23).")
@click.option("--check-sizes", default="2000,1500", show_default=True,
              help="Comma-separated N of the synthetic pairs the graph is checked on.")
@click.option("--tolerance", default=1e-3, show_default=True, type=float,
              help="Max |difference| of scores and E against PyTorch (decisions replayed).")
@click.option("--weightless", is_flag=True,
              help="Write the graph without its parameters (inputs named by their state-dict "
                   "keys), checked filled with --weights: what --backend auto fills from the "
                   "weights of the same configuration.")
@click.option("--quiet", "-q", is_flag=True, help="Print nothing but errors.")
def export_onnx_cmd(weights: str, out_file: Path, opset: int, check_sizes: str, tolerance: float,
                    weightless: bool, quiet: bool) -> None:
    """Export the pruner to ONNX (dynamic N), run it with onnxruntime and compare with PyTorch."""
    from rich.console import Console
    from rich.table import Table

    from vsmatch.export import export_onnx

    try:
        sizes = tuple(int(s) for s in check_sizes.split(",") if s.strip())
    except ValueError:
        raise InputError(f"--check-sizes must be comma-separated integers, got {check_sizes!r}") from None
    if not tolerance > 0:
        raise InputError(f"--tolerance must be positive, got {tolerance}")
    rep = export_onnx(weights, out_file, opset=opset, check_sizes=sizes, tolerance=tolerance,
                      weightless=weightless)
    if quiet:
        return
    console = Console()
    if not console.is_terminal:
        console = Console(width=120)
    console.print(f"wrote {rep.path}: {rep.size_bytes / 2**20:.1f} MiB ({rep.size_bytes:,} bytes), "
                  f"opset {rep.opset}, {rep.variant} VSFormer, weights {rep.weights}, "
                  f"exported in {rep.export_seconds:.0f} s")
    t = Table(title="onnxruntime vs PyTorch (eigh) on synthetic pairs")
    for col in ("N", "kept", "kept = torch", "max |Δscore|", "max |ΔE|", "replayed |Δscore|",
                "replayed |ΔE|"):
        t.add_column(col, justify="right")
    for c in rep.checks:
        same = "yes" if c.kept_identical else f"{c.kept_overlap}/{c.kept} (set)"
        t.add_row(str(c.n), f"{c.pruned1}->{c.kept}", same, f"{c.scores_max_diff:.1e}",
                  f"{c.E_max_diff:.1e}", f"{c.replay_scores_max_diff:.1e}",
                  f"{c.replay_E_max_diff:.1e}")
    console.print(t)
    console.print("replayed: PyTorch rerun with the graph's kNN and pruning decisions; every "
                  "decision was within float32 margins of PyTorch's own. check passed.")


@main.command("reconstruct")
@click.argument("images", type=click.Path(path_type=Path))
@click.option("--out", "out_dir", required=True, type=click.Path(path_type=Path),
              help="Output folder: batch/, database.db, sparse/N/, summary.json; rerun to resume.")
@click.option("--K", "k_file", type=click.Path(path_type=Path), default=None,
              help="One intrinsics file for every image (any format `pair --K` reads).")
@click.option("--cameras", type=click.Path(path_type=Path), default=None,
              help="Per-image intrinsics (as `batch --cameras`), or a COLMAP sparse model folder.")
@click.option("--pairing", default=None,
              help="exhaustive or sequential:W (default: exhaustive up to 40 images, else "
                   "sequential:10).")
@method_option
@click.option("--threshold", default=1.0, show_default=True, type=float,
              help="Inlier threshold in pixels.")
@network_options
@click.option("--mapper", type=click.Choice(["incremental", "global"]), default="incremental",
              show_default=True, help="pycolmap's incremental mapper, or its global one (GLOMAP).")
@click.option("--min-inliers", default=100, show_default=True, type=int,
              help="Pairs with fewer inlier matches stay out of the mapper's view graph (COLMAP's "
                   "min_num_matches, 15 in COLMAP): keeps out the confident but wrong poses of "
                   "pairs that see alike structure (docs/colmap.md).")
@click.option("--sfm-features", default=None, type=int,
              help="SIFT keypoints per image in the database, matched under each pair's pose "
                   "(guided matching; default 8000, 0 = the batch's own 2000 and inliers).")
@click.option("--workers", default=1, show_default=True, type=int,
              help="Processes running pairs in parallel; also the mapper's threads.")
@max_size_option
@precision_option
@click.option("--quiet", "-q", is_flag=True, help="No progress bar and no table.")
def reconstruct_cmd(images: Path, out_dir: Path, k_file: Path | None, cameras: Path | None,
                    pairing: str | None, method: str | None, threshold: float, weights: str,
                    backend: str, onnx_file: Path | None, device: str, mapper: str,
                    min_inliers: int, sfm_features: int | None, workers: int, max_size: int,
                    precision: str, quiet: bool) -> None:
    """A COLMAP sparse model of a folder of photos, with vsmatch's pairs as its matches.

    Runs `vsmatch batch` into OUT/batch (resumable), writes OUT/database.db (COLMAP's
    format), runs pycolmap's mapper into OUT/sparse/N/ and writes OUT/summary.json.
    """
    from rich.console import Console

    from vsmatch.batch import BatchSettings
    from vsmatch.colmap import SFM_FEATURES, reconstruct, render_report

    check_network_files(method, weights, backend, onnx_file, precision, device)
    settings = BatchSettings(method=method or "", weights=weights, backend=backend, device=device,
                             onnx=str(onnx_file) if onnx_file else None, threshold=threshold,
                             max_size=max_size, precision=precision)
    try:
        rep = reconstruct(images, out_dir, k_file=k_file, cameras=cameras, pairing=pairing,
                          settings=settings, workers=workers, mapper=mapper,
                          min_inliers=min_inliers,
                          sfm_features=SFM_FEATURES if sfm_features is None else sfm_features,
                          progress=not quiet, console=Console(stderr=True))
    except KeyboardInterrupt:
        raise _interrupted(out_dir) from None
    if not quiet:
        out = Console()
        out.print(render_report(rep))
        out.print(f"model in {out_dir / 'sparse' / '0'}, database {out_dir / 'database.db'}, "
                  f"summary {out_dir / 'summary.json'}")

@main.command("adapt")
@click.argument("photos", type=click.Path(path_type=Path))
@click.option("--out", "out_dir", required=True, type=click.Path(path_type=Path),
              help="Output folder: weights.safetensors, report.json/md and every stage's output; "
                   "rerun the same command to resume.")
@click.option("--K", "k_file", type=click.Path(path_type=Path), default=None,
              help="Intrinsics of every photo (any format `pair --K` reads). Without it: EXIF, "
                   "else estimated from the pairs and refined by bundle adjustment.")
@click.option("--weights", default="default", show_default=True,
              help="Weights to start from: 'default' or a .safetensors/.pth file.")
@click.option("--minutes", default=12.0, show_default=True, type=float,
              # = adapt.run.MINUTES, spelled out to keep the CLI import light
              help="Fine-tuning budget in minutes (training and validation).")
@click.option("--holdout", default=0.25, show_default=True, type=float,
              help="Share of the registered photos held out for validation and the report.")
@click.option("--replay", default="synth:32", show_default=True,
              help="Pairs mixed in against forgetting (a quarter of those drawn): synth:N "
                   "(N synthetic pairs of the shipped mix, rendered once and cached), training "
                   "caches (.h5, comma-separated, may follow synth:N), or none.")
@click.option("--seed", default=0, show_default=True, type=int,
              help="Seed of the held-out draw and the training order.")
@click.option("--workers", default=2, show_default=True, type=click.IntRange(min=1),
              help="Processes for the pairs of the reconstruction, threads for training.")
@max_size_option
@click.option("--quiet", "-q", is_flag=True, help="No progress bars; only errors and the result line.")
def adapt_cmd(photos: Path, out_dir: Path, k_file: Path | None, weights: str, minutes: float,
              holdout: float, replay: str, seed: int, workers: int, max_size: int, quiet: bool) -> None:
    """Fine-tune the network for one place from a folder of its photos (no poses needed).

    Reconstructs the photos (ratio+poselib, pycolmap's mapper), turns co-visible pairs into
    training pairs with pseudo ground truth, holds out photos for validation, fine-tunes the
    weights and writes OUT/weights.safetensors with a before/after report (docs/adapt.md).
    """
    from rich.console import Console

    from vsmatch.adapt import AdaptSettings, adapt

    settings = AdaptSettings(photos=str(photos), k_file=None if k_file is None else str(k_file),
                             weights=weights, holdout=holdout, seed=seed, max_size=max_size,
                             replay=replay, minutes=minutes, workers=workers)
    doc = adapt(photos, out_dir, settings, progress=not quiet,
                console=Console(stderr=True, quiet=quiet))
    if not quiet:
        Console().print((out_dir / "report.md").read_text(encoding="utf-8"))
    click.echo(f"weights in {doc['weights']}, report in {out_dir / 'report.md'}")


if __name__ == "__main__":
    sys.exit(main())
