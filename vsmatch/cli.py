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

from vsmatch.errors import InputError, VsmatchError


class VsmatchGroup(click.Group):
    """click group that reports VsmatchError as one line and exits with its code."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except VsmatchError as exc:
            msg = " ".join(str(exc).split()) or type(exc).__name__
            click.echo(f"error: {msg}", err=True)
            ctx.exit(exc.exit_code)


@click.group(cls=VsmatchGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="vsmatch", message="%(prog)s %(version)s")
def main() -> None:
    """vsmatch: relative pose of two calibrated views (SIFT -> VSFormer -> E -> R, t)."""


def _write_json(path: Path, obj: dict) -> None:
    from vsmatch.viz import write_bytes_atomic

    write_bytes_atomic(path, (json.dumps(obj, indent=1) + "\n").encode())


def _write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    from vsmatch.viz import write_bytes_atomic

    buf = io.BytesIO()
    np.savez(buf, **arrays)
    write_bytes_atomic(path, buf.getvalue())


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
@click.option("--K", "k_file", required=True, type=click.Path(path_type=Path),
              help="Intrinsics of image 1 (and of image 2 unless --K2): 3x3 text, "
                   "'fx fy cx cy [dist]' or COLMAP cameras.txt.")
@click.option("--K2", "k2_file", type=click.Path(path_type=Path), default=None,
              help="Intrinsics of image 2 when they differ.")
@click.option("--method", default=None,
              help="Estimator (default: the pipeline's DEFAULT_METHOD). One of: "
                   "ransac, magsac, accurate, poselib, ratio+X, vsformer, vsformer+X.")
@click.option("--threshold", default=1.0, show_default=True, type=float,
              help="Inlier threshold in pixels (as OpenCV means it).")
@click.option("--prob", default=0.999, show_default=True, type=float)
@click.option("--max-iters", default=10000, show_default=True, type=int)
@click.option("--weights", default="default", show_default=True,
              help="VSFormer weights: 'default' or a .safetensors/.pth file.")
@click.option("--backend", type=click.Choice(["torch", "onnx"]), default="torch", show_default=True)
@click.option("--onnx", "onnx_file", type=click.Path(path_type=Path), default=None,
              help="ONNX graph for --backend onnx.")
@click.option("--device", type=click.Choice(["cpu", "cuda"]), default="cpu", show_default=True)
@click.option("--gt", "gt_file", type=click.Path(path_type=Path), default=None,
              help="Ground-truth pose (4x4 T_0to1 or 3x4 R|t) to print the errors against.")
@click.option("--json", "json_out", type=click.Path(path_type=Path), default=None,
              help="Write the result as JSON.")
@click.option("--npz", "npz_out", type=click.Path(path_type=Path), default=None,
              help="Write the result as .npz.")
@click.option("--viz", "viz_out", type=click.Path(path_type=Path), default=None,
              help="Write a picture of the matches (inliers green, outliers red).")
@click.option("--quiet", "-q", is_flag=True, help="Print nothing but errors.")
def pair(img1: Path, img2: Path, k_file: Path, k2_file: Path | None, method: str | None,
         threshold: float, prob: float, max_iters: int, weights: str, backend: str,
         onnx_file: Path | None, device: str, gt_file: Path | None, json_out: Path | None,
         npz_out: Path | None, viz_out: Path | None, quiet: bool) -> None:
    """Relative pose of IMG2 with respect to IMG1 (x2 = R x1 + t, |t| = 1)."""
    from vsmatch.camera import load_cameras
    from vsmatch.geometry import rotation_error_deg, translation_error_deg
    from vsmatch.pipeline import DEFAULT_METHOD, TwoViewEstimator

    method = method or DEFAULT_METHOD
    if threshold <= 0:
        raise InputError(f"--threshold must be positive, got {threshold}")
    for out in (json_out, npz_out, viz_out):
        if out is not None and not out.parent.is_dir():
            raise InputError(f"output folder does not exist: {out.parent}")
    cam0, cam1 = load_cameras(k_file, k2_file)
    gt = load_pose_file(gt_file) if gt_file is not None else None
    est = TwoViewEstimator(method=method, weights=weights, backend=backend, device=device,
                           threshold=threshold, prob=prob, max_iters=max_iters,
                           onnx=str(onnx_file) if onnx_file else None)
    res = est.estimate(img1, img2, cam0, cam1)

    errors = None
    if gt is not None:
        errors = {"rotation_error_deg": rotation_error_deg(res.R, gt[0]),
                  "translation_error_deg": translation_error_deg(res.t, gt[1])}
    if json_out is not None or npz_out is not None:
        doc = res.to_dict()
        doc.update({"image0": str(img1), "image1": str(img2),
                    "K0": cam0.K.tolist(), "K1": cam1.K.tolist()})
        if errors:
            doc.update(errors)
        if json_out is not None:
            _write_json(json_out, doc)
        if npz_out is not None:
            arrays = res.arrays()
            arrays.update({"K0": cam0.K, "K1": cam1.K})
            if errors:
                arrays.update({k: np.array(v) for k, v in errors.items()})
            _write_npz(npz_out, arrays)
    if viz_out is not None:
        from vsmatch.features import load_image
        from vsmatch.viz import draw_matches, save_image

        label = f"{res.method}: {res.num_inliers} inliers / {res.num_matches} matches"
        canvas = draw_matches(load_image(img1), load_image(img2), res.keypoints0,
                              res.keypoints1, res.matches, res.inliers, text=label)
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
@click.option("--methods", default="ransac,magsac,poselib,ratio+magsac", show_default=True,
              help="Comma-separated methods, all run on the same NN matches "
                   "(also vsformer, vsformer+ransac, vsformer+poselib, ...).")
@click.option("--weights", default="default", show_default=True,
              help="Network weights for the vsformer methods.")
@click.option("--backend", type=click.Choice(["torch", "onnx"]), default="torch", show_default=True)
@click.option("--onnx", "onnx_file", type=click.Path(path_type=Path), default=None,
              help="ONNX graph for --backend onnx.")
@click.option("--device", type=click.Choice(["cpu", "cuda"]), default="cpu", show_default=True)
@click.option("--threshold", default=1.0, show_default=True, type=float,
              help="Robust estimators' inlier threshold in pixels.")
@click.option("--cameras", type=click.Path(path_type=Path), default=None,
              help="cameras.txt whose '#' header notes the distortion (default: ROOT/cameras.txt).")
@click.option("--pair-filter", default=None, help="Keep pairs whose 'name0 name1' matches this regex.")
@click.option("--every", default=1, show_default=True, type=int, help="Take every K-th pair.")
@click.option("--max-pairs", default=None, type=int, help="Stop after N pairs (after --every).")
@click.option("--workers", default=1, show_default=True, type=int,
              help="Processes (each loads the model once); results equal --workers 1.")
@click.option("--cache-dir", type=click.Path(path_type=Path), default=None,
              help="Keep SIFT features on disk between runs (.npz per image).")
@click.option("--json", "json_out", type=click.Path(path_type=Path), default=None,
              help="Write the report (summaries and per-pair errors) as JSON.")
@click.option("--quiet", "-q", is_flag=True, help="No progress bar and no table.")
def eval_cmd(pairs_file: Path, root: Path, methods: str, weights: str, backend: str,
             onnx_file: Path | None, device: str, threshold: float, cameras: Path | None,
             pair_filter: str | None, every: int, max_pairs: int | None, workers: int,
             cache_dir: Path | None, json_out: Path | None, quiet: bool) -> None:
    """Evaluate methods on a pairs file with ground truth (AUC, mAP, errors, P/R/F, time)."""
    from rich.console import Console

    from vsmatch import evaluate as ev

    method_list = ev.parse_methods(methods)
    # Progress on stderr, the table on stdout; a log file gets the full-width table.
    err_console = Console(stderr=True)
    report = ev.evaluate_file(
        pairs_file, root, method_list, weights=weights, backend=backend, device=device,
        onnx=onnx_file, threshold=threshold, cameras=cameras, pair_filter=pair_filter,
        every=every, max_pairs=max_pairs, workers=workers, cache_dir=cache_dir,
        progress=not quiet, console=err_console,
    )
    if json_out is not None:
        ev.write_report(report, json_out)
    if not quiet:
        out = Console()
        if not out.is_terminal:
            out = Console(width=160)
        title = f"{pairs_file} ({report['num_pairs']} pairs)"
        out.print(ev.render_table(report, title=title))


if __name__ == "__main__":
    sys.exit(main())
