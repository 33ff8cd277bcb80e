"""Intrinsics files: every supported format, one camera per image or a table per image name.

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

* a 3×4 projection matrix ``P = K [R | t]`` (three lines of four numbers, or one line of twelve
  whose second number is 0, where the ``fx fy cx cy`` reading would have ``fy = 0``): K is its
  RQ decomposition (``cv2.decomposeProjectionMatrix``), the pose is ignored;
* a KITTI ``calib.txt`` (``P0: …`` lines of twelve numbers; ``Tr:`` and other non-``P`` keys
  are ignored), or several lines of twelve numbers without names (then called P0, P1, … in file
  order): ``P0`` (the first projection) by default, another with ``calib.txt#P2``;
* OpenCV ``FileStorage`` YAML (``%YAML:1.0``, ``!!opencv-matrix``), XML and JSON, as written by
  ``cv2.FileStorage`` and calibration tools, and plain JSON / YAML mappings: the camera matrix
  under ``camera_matrix``, ``cameraMatrix``, ``K`` or ``M1``/``M2`` (OpenCV's stereo sample:
  one camera per image), the distortion under ``distortion_coefficients``, ``dist_coeffs``,
  ``distCoeffs``, ``D`` or ``D1``/``D2``, the size under ``image_width``/``image_height`` or
  ``width``/``height``;
* a ROS ``camera_info`` YAML, both the calibration file (``camera_matrix: {rows, cols, data}``,
  ``distortion_model``, ``distortion_coefficients``) and the message (``K: [9]``, ``D``,
  ``distortion_model``, ``width``/``height``); ``plumb_bob`` and ``rational_polynomial`` are
  OpenCV's models, others are refused.

``FILE#ID`` selects one camera of a file that holds several (a COLMAP camera id, a KITTI
projection name). The format is recognised by content, never by the file name; a file that fits
none gives one line naming every format tried. ``#`` starts a comment in the text formats.
Pixel coordinates follow OpenCV.
"""
from __future__ import annotations

import math
import os
import re
from pathlib import Path
from typing import Union

import cv2
import numpy as np

from vsmatch.camera.types import Camera, make_K
from vsmatch.errors import IntrinsicsError

# COLMAP camera models -> (number of parameters, converter to (fx, fy, cx, cy, dist)).
_COLMAP_MODELS = {
    "SIMPLE_PINHOLE": 3,
    "PINHOLE": 4,
    "SIMPLE_RADIAL": 4,
    "RADIAL": 5,
    "OPENCV": 8,
    "FULL_OPENCV": 12,
}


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
    elif len(rows) == 3 and all(len(r) == 4 for r in rows):
        return _camera_from_projection(np.array(rows, dtype=np.float64), where)
    elif len(rows) == 1 and len(rows[0]) == 12 and rows[0][1] == 0.0:
        # Twelve numbers on one line are 'fx fy cx cy' + 8 distortion coefficients unless the
        # second one (that reading's fy) is 0: then they are a row-major 3x4 P (P[0, 1] = 0).
        return _camera_from_projection(np.array(rows[0], dtype=np.float64).reshape(3, 4), where)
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


def _camera_from_projection(P: np.ndarray, where: str) -> Camera:
    """K of a 3x4 projection P = K [R | t] (RQ decomposition, positive focal lengths, K[2,2] = 1)."""
    P = np.asarray(P, dtype=np.float64)
    if P.shape != (3, 4) or not np.all(np.isfinite(P)):
        raise IntrinsicsError(f"{where}: a projection matrix needs 12 finite numbers (3x4)")
    M = P[:, :3]
    det = np.linalg.det(M)
    # |det| against the product of the column norms (Hadamard's bound, which it reaches for
    # orthogonal columns): scale-free, so a large principal point beside a small focal length
    # (K = [[1, 0, 0], [0, 1, 1e4], [0, 0, 1]]) is not taken for a singular matrix.
    scale = float(np.prod(np.linalg.norm(M, axis=0)))
    if not (np.isfinite(det) and scale > 0 and abs(det) > 1e-12 * scale):
        raise IntrinsicsError(f"{where}: the 3x3 part of the projection matrix is singular")
    K = cv2.decomposeProjectionMatrix(P)[0]
    # RQ is unique up to the signs of K's columns: make the diagonal positive, then K[2,2] = 1.
    K = K @ np.diag(np.sign(np.diag(K)))
    K = K / K[2, 2]
    if abs(K[0, 1]) < 1e-12 * K[0, 0]:
        K[0, 1] = 0.0  # rounding noise of the decomposition, not a skew
    K[1, 0] = K[2, 0] = K[2, 1] = 0.0
    K[2, 2] = 1.0
    try:
        return Camera(K)
    except IntrinsicsError as exc:
        raise IntrinsicsError(f"{where}: projection matrix: {exc}") from None


# KITTI calib.txt: 'P0: 12 numbers' (also 'P_rect_00:' of calib_cam_to_cam.txt). Keys that do
# not start with P ('Tr', 'R0_rect', 'Tr_velo_to_cam') are poses, never a camera.
_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_KITTI_LINE = re.compile(rf"^\s*([A-Za-z_]\w*)\s*:\s*((?:{_NUM}\s+){{11}}{_NUM})\s*$")
_YAML_KEY = re.compile(r"^[A-Za-z_][\w\-]*\s*:")
# Size limit of an intrinsics file: 1 MiB holds a COLMAP cameras.txt of ~10 000 cameras; a
# bigger file is not intrinsics and would only cost time to parse.
MAX_INTRINSICS_BYTES = 1 << 20
FORMATS_TRIED = ("3x3 matrix", "'fx fy cx cy [dist]'", "3x4 projection", "KITTI calib.txt",
                 "COLMAP cameras.txt", "OpenCV FileStorage YAML/XML/JSON", "ROS camera_info YAML")


def _unrecognised(where: str, detail: str = "") -> IntrinsicsError:
    why = f" ({detail})" if detail else ""
    return IntrinsicsError(
        f"{where}: cannot parse intrinsics{why}; tried: {', '.join(FORMATS_TRIED)}"
    )


def _parse_kitti(text: str, where: str) -> dict[str, Camera]:
    """Every 'P…:' projection of a KITTI calib file, in file order (other keys skipped)."""
    cams: dict[str, Camera] = {}
    for line in text.splitlines():
        m = _KITTI_LINE.match(line)
        if m and m.group(1).upper().startswith("P"):
            vals = np.array([float(v) for v in m.group(2).split()], dtype=np.float64)
            cams[m.group(1)] = _camera_from_projection(vals.reshape(3, 4), f"{where}: {m.group(1)}")
    if not cams:
        raise IntrinsicsError(f"{where}: KITTI calib file without a 'P0:' projection line")
    return cams


def _is_projection_list(lines: list[str]) -> bool:
    """Several lines of exactly 12 numbers (unnamed KITTI projections P0, P1, ...)."""
    if len(lines) < 2:
        return False
    toks = [[t for t in re.split(r"[\s,;]+", ln) if t] for ln in lines]
    if not all(len(t) == 12 for t in toks):
        return False
    try:
        [float(v) for t in toks for v in t]
    except ValueError:
        return False
    return True


def _sniff(text: str) -> str:
    """'opencv', 'json', 'kitti', 'yaml', 'colmap' or 'plain' from the file's content."""
    head = text.lstrip("\ufeff \t\r\n")
    if head.startswith(("%YAML", "<?xml", "<opencv_storage")):
        return "opencv"
    if head.startswith("{"):
        return "json"
    if any(_KITTI_LINE.match(line) for line in text.splitlines()):
        return "kitti"
    first = next((ln for ln in (_strip(x) for x in text.splitlines()) if ln), "")
    if _YAML_KEY.match(first):
        return "yaml"
    return "plain"


# Keys of the structured formats, in order of preference.
_K_KEYS = ("camera_matrix", "cameraMatrix", "camera_matrix_left", "K", "intrinsic_matrix",
           "intrinsics", "M")
_D_KEYS = ("distortion_coefficients", "dist_coeffs", "distCoeffs", "distortion", "dist", "D")
_W_KEYS = ("image_width", "width", "imageWidth")
_H_KEYS = ("image_height", "height", "imageHeight")
# ROS distortion models that are OpenCV's own (same coefficients, same order).
_ROS_OPENCV_MODELS = ("plumb_bob", "rational_polynomial", "")
_MAX_NODES = 100_000


def _cv_node_to_py(node, budget: list[int], depth: int = 0):
    """A cv2.FileNode as plain Python (dict / list / float / str / ndarray), size-bounded."""
    budget[0] -= 1
    if budget[0] < 0 or depth > 64:
        raise ValueError("too many or too deeply nested entries")
    if node.isMap():
        keys = list(node.keys())
        if {"rows", "cols", "data"} <= set(keys):
            mat = node.mat()
            if mat is not None:
                return np.asarray(mat, dtype=np.float64)
        return {k: _cv_node_to_py(node.getNode(k), budget, depth + 1) for k in keys}
    if node.isSeq():
        return [_cv_node_to_py(node.at(i), budget, depth + 1) for i in range(node.size())]
    if node.isInt() or node.isReal():
        return float(node.real())
    if node.isString():
        return node.string()
    return None


def _load_opencv(text: str, where: str) -> dict:
    """An OpenCV FileStorage document (YAML/XML/JSON) as a dict; IntrinsicsError when broken."""
    try:
        fs = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
    except Exception as exc:  # noqa: BLE001 - cv2 raises cv2.error or SystemError here
        raise _unrecognised(where, f"not a valid OpenCV FileStorage file: {_cv_message(exc)}") from None
    try:
        if not fs.isOpened():
            raise _unrecognised(where, "OpenCV FileStorage could not open it")
        root = fs.root()
        try:
            doc = _cv_node_to_py(root, [_MAX_NODES])
        except Exception as exc:  # noqa: BLE001 - malformed nodes raise cv2.error/SystemError
            raise _unrecognised(where, f"bad OpenCV FileStorage content: {_cv_message(exc)}") from None
    finally:
        fs.release()
    if not isinstance(doc, dict):
        raise _unrecognised(where, "OpenCV FileStorage file without a top-level mapping")
    return doc


def _cv_message(exc: BaseException) -> str:
    cause = exc.__cause__ or exc
    msg = " ".join(str(cause).split())
    return msg.split(") ", 1)[-1][:200] if "error: (" in msg else msg[:200]


def _load_json(text: str, where: str) -> dict:
    import json

    if '"opencv-matrix"' in text:
        return _load_opencv(text, where)
    try:
        doc = json.loads(text)
    except (ValueError, RecursionError) as exc:
        raise _unrecognised(where, f"bad JSON: {' '.join(str(exc).split())[:200]}") from None
    if not isinstance(doc, dict):
        raise _unrecognised(where, "JSON without a top-level object")
    return doc


def _load_yaml(text: str, where: str) -> dict:
    try:
        import yaml
    except ImportError:  # pragma: no cover - PyYAML is a dependency
        raise IntrinsicsError("reading YAML intrinsics needs PyYAML: pip install pyyaml") from None
    try:
        doc = yaml.safe_load(text)
    except (yaml.YAMLError, RecursionError, ValueError, TypeError) as exc:
        raise _unrecognised(where, f"bad YAML: {' '.join(str(exc).split())[:200]}") from None
    if not isinstance(doc, dict):
        raise _unrecognised(where, "YAML without a top-level mapping")
    return doc


def _matrix_value(value, where: str, key: str, shape: tuple[int, ...] | None) -> np.ndarray:
    """A matrix entry (ndarray, nested lists, flat list, or ROS/OpenCV {rows, cols, data})."""
    if isinstance(value, dict) and "data" in value:
        value = value["data"]
    try:
        arr = np.array(value, dtype=np.float64)
    except (ValueError, TypeError, OverflowError):
        raise IntrinsicsError(f"{where}: '{key}' is not a matrix of numbers") from None
    if arr.dtype != np.float64 or arr.size > 10_000:
        raise IntrinsicsError(f"{where}: '{key}' is not a matrix of numbers")
    if not np.all(np.isfinite(arr)):
        raise IntrinsicsError(f"{where}: '{key}' has non-finite entries")
    if shape is not None:
        if arr.size != int(np.prod(shape)):
            raise IntrinsicsError(
                f"{where}: '{key}' needs {int(np.prod(shape))} numbers ({'x'.join(map(str, shape))}), "
                f"got {arr.size}")
        arr = arr.reshape(shape)
    return arr.reshape(-1) if shape is None else arr


def _first_key(doc: dict, keys: tuple[str, ...]) -> str | None:
    return next((k for k in keys if k in doc and doc[k] is not None), None)


def _size_value(doc: dict, keys: tuple[str, ...], where: str) -> int | None:
    k = _first_key(doc, keys)
    if k is None:
        return None
    v = doc[k]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
            or v != int(v) or v < 0 or v > 1_000_000:
        raise IntrinsicsError(f"{where}: '{k}' must be a whole number of pixels, got {v!r}")
    return int(v) or None  # ROS writes 0 for "unknown"


def _camera_from_mapping(doc: dict, where: str, suffix: str = "") -> Camera:
    """One Camera from a parsed YAML/XML/JSON mapping (see the module docstring for the keys)."""
    kkey = _first_key(doc, tuple(k + suffix for k in _K_KEYS))
    if kkey is None:
        raise _unrecognised(
            where, f"a mapping without a camera matrix (looked for {', '.join(_K_KEYS)})")
    K = _matrix_value(doc[kkey], where, kkey, (3, 3))
    model = doc.get("distortion_model", "")
    if model is None:
        model = ""
    if not isinstance(model, str):
        raise IntrinsicsError(f"{where}: distortion_model must be a name, got {model!r}")
    dist = None
    dkey = _first_key(doc, tuple(k + suffix for k in _D_KEYS))
    if dkey is not None:
        d = _matrix_value(doc[dkey], where, dkey, None)
        if d.size and np.any(d != 0) and model.strip().lower() not in _ROS_OPENCV_MODELS:
            raise IntrinsicsError(
                f"{where}: distortion model {model!r} is not supported (plumb_bob, "
                "rational_polynomial: OpenCV's models)")
        dist = d if d.size else None
    try:
        return Camera(K, dist, _size_value(doc, _W_KEYS, where), _size_value(doc, _H_KEYS, where))
    except IntrinsicsError as exc:
        raise IntrinsicsError(f"{where}: {exc}") from None


def _parse_structured(doc: dict, where: str) -> dict[str, Camera]:
    """Cameras of a mapping: 'M1'/'M2' (OpenCV's stereo sample) give two, else one ('0')."""
    if _first_key(doc, ("M1",)) is not None and _first_key(doc, tuple(_K_KEYS)) is None:
        cams = {"M1": _camera_from_mapping(doc, where, "1")}
        if _first_key(doc, ("M2",)) is not None:
            cams["M2"] = _camera_from_mapping(doc, where, "2")
        return cams
    return {"0": _camera_from_mapping(doc, where)}


def _read_text(p: Path, what: str) -> str:
    """The text of a small UTF-8 file; IntrinsicsError when missing, binary, huge or empty."""
    if not p.is_file():
        raise IntrinsicsError(f"{what} file not found: {p}")
    try:
        size = p.stat().st_size
        if size > MAX_INTRINSICS_BYTES:
            raise IntrinsicsError(
                f"{p}: {size} bytes is too large for a {what} file (limit {MAX_INTRINSICS_BYTES})")
        data = p.read_bytes()
    except OSError as exc:
        raise IntrinsicsError(f"cannot read {what} file {p}: {exc.strerror or exc}") from None
    if b"\x00" in data:
        raise IntrinsicsError(f"{p}: {what} file is binary, not text")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise IntrinsicsError(f"cannot read {what} file {p}: not UTF-8 text ({exc.reason})") from None
    if not text.strip():
        raise IntrinsicsError(f"{p}: {what} file is empty")
    return text


def _read_lines(p: Path, what: str) -> list[str]:
    """The non-empty lines of a text file, comments stripped; ``what`` names it in errors."""
    text = _read_text(p, what)
    lines = [s for s in (_strip(line) for line in text.splitlines()) if s]
    if not lines:
        raise IntrinsicsError(f"{p}: {what} file is empty")
    return lines


def _read_file(path: str | os.PathLike) -> tuple[list[Camera], str]:
    """All cameras in a file, in file order (``FILE#ID`` selection applied).

    KITTI files give their first projection (P0) unless one is selected.
    """
    spec = str(path)
    select = None
    p = Path(spec)
    if not p.exists() and "#" in spec:
        base, select = spec.rsplit("#", 1)
        p = Path(base)
    where = str(p)
    if p.exists() and not p.is_file():
        raise IntrinsicsError(f"intrinsics path is not a file: {where}")
    text = _read_text(p, "intrinsics")
    kind = _sniff(text)
    cams: dict[str, Camera]
    if kind in ("opencv", "json", "yaml"):
        load = {"opencv": _load_opencv, "json": _load_json, "yaml": _load_yaml}[kind]
        cams = _parse_structured(load(text, where), where)
    elif kind == "kitti":
        cams = _parse_kitti(text, where)
        if select is None:
            return [next(iter(cams.values()))], where
    else:
        lines = [s for s in (_strip(line) for line in text.splitlines()) if s]
        if not lines:
            raise IntrinsicsError(f"{p}: intrinsics file is empty")
        if _is_colmap(lines):
            cams = _parse_colmap(lines, where)
        elif _is_projection_list(lines):
            # KITTI odometry's calib.txt as some copies have it: P0, P1, ... without the names.
            cams = {f"P{i}": _camera_from_projection(
                np.array(_numbers(ln, where)).reshape(3, 4), f"{where}: P{i}")
                for i, ln in enumerate(lines)}
            if select is None:
                return [cams["P0"]], where
        else:
            if select is not None:
                raise IntrinsicsError(
                    f"{where}: '#ID' selection works only for files with several cameras "
                    "(COLMAP cameras.txt, KITTI calib.txt)")
            try:
                return [_parse_plain(lines, where)], where
            except IntrinsicsError as exc:
                if "cannot parse numbers" in str(exc):
                    raise _unrecognised(where, str(exc).split(": ", 1)[-1]) from None
                raise
    if select is not None:
        if select not in cams:
            raise IntrinsicsError(
                f"{where}: no camera with id {select} (has {', '.join(cams) or 'none'})")
        return [cams[select]], where
    return list(cams.values()), where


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


