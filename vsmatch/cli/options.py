"""What the commands share: option decorators, early checks of the files they name (before
anything heavy loads), and small writers."""
from __future__ import annotations

import io
import json
from pathlib import Path

import click
import numpy as np

from vsmatch.errors import InputError, Interrupted, WeightsError
from vsmatch.features import DEFAULT_MAX_SIZE
from vsmatch.files import check_image_path, write_bytes_atomic
from vsmatch.methods import DEFAULT_METHOD, parse_method


def split_names(text: str) -> list[str]:
    """A comma-separated option as its non-empty, stripped names ('' gives [])."""
    return [n.strip() for n in text.split(",") if n.strip()]


def write_json(path: Path, obj: dict) -> None:
    write_bytes_atomic(path, (json.dumps(obj, indent=1) + "\n").encode())


def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    write_bytes_atomic(path, buf.getvalue())


def network_options(command=None, *, backend: str = "torch"):
    """The options that choose the network and where it runs (pair, batch, eval, reconstruct).

    ``backend``: the default of --backend. ``pair``, ``batch`` and ``reconstruct`` default to
    auto (vsmatch.runtime.choose_backend: onnxruntime, which starts without importing torch and
    runs the forward faster on the CPU); ``eval`` keeps torch, the backend its reference figures
    were measured with.  batch and eval fix the network's threads per pair so that results do
    not depend on --workers.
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
                     help="ONNX graph for --backend onnx (default: the shipped weightless "
                          "graph, filled with --weights)."),
        click.option("--device", type=click.Choice(["cpu", "cuda"]), default="cpu",
                     show_default=True),
    )):
        command = option(command)
    return command


def _check_method(ctx: click.Context, param: click.Parameter, value: str | None) -> str | None:
    """--method: an unknown name is a bad option (one line, exit 2), found while the options are
    parsed, before anything loads."""
    if value is not None:
        parse_method(value)  # InputError
    return value


def method_option(command):
    """--method: the estimator (pair, batch, reconstruct)."""
    return click.option(
        "--method", default=None, callback=_check_method,
        help=f"Estimator (default: {DEFAULT_METHOD}). One of: ransac, magsac, accurate, "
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
    if path is not None and not Path(path).is_file():
        raise WeightsError(f"ONNX file not found: {path}")
    if weights != "default" and not str(weights).endswith(".onnx") and not Path(weights).is_file():
        raise WeightsError(f"weights file not found: {weights}")  # they fill a weightless graph


def check_image_files(*paths: Path) -> None:
    """Missing, empty or unreadable images, reported before anything heavy loads (the checks
    of features.load_image, which says what is wrong with the contents)."""
    for p in paths:
        check_image_path(p)


def precision_option(command):
    """--precision: the network's arithmetic (vsmatch.runtime.precision; pair, batch, eval, reconstruct)."""
    return click.option(
        "--precision", type=click.Choice(["auto", "fp32", "bf16"]), default="auto", show_default=True,
        help="Network arithmetic: fp32, bf16 (bfloat16 matrix products, torch backend), or auto: "
             "bf16 only where the CPU has AMX/AVX512_BF16 and a passed accuracy check is recorded "
             "for these weights, else fp32.")(command)


def max_size_option(command=None, *, default: int = DEFAULT_MAX_SIZE):
    """--max-size: the longer side SIFT runs at (pair, batch, eval, reconstruct, adapt:
    features.DEFAULT_MAX_SIZE; dataset: training.build.TRAINING_MAX_SIZE)."""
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


def progress_printer(label: str):
    from rich.console import Console

    console = Console(stderr=True)
    state = {"last": -1}

    def cb(i: int, n: int) -> None:
        pct = int(100 * i / max(n, 1))
        if pct // 10 != state["last"] // 10 or i == n:
            state["last"] = pct
            console.print(f"{label}: {i}/{n}")

    return cb


def interrupted(out_dir: Path) -> Interrupted:
    """Ctrl-C in a resumable command: every finished pair is on disk, the rerun skips it."""
    return Interrupted(f"interrupted; every finished pair is kept in {out_dir}: run the same "
                       "command again to resume")
