"""Two evaluation scenes from outside ../shared, built from Debian packages' sample data.

    apt-get download opencv-doc visp-images-data          # nothing needs installing
    dpkg-deb -x opencv-doc_*.deb /tmp/deb; dpkg-deb -x visp-images-data_*.deb /tmp/deb
    python training/external_scenes.py /tmp/deb OUTDIR
    vsmatch eval OUTDIR/opencv_stereo/pairs_gt.txt --root OUTDIR/opencv_stereo --methods M \\
        --json out/external/opencv_stereo.json     (the same for visp_castle)
    python training/summarize.py out/external --paired ratio+poselib,vsformer+poselib

Each folder gets undistorted PNGs and a ``pairs_gt.txt`` in ../shared/data's format:

* ``opencv_stereo``: OpenCV's samples/data stereo pairs ``leftNN.jpg`` / ``rightNN.jpg``, real
  640x480 grey photos of a 9x6 chessboard held up in an office, the 13 pairs where the board is
  found in both views. Ground truth: each camera calibrated on the board corners
  (``cv2.calibrateCamera``: f, principal point, k1 k2 p1 p2 k3), then the rig's R, t with the
  intrinsics fixed (``cv2.stereoCalibrate``); every pair has the same rig pose. Images are
  undistorted with their own camera's K and distortion, K kept.
* ``visp_castle``: ViSP's ``mbt-depth/Castle-simu``, 40 rendered 640x480 frames of a castle
  and a cube along a smooth path, each with its camera pose (cMo, world to camera) and K from
  ``Config/chateau.xml``; the pairs (i, i + 5) and (i, i + 10), 65 in all.

Neither scene is in training or in ../shared; nothing in vsmatch is tuned on them.
"""
from __future__ import annotations

import argparse
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import cv2
import numpy as np

from vsmatch.camera import make_K
from vsmatch.files import write_bytes_atomic

OPENCV_DATA = "usr/share/doc/opencv-doc/examples/data"
VISP_CASTLE = "usr/share/visp-images-data/ViSP-images/mbt-depth/Castle-simu"
BOARD = (9, 6)  # inner corners of OpenCV's sample chessboard
SQUARE_M = 0.025
STEREO_IDS = ("01", "02", "03", "04", "05", "06", "07", "08", "09", "11", "12", "13", "14")
CASTLE_GAPS = (5, 10)


def pair_line(name0: str, name1: str, K0: np.ndarray, K1: np.ndarray, T_0to1: np.ndarray) -> str:
    """One line of a SuperGlue-format pairs file with ground truth (rotations 0)."""
    nums = " ".join(f"{x:.12g}" for x in np.concatenate([np.ravel(K0), np.ravel(K1), np.ravel(T_0to1)]))
    return f"{name0} {name1} 0 0 {nums}\n"


def board_points() -> np.ndarray:
    """(54, 3) float32 chessboard corners in metres on the board's plane z = 0."""
    obj = np.zeros((BOARD[0] * BOARD[1], 3), np.float32)
    obj[:, :2] = np.mgrid[0:BOARD[0], 0:BOARD[1]].T.reshape(-1, 2) * SQUARE_M
    return obj


def stereo_rig(left: list[np.ndarray], right: list[np.ndarray], size: tuple[int, int]) -> dict:
    """Rig calibration from board corners seen by both cameras, (54, 1, 2) per view.

    Returns K0, D0, K1, D1 and T_0to1 (4x4, x_right = R x_left + t) with the RMS reprojection
    errors in pixels (rms0, rms1 per camera, rms of the rig)."""
    objs = [board_points()] * len(left)
    rms0, K0, D0, _, _ = cv2.calibrateCamera(objs, left, size, None, None)
    rms1, K1, D1, _, _ = cv2.calibrateCamera(objs, right, size, None, None)
    rms, K0, D0, K1, D1, R, t, _, _ = cv2.stereoCalibrate(
        objs, left, right, K0, D0, K1, D1, size, flags=cv2.CALIB_FIX_INTRINSIC)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t.ravel()
    return {"K0": K0, "D0": D0, "K1": K1, "D1": D1, "T_0to1": T, "rms0": rms0, "rms1": rms1, "rms": rms}


def relative_pose(cMo_0: np.ndarray, cMo_1: np.ndarray) -> np.ndarray:
    """T_0to1 (4x4, x_cam1 = T_0to1 x_cam0) from two world-to-camera poses."""
    return cMo_1 @ np.linalg.inv(cMo_0)


def _write_png(path: Path, img: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise SystemExit(f"cannot encode {path}")
    write_bytes_atomic(path, buf.tobytes())


def _grey(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE) if path.is_file() else None
    if img is None:
        raise SystemExit(f"cannot read {path} (is the package extracted under the given folder?)")
    return img


def build_opencv_stereo(src: Path, out: Path) -> str:
    out.mkdir(parents=True, exist_ok=True)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)
    views = {}
    for i in STEREO_IDS:
        imgs = {s: _grey(src / f"{s}{i}.jpg") for s in ("left", "right")}
        found = {s: cv2.findChessboardCorners(g, BOARD) for s, g in imgs.items()}
        if all(ok for ok, _ in found.values()):
            views[i] = (imgs, {s: cv2.cornerSubPix(imgs[s], c, (11, 11), (-1, -1), crit)
                               for s, (_, c) in found.items()})
    if len(views) < 3:
        raise SystemExit(f"the board was found in both views of only {len(views)} pairs in {src}")
    size = next(iter(views.values()))[0]["left"].shape[::-1]
    rig = stereo_rig([c["left"] for _, c in views.values()], [c["right"] for _, c in views.values()], size)
    lines = [f"# OpenCV samples/data stereo rig, undistorted; T_0to1 from cv2.stereoCalibrate (RMS {rig['rms']:.3f} px)\n"]
    for i, (imgs, _) in views.items():
        _write_png(out / f"left{i}.png", cv2.undistort(imgs["left"], rig["K0"], rig["D0"]))
        _write_png(out / f"right{i}.png", cv2.undistort(imgs["right"], rig["K1"], rig["D1"]))
        lines.append(pair_line(f"left{i}.png", f"right{i}.png", rig["K0"], rig["K1"], rig["T_0to1"]))
    write_bytes_atomic(out / "pairs_gt.txt", "".join(lines).encode())
    return (f"opencv_stereo: {len(views)} pairs, rig RMS {rig['rms']:.3f} px "
            f"(cameras {rig['rms0']:.3f} / {rig['rms1']:.3f}), baseline {np.linalg.norm(rig['T_0to1'][:3, 3]):.4f} m")


def build_visp_castle(src: Path, out: Path) -> str:
    out.mkdir(parents=True, exist_ok=True)
    cam = ET.parse(src / "Config" / "chateau.xml").getroot().find("camera")
    px, py, u0, v0 = (float(cam.findtext(k)) for k in ("px", "py", "u0", "v0"))
    K = make_K(px, py, u0, v0)
    images = sorted((src / "Images").glob("Image_*.pgm"))
    poses = [np.loadtxt(src / "CameraPose" / f"Camera_{p.stem[-3:]}.txt") for p in images]
    if len(images) < max(CASTLE_GAPS) + 1:
        raise SystemExit(f"only {len(images)} frames in {src / 'Images'}")
    names = [f"{p.stem}.png" for p in images]
    for p, name in zip(images, names):
        _write_png(out / name, _grey(p))
    lines = ["# ViSP-images mbt-depth/Castle-simu (rendered); T_0to1 = cMo_1 inv(cMo_0)\n"]
    lines += [pair_line(names[i], names[i + g], K, K, relative_pose(poses[i], poses[i + g]))
              for g in CASTLE_GAPS for i in range(len(images) - g)]
    write_bytes_atomic(out / "pairs_gt.txt", "".join(lines).encode())
    return f"visp_castle: {len(lines) - 1} pairs of {len(images)} frames"


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("extracted", type=Path, help="folder the two .deb packages were extracted into")
    ap.add_argument("out", type=Path, help="output folder (opencv_stereo/ and visp_castle/ inside)")
    a = ap.parse_args(argv)
    try:
        print(build_opencv_stereo(a.extracted / OPENCV_DATA, a.out / "opencv_stereo"))
        print(build_visp_castle(a.extracted / VISP_CASTLE, a.out / "visp_castle"))
    except (OSError, ValueError, AttributeError, ET.ParseError) as exc:  # a file missing or malformed
        raise SystemExit(f"external_scenes: {exc}") from None
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
