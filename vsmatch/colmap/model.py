"""Reading COLMAP models: a sparse model as per-image cameras and world-to-camera poses
(ground truth, or ``--cameras``), and the pose errors the benches and tests measure with them.
COLMAP's ``cam_from_world`` is x_cam = R X + t; principal points lose COLMAP's 0.5."""
from __future__ import annotations

import math
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vsmatch.camera import Camera, load_camera_table
from vsmatch.colmap.batch_output import natural_order
from vsmatch.errors import InputError
from vsmatch.files import write_bytes_atomic
from vsmatch.geometry import rotation_error_deg
from vsmatch.pairs import read_pairs


@dataclass
class ModelView:
    """One registered image of a model: camera and world-to-camera pose x_cam = R X + t."""

    camera: Camera
    R: np.ndarray
    t: np.ndarray


def _load_reconstruction(path: str | Path):
    import pycolmap

    p = Path(path)
    if not p.is_dir() or not any((p / f).is_file() for f in ("cameras.bin", "cameras.txt")):
        raise InputError(f"not a COLMAP sparse model folder (cameras.bin/images.bin): {p}")
    try:
        return pycolmap.Reconstruction(str(p))
    except Exception as exc:  # noqa: BLE001 - pycolmap raises plain RuntimeError/ValueError
        raise InputError(f"cannot read COLMAP model {p}: {' '.join(str(exc).split())}") from None


def _camera_lines(rec) -> tuple[str, str]:
    """cameras.txt and images.txt text (no 2-D points) of a reconstruction's images."""
    cams = ["# CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]"]
    for cid, c in sorted(rec.cameras.items()):
        cams.append(" ".join([str(cid), c.model.name, str(c.width), str(c.height)]
                             + [repr(float(v)) for v in c.params]))
    ims = ["# IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME"]
    for iid, im in sorted(rec.images.items()):
        ims.append(f"{iid} 1 0 0 0 0 0 0 {im.camera_id} {im.name}")
        ims.append("")
    return "\n".join(cams) + "\n", "\n".join(ims) + "\n"


def camera_table_from_model(model_dir: str | Path, dest_dir: str | Path) -> Path:
    """Write the model's intrinsics as COLMAP text (``cameras.txt`` + ``images.txt``) into
    ``dest_dir`` and return the cameras.txt path, which every ``--cameras`` option reads
    (``camera.load_camera_table``). Camera models: those camera.py supports."""

    rec = _load_reconstruction(model_dir)
    cams, ims = _camera_lines(rec)
    dest = Path(dest_dir)
    dest.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(dest / "images.txt", ims.encode())
    write_bytes_atomic(dest / "cameras.txt", cams.encode())
    return dest / "cameras.txt"


def read_model(model_dir: str | Path) -> dict[str, ModelView]:
    """Per registered image of a COLMAP sparse model: its Camera (OpenCV pixels) and pose."""
    rec = _load_reconstruction(model_dir)
    with tempfile.TemporaryDirectory() as tmp:
        cams, ims = _camera_lines(rec)
        (Path(tmp) / "cameras.txt").write_text(cams)
        (Path(tmp) / "images.txt").write_text(ims)
        table = load_camera_table(Path(tmp) / "cameras.txt")
        out = {}
        for iid in rec.reg_image_ids():
            im = rec.images[iid]
            pose = im.cam_from_world()
            m = pose.matrix()
            out[im.name] = ModelView(table.get(im.name), np.asarray(m[:, :3], np.float64),
                                     np.asarray(m[:, 3], np.float64))
    return out


def read_poses(path: str | Path) -> dict[str, ModelView]:
    """Ground-truth cameras and poses: a COLMAP sparse model folder, or a ``cameras.txt`` of
    ../shared/data (``name w h fx fy cx cy R_w2c(9) t_w2c(3)`` per line)."""
    p = Path(path)
    if p.is_dir():
        return read_model(p)
    table = load_camera_table(p)
    out = {}
    for line in p.read_text(encoding="utf-8").splitlines():
        toks = line.split("#", 1)[0].split()
        if not toks:
            continue
        if len(toks) < 19:
            raise InputError(f"{p}: no pose on the line of {toks[0]} (needs R_w2c(9) t_w2c(3))")
        vals = np.array([float(v) for v in toks[7:19]])
        out[toks[0]] = ModelView(table.get(toks[0]), vals[:9].reshape(3, 3), vals[9:12])
    return out


def poses_from_pairs(pairs_file: str | Path, prefix: str = "") -> dict[str, ModelView]:
    """World-to-camera poses from a ground-truth pairs file (``T_0to1`` per line) whose
    images have no absolute poses: the pairs' graph is walked breadth-first from its first
    image (the world frame is that camera's; scale is the file's). Names are those after
    ``prefix`` (lines of other names are skipped). Relative poses of any two images are exact
    when the file's are consistent (``pose_cycle_error_deg`` checks that).
    """

    edges: dict[str, list[tuple[str, np.ndarray, Camera]]] = {}
    cams: dict[str, Camera] = {}
    for info in read_pairs(pairs_file):
        if info.T_0to1 is None or not (info.name0.startswith(prefix) and info.name1.startswith(prefix)):
            continue
        a, b = info.name0[len(prefix):], info.name1[len(prefix):]
        T = np.asarray(info.T_0to1, np.float64).reshape(4, 4)
        edges.setdefault(a, []).append((b, T, Camera(info.K1)))
        edges.setdefault(b, []).append((a, np.linalg.inv(T), Camera(info.K0)))
        cams.setdefault(a, Camera(info.K0))
        cams.setdefault(b, Camera(info.K1))
    if not edges:
        raise InputError(f"{pairs_file}: no pairs with T_0to1 under {prefix!r}")
    start = min(edges, key=natural_order)
    poses = {start: np.eye(4)}
    queue = [start]
    while queue:
        a = queue.pop(0)
        for b, T, _ in edges[a]:
            if b not in poses:
                poses[b] = T @ poses[a]
                queue.append(b)
    return {n: ModelView(cams[n], P[:3, :3].copy(), P[:3, 3].copy()) for n, P in poses.items()}


def pose_cycle_error_deg(pairs_file: str | Path, poses: dict[str, ModelView],
                         prefix: str = "") -> float:
    """The largest rotation error (degrees) of the file's own pairs under ``poses``."""

    worst = 0.0
    for info in read_pairs(pairs_file):
        if not (info.name0.startswith(prefix) and info.name1.startswith(prefix)):
            continue
        a, b = info.name0[len(prefix):], info.name1[len(prefix):]
        if info.T_0to1 is None or a not in poses or b not in poses:
            continue
        R, _ = _relative(poses[a], poses[b])
        worst = max(worst, float(rotation_error_deg(R, np.asarray(info.T_0to1).reshape(4, 4)[:3, :3])))
    return worst


def relative_pose_errors(est: dict[str, ModelView], gt: dict[str, ModelView],
                         names: Sequence[str] | None = None) -> list[dict[str, Any]]:
    """Rotation and translation-direction errors (degrees) of every pair of images present in
    both ``est`` and ``gt`` (or of ``names``): relative pose R_j R_i^T, t_j - R_rel t_i.

    The direction error is the plain angle between the two directions (a flipped baseline
    counts as 180 degrees: a reconstruction has a sign).
    """

    common = [n for n in (names or sorted(est, key=natural_order)) if n in est and n in gt]
    rows = []
    for a_i, a in enumerate(common):
        for b in common[a_i + 1:]:
            Re, te = _relative(est[a], est[b])
            Rg, tg = _relative(gt[a], gt[b])
            cos = float(np.dot(te, tg) / max(np.linalg.norm(te) * np.linalg.norm(tg), 1e-300))
            rows.append({"image0": a, "image1": b, "rot_err_deg": float(rotation_error_deg(Re, Rg)),
                         "dir_err_deg": math.degrees(math.acos(max(-1.0, min(1.0, cos))))})
    return rows


def _relative(v0: ModelView, v1: ModelView) -> tuple[np.ndarray, np.ndarray]:
    R = v1.R @ v0.R.T
    return R, v1.t - R @ v0.t
