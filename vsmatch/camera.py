"""Intrinsics: parsing the supported text formats, and normalising pixel coordinates.

Supported files (``load_cameras``):

* a 3×3 matrix, three lines of three numbers (commas allowed), optionally followed by
  OpenCV distortion coefficients (4, 5, 8, 12 or 14 numbers, in OpenCV's order
  ``k1 k2 p1 p2 [k3 [k4 k5 k6 [s1 s2 s3 s4 [tx ty]]]]``) on further lines;
* a single line ``fx fy cx cy [dist…]``;
* a single line of 9 numbers (a row-major 3×3 whose last row is ``0 0 1``) ``[dist…]``;
* a COLMAP ``cameras.txt`` with models SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL,
  OPENCV and FULL_OPENCV. COLMAP puts the centre of the top-left pixel at (0.5, 0.5),
  OpenCV (and vsmatch) at (0, 0), so 0.5 is subtracted from cx and cy. A file with one
  camera serves both images; with two cameras the first line is image 0, the second
  image 1; with more, select one camera per image with ``cameras.txt#CAMERA_ID``.

``#`` starts a comment everywhere. Pixel coordinates follow OpenCV.
"""
from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Union

import cv2
import numpy as np

from vsmatch.errors import IntrinsicsError

# OpenCV accepts exactly these lengths of distortion vectors.
_DIST_LENGTHS = (4, 5, 8, 12, 14)

# COLMAP camera models -> (number of parameters, converter to (fx, fy, cx, cy, dist)).
_COLMAP_MODELS = {
    "SIMPLE_PINHOLE": 3,
    "PINHOLE": 4,
    "SIMPLE_RADIAL": 4,
    "RADIAL": 5,
    "OPENCV": 8,
    "FULL_OPENCV": 12,
}


@dataclass
class Camera:
    """A pinhole camera with optional OpenCV distortion.

    K: (3, 3) float64 in pixels (OpenCV's pixel-centre convention); dist: None or (D,) float64
    with D in {4, 5, 8, 12, 14}; width/height: the image size the intrinsics belong to when
    the file says so (COLMAP), else None.
    """

    K: np.ndarray
    dist: np.ndarray | None = None
    width: int | None = None
    height: int | None = None

    def __post_init__(self) -> None:
        self.K = _validate_K(np.asarray(self.K, dtype=np.float64))
        if self.dist is not None:
            d = np.asarray(self.dist, dtype=np.float64).reshape(-1)
            if d.size not in _DIST_LENGTHS:
                raise IntrinsicsError(
                    f"distortion needs 4, 5, 8, 12 or 14 coefficients, got {d.size}"
                )
            if not np.all(np.isfinite(d)):
                raise IntrinsicsError("distortion coefficients must be finite numbers")
            # All-zero coefficients are no distortion; dropping them keeps the fast path.
            self.dist = d if np.any(d != 0) else None

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def mean_focal(self) -> float:
        """(fx + fy) / 2, the factor OpenCV uses to turn a pixel threshold into normalised units."""
        return 0.5 * (self.fx + self.fy)

    def same_as(self, other: "Camera") -> bool:
        """True when both cameras have identical K and distortion."""
        if not np.array_equal(self.K, other.K):
            return False
        if (self.dist is None) != (other.dist is None):
            return False
        return self.dist is None or np.array_equal(self.dist, other.dist)


def _validate_K(K: np.ndarray) -> np.ndarray:
    if K.shape != (3, 3):
        raise IntrinsicsError(f"camera matrix must be 3x3, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise IntrinsicsError("camera matrix has non-finite entries")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise IntrinsicsError(
            f"focal length must be positive, got fx={K[0, 0]:g}, fy={K[1, 1]:g}"
        )
    if not np.allclose(K[2], [0.0, 0.0, 1.0], atol=1e-9) or abs(K[1, 0]) > 1e-9:
        raise IntrinsicsError(
            "camera matrix must have the form [[fx, s, cx], [0, fy, cy], [0, 0, 1]]"
        )
    return K.copy()


def make_K(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """(3, 3) float64 camera matrix from its four parameters."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


# ----------------------------------------------------------------------------- parsing


def _strip(line: str) -> str:
    return line.split("#", 1)[0].strip()


def _numbers(line: str, where: str) -> list[float]:
    toks = [t for t in re.split(r"[\s,;]+", line) if t]
    try:
        vals = [float(t) for t in toks]
    except ValueError:
        raise IntrinsicsError(f"{where}: cannot parse numbers from {line!r}") from None
    if not all(math.isfinite(v) for v in vals):
        raise IntrinsicsError(f"{where}: non-finite number in {line!r}")
    return vals


def _is_colmap(lines: list[str]) -> bool:
    first = lines[0].split()
    return len(first) >= 2 and first[1].upper() in _COLMAP_MODELS | {
        "OPENCV_FISHEYE": 0, "SIMPLE_RADIAL_FISHEYE": 0, "RADIAL_FISHEYE": 0,
        "THIN_PRISM_FISHEYE": 0, "FOV": 0, "SIMPLE_DIVISION": 0, "DIVISION": 0,
    }


def _parse_colmap(lines: list[str], where: str) -> dict[str, Camera]:
    cams: dict[str, Camera] = {}
    for line in lines:
        toks = line.split()
        if len(toks) < 4:
            raise IntrinsicsError(f"{where}: COLMAP camera line too short: {line!r}")
        cam_id, model = toks[0], toks[1].upper()
        if model not in _COLMAP_MODELS:
            raise IntrinsicsError(f"{where}: unsupported COLMAP camera model {model}")
        nums = _numbers(" ".join(toks[2:]), where)
        w, h, p = nums[0], nums[1], nums[2:]
        if len(p) != _COLMAP_MODELS[model]:
            raise IntrinsicsError(
                f"{where}: COLMAP {model} needs {_COLMAP_MODELS[model]} parameters, got {len(p)}"
            )
        dist: list[float] | None = None
        if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
            fx = fy = p[0]
            cx, cy = p[1], p[2]
            if model == "SIMPLE_RADIAL":
                dist = [p[3], 0.0, 0.0, 0.0]
            elif model == "RADIAL":
                dist = [p[3], p[4], 0.0, 0.0]
        else:
            fx, fy, cx, cy = p[:4]
            if model == "OPENCV":
                dist = p[4:8]
            elif model == "FULL_OPENCV":
                # COLMAP k1 k2 p1 p2 k3 k4 k5 k6 is OpenCV's rational model, same order.
                dist = p[4:12]
        # COLMAP's pixel centres are at +0.5; OpenCV's at integers.
        K = make_K(fx, fy, cx - 0.5, cy - 0.5)
        try:
            cams[cam_id] = Camera(K, None if dist is None else np.array(dist), int(w), int(h))
        except IntrinsicsError as exc:
            raise IntrinsicsError(f"{where}: camera {cam_id}: {exc}") from None
    return cams


def _parse_plain(lines: list[str], where: str) -> Camera:
    rows = [_numbers(line, where) for line in lines]
    if len(rows) >= 3 and all(len(r) == 3 for r in rows[:3]):
        K = np.array(rows[:3], dtype=np.float64)
        rest = [v for r in rows[3:] for v in r]
    else:
        flat = [v for r in rows for v in r]
        if len(rows[0]) >= 9 and flat[6:9] == [0.0, 0.0, 1.0]:
            K = np.array(flat[:9], dtype=np.float64).reshape(3, 3)
            rest = flat[9:]
        elif len(rows[0]) >= 4:
            K = make_K(*flat[:4])
            rest = flat[4:]
        else:
            raise IntrinsicsError(
                f"{where}: expected a 3x3 matrix, 'fx fy cx cy [dist...]' or a COLMAP cameras.txt"
            )
    try:
        return Camera(K, np.array(rest) if rest else None)
    except IntrinsicsError as exc:
        raise IntrinsicsError(f"{where}: {exc}") from None


def _read_lines(p: Path, what: str) -> list[str]:
    """The non-empty lines of a text file, comments stripped; ``what`` names it in errors."""
    if not p.is_file():
        raise IntrinsicsError(f"{what} file not found: {p}")
    try:
        text = p.read_text(encoding="utf-8", errors="strict")
    except (OSError, UnicodeDecodeError) as exc:
        raise IntrinsicsError(f"cannot read {what} file {p}: {exc}") from None
    lines = [s for s in (_strip(line) for line in text.splitlines()) if s]
    if not lines:
        raise IntrinsicsError(f"{p}: {what} file is empty")
    return lines


def _read_file(path: str | os.PathLike) -> tuple[list[Camera], str]:
    """All cameras in a file, in file order (COLMAP ``#ID`` selection applied)."""
    spec = str(path)
    select = None
    p = Path(spec)
    if not p.exists() and "#" in spec:
        base, select = spec.rsplit("#", 1)
        p = Path(base)
    where = str(p)
    if p.exists() and not p.is_file():
        raise IntrinsicsError(f"intrinsics path is not a file: {where}")
    lines = _read_lines(p, "intrinsics")
    if _is_colmap(lines):
        cams = _parse_colmap(lines, where)
        if select is not None:
            if select not in cams:
                raise IntrinsicsError(f"{where}: no camera with id {select}")
            return [cams[select]], where
        return list(cams.values()), where
    if select is not None:
        raise IntrinsicsError(f"{where}: '#ID' selection works only for COLMAP cameras.txt")
    return [_parse_plain(lines, where)], where


def load_camera(path: str | os.PathLike) -> Camera:
    """The single camera in a file (or the one selected with ``cameras.txt#ID``)."""
    cams, where = _read_file(path)
    if len(cams) != 1:
        raise IntrinsicsError(
            f"{where} has {len(cams)} cameras; select one with {where}#CAMERA_ID"
        )
    return cams[0]


def load_cameras(
    path: str | os.PathLike, path2: str | os.PathLike | None = None
) -> tuple[Camera, Camera]:
    """Cameras of image 0 and image 1.

    With ``path2`` each file gives one camera. Without it, a file with one camera serves
    both images and a COLMAP file with exactly two cameras gives one each (file order).
    """
    if path2 is not None:
        return load_camera(path), load_camera(path2)
    cams, where = _read_file(path)
    if len(cams) == 1:
        return cams[0], cams[0]
    if len(cams) == 2:
        return cams[0], cams[1]
    raise IntrinsicsError(
        f"{where} has {len(cams)} cameras; pass one per image as FILE#CAMERA_ID"
    )


@dataclass
class CameraTable:
    """Intrinsics of many images, looked up by image name (``load_camera_table``).

    by_name maps an image name (as written in the file) to its Camera; ``default`` serves every
    image when the file holds a single camera.
    """

    by_name: dict[str, Camera]
    default: Camera | None = None
    source: str = ""

    def get(self, name: str) -> Camera:
        """The camera of image ``name``: exact name, else a unique file-name match, else default.

        The file-name fallback lets ``images/0001.jpg`` in a dataset's file serve ``0001.jpg``
        of a batch over that ``images`` folder.
        """
        cam = self.by_name.get(name)
        if cam is not None:
            return cam
        base = Path(name).name
        hits = [c for n, c in self.by_name.items() if Path(n).name == base]
        if len(hits) == 1:
            return hits[0]
        if self.default is not None:
            return self.default
        if len(hits) > 1:
            raise IntrinsicsError(f"{self.source}: several images are named {base}; use full names")
        raise IntrinsicsError(f"{self.source} has no intrinsics for image {name}")


def _parse_image_table(lines: list[str], where: str) -> dict[str, Camera]:
    """``name width height fx fy cx cy [R_w2c(9) t_w2c(3) ...]`` per line (../shared/data)."""
    cams: dict[str, Camera] = {}
    for line in lines:
        toks = line.split()
        if len(toks) < 7:
            raise IntrinsicsError(f"{where}: expected 'name width height fx fy cx cy', got {line!r}")
        w, h, fx, fy, cx, cy = _numbers(" ".join(toks[1:7]), where)
        try:
            cams[toks[0]] = Camera(make_K(fx, fy, cx, cy), None, int(w), int(h))
        except IntrinsicsError as exc:
            raise IntrinsicsError(f"{where}: image {toks[0]}: {exc}") from None
    return cams


def _colmap_image_cameras(images_txt: Path) -> dict[str, str]:
    """COLMAP images.txt -> {image name: camera id}.

    Records are two lines (``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME``, then the 2-D
    points, possibly empty), so only ``#`` lines are dropped before pairing them up.
    """
    try:
        raw = images_txt.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise IntrinsicsError(f"cannot read {images_txt}: {exc}") from None
    rows = [ln for ln in raw if not ln.lstrip().startswith("#")]
    out: dict[str, str] = {}
    for k in range(0, len(rows), 2):
        toks = rows[k].split()
        if not toks:
            continue
        if len(toks) < 10:
            raise IntrinsicsError(f"{images_txt}: bad image line {rows[k]!r}")
        out[" ".join(toks[9:])] = toks[8]
    return out


def load_camera_table(path: str | os.PathLike) -> CameraTable:
    """Intrinsics per image name from one file.

    * the per-image format of ``../shared/data/*/cameras.txt``: ``name width height fx fy cx cy
      ...`` (the rest of the line, the world pose, is ignored), with the folder-wide OpenCV
      distortion its ``#`` header may note (``k1=.. k2=.. p1=.. p2=..``);
    * a COLMAP ``cameras.txt``: one camera serves every image; several need the ``images.txt``
      next to it, which says which camera each image name uses;
    * any single-camera file ``load_camera`` reads (3×3, ``fx fy cx cy``): for every image.
    """
    p = Path(path)
    where = str(p)
    lines = _read_lines(p, "cameras")
    first = lines[0].split()
    if _is_colmap(lines):
        cams = _parse_colmap(lines, where)
        if len(cams) == 1:
            return CameraTable({}, next(iter(cams.values())), where)
        images_txt = p.with_name("images.txt")
        if not images_txt.is_file():
            raise IntrinsicsError(
                f"{where} has {len(cams)} cameras: the images.txt next to it is needed to know "
                "which image uses which"
            )
        by_name: dict[str, Camera] = {}
        for name, cam_id in _colmap_image_cameras(images_txt).items():
            if cam_id not in cams:
                raise IntrinsicsError(f"{images_txt}: image {name} uses unknown camera {cam_id}")
            by_name[name] = cams[cam_id]
        return CameraTable(by_name, None, where)
    try:
        float(first[0])
        numeric_first = True
    except ValueError:
        numeric_first = False
    if numeric_first:
        return CameraTable({}, load_camera(p), where)
    table = _parse_image_table(lines, where)
    from vsmatch.data.pairs import read_distortion_header  # the header format lives there

    dist = read_distortion_header(p)
    if dist is not None:
        table = {n: Camera(c.K, dist, c.width, c.height) for n, c in table.items()}
    return CameraTable(table, None, where)


CameraLike = Union[Camera, np.ndarray, str, os.PathLike]


def as_camera(obj: CameraLike, dist: np.ndarray | None = None) -> Camera:
    """A Camera from a Camera, a (3, 3) array (with optional ``dist``) or a file path."""
    if isinstance(obj, Camera):
        if dist is not None:
            return Camera(obj.K, dist, obj.width, obj.height)
        return obj
    if isinstance(obj, (str, os.PathLike)):
        cam = load_camera(obj)
        return cam if dist is None else Camera(cam.K, dist, cam.width, cam.height)
    arr = np.asarray(obj, dtype=np.float64)
    return Camera(arr, dist)


# ----------------------------------------------------------------------------- normalisation


def normalize_points(pts_px: np.ndarray, cam: Camera) -> np.ndarray:
    """Pixel points -> normalised camera coordinates.

    pts_px: (N, 2) pixels  ->  (N, 2) float64, x̂ = K⁻¹ [u, v, 1] (first two entries), or the
    undistorted equivalent (``cv2.undistortPointsIter``, converged tightly) when ``cam.dist``.
    """
    pts = np.asarray(pts_px, dtype=np.float64).reshape(-1, 2)
    if len(pts) == 0:
        return np.zeros((0, 2), np.float64)
    if cam.dist is None:
        K = cam.K
        y = (pts[:, 1] - K[1, 2]) / K[1, 1]
        x = (pts[:, 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
        return np.stack([x, y], axis=1)
    # The default undistortPoints runs 5 fixed iterations, which leaves ~0.1 px of error for
    # strong distortion at the corners; iterate to convergence instead.
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    out = cv2.undistortPointsIter(pts.reshape(-1, 1, 2), cam.K, cam.dist, None, None, crit)
    return out.reshape(-1, 2).astype(np.float64)


def denormalize_points(xn: np.ndarray, cam: Camera) -> np.ndarray:
    """Normalised (N, 2) -> (N, 2) pixels of an ideal (undistorted) camera with ``cam.K``."""
    x = np.asarray(xn, dtype=np.float64).reshape(-1, 2)
    K = cam.K
    u = K[0, 0] * x[:, 0] + K[0, 1] * x[:, 1] + K[0, 2]
    v = K[1, 1] * x[:, 1] + K[1, 2]
    return np.stack([u, v], axis=1)
