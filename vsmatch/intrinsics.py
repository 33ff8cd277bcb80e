"""Intrinsics when no file gives them: from EXIF, from a prior, and the focal length from the pair.

The pieces, each usable on its own (the pipeline, ``vsmatch eval`` and batch use them):

* :func:`exif_intrinsics` / :func:`camera_from_exif`: K from an image's EXIF (Pillow):
  ``FocalLengthIn35mmFilm`` (CIPA's definition, on the diagonal:
  ``f_px = f35 · hypot(w, h) / hypot(36, 24)``; for a 3:2 image that is ``f35 / 36 · max(w, h)``),
  else ``FocalLength`` with ``FocalPlaneXResolution`` / ``FocalPlaneYResolution`` /
  ``FocalPlaneResolutionUnit`` (scaled by ``PixelXDimension`` when the image was resized after
  it was written). The principal point is the image centre, ``((w - 1) / 2, (h - 1) / 2)`` in
  OpenCV's pixel convention. ``cv2.imread`` applies the EXIF orientation to the pixels, so a
  transposing orientation (5-8) swaps fx and fy too.
* :func:`prior_camera`: COLMAP's prior, ``f = 1.2 · max(w, h)``, principal point at the centre.
* :func:`estimate_focals`: the focal length(s) from matched pixels: PoseLib's
  ``estimate_shared_focal_relative_pose`` when both images come from one camera,
  ``estimate_fundamental`` + ``focals_from_fundamental_iterative`` when they do not, and a 1-D
  search on the essential-matrix constraint when one of the two focal lengths is known. It says
  when the focal length is not recoverable (one plane / pure rotation, a flat cost profile as in
  forward motion or optical axes that meet, an implausible value) instead of returning a number.

Sources of a camera (``SOURCES``): ``file`` (--K / a Camera / an array), ``exif``, ``estimated``
(from the pair), ``prior`` (1.2 · max(w, h), used when nothing else worked).
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from vsmatch.camera import Camera, make_K
from vsmatch.errors import ImageError
from vsmatch.geometry import sampson_sq

SOURCES = ("file", "exif", "estimated", "prior")
PRIOR_FOCAL_FACTOR = 1.2  # COLMAP's default focal length prior, times max(w, h)
# Focal lengths, as a multiple of max(w, h), that a real camera has: 0.25 is a 9 mm (35 mm
# equivalent) ultra-wide, 20 a 720 mm telephoto. EXIF outside this range is refused.
EXIF_FOCAL_RANGE = (0.25, 20.0)
# An estimate outside this range is a failed estimate (the solvers return such values on
# degenerate input), not a lens: 0.3 ≈ 11 mm, 6 ≈ 216 mm (35 mm equivalent).
ESTIMATED_FOCAL_RANGE = (0.3, 6.0)
DIAGONAL_35MM = math.hypot(36.0, 24.0)  # 43.27 mm
# Relative uncertainty assumed for FocalLength x FocalPlaneXResolution (the focal length is
# written to 0.1 mm or so, the focal-plane resolution is often rounded by the maker).
EXIF_FOCAL_PLANE_TOLERANCE = 0.02
# EXIF FocalPlaneResolutionUnit -> millimetres per unit (2 = inch, the default; 3 = cm; 4 = mm;
# 5 = micrometre).
_UNIT_MM = {1: 25.4, 2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}
_TRANSPOSING_ORIENTATIONS = (5, 6, 7, 8)
# EXIF tags (Pillow's ExifTags.Base values), spelled out to keep the import light.
_TAG_MAKE, _TAG_MODEL, _TAG_ORIENTATION = 0x010F, 0x0110, 0x0112
_IFD_EXIF = 0x8769
_TAG_FOCAL, _TAG_FOCAL35 = 0x920A, 0xA405
_TAG_FP_XRES, _TAG_FP_YRES, _TAG_FP_UNIT = 0xA20E, 0xA20F, 0xA210
_TAG_PIXEL_X, _TAG_PIXEL_Y = 0xA002, 0xA003


# ----------------------------------------------------------------------------- EXIF


@dataclass(frozen=True)
class ExifInfo:
    """What an image's EXIF says about its camera (None where a tag is absent or unusable).

    stored_size: (w, h) of the pixels as stored in the file (before the orientation is applied).
    """

    stored_size: tuple[int, int]
    orientation: int = 1
    make: str | None = None
    model: str | None = None
    focal_mm: float | None = None
    focal_35mm: float | None = None
    focal_plane_xres: float | None = None
    focal_plane_yres: float | None = None
    focal_plane_unit: int | None = None
    pixel_x_dimension: int | None = None
    pixel_y_dimension: int | None = None

    @property
    def camera_id(self) -> str | None:
        """'Make Model', the key that says two photos come from one camera (None: unknown)."""
        name = " ".join(s for s in (self.make, self.model) if s)
        return name or None


def _number(value) -> float | None:
    """A finite positive EXIF number (Pillow gives IFDRational, int, float or tuples) or None."""
    if isinstance(value, (tuple, list)):
        if len(value) == 2:  # an unreduced rational (numerator, denominator)
            try:
                value = float(value[0]) / float(value[1])
            except (TypeError, ValueError, ZeroDivisionError):
                return None
        elif len(value) == 1:
            value = value[0]
        else:
            return None
    try:
        x = float(value)
    except (TypeError, ValueError, ZeroDivisionError, OverflowError):
        return None
    return x if math.isfinite(x) and x > 0 else None


def _text(value) -> str | None:
    if isinstance(value, bytes):
        value = value.decode("ascii", "replace")
    if not isinstance(value, str):
        return None
    value = " ".join(value.replace("\x00", " ").split())
    return value[:120] or None


def read_exif(path: str | os.PathLike) -> ExifInfo | None:
    """The camera tags of an image file; None when it has no EXIF (or EXIF Pillow cannot read).

    Raises ImageError only when the file does not exist.
    """
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - Pillow is a dependency
        return None
    import warnings

    p = Path(path)
    try:
        # Pillow warns ("Corrupt EXIF data") on broken blocks; the caller says what it ignores.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with Image.open(p) as im:
                size = (int(im.size[0]), int(im.size[1]))
                try:
                    exif = im.getexif()
                    ifd0 = dict(exif.items())
                    sub = dict(exif.get_ifd(_IFD_EXIF).items())
                except Exception:  # noqa: BLE001 - a broken EXIF block is "no EXIF", never fatal
                    return None
    except FileNotFoundError:
        raise ImageError(f"image not found: {p}") from None
    except Exception:  # noqa: BLE001 - Pillow's plugins raise many types on garbage
        # Whether the pixels can be read is for load_image (cv2) to say; Pillow refusing the
        # file (a format it lacks, its decompression-bomb limit on a 200 MP photo) only means
        # there is no EXIF to use.
        return None
    if not ifd0 and not sub:
        return None
    orientation = ifd0.get(_TAG_ORIENTATION, 1)
    orientation = int(orientation) if isinstance(orientation, int) and 1 <= orientation <= 8 else 1
    unit = sub.get(_TAG_FP_UNIT)
    px = sub.get(_TAG_PIXEL_X)
    py = sub.get(_TAG_PIXEL_Y)
    return ExifInfo(
        stored_size=size,
        orientation=orientation,
        make=_text(ifd0.get(_TAG_MAKE)),
        model=_text(ifd0.get(_TAG_MODEL)),
        focal_mm=_number(sub.get(_TAG_FOCAL)),
        focal_35mm=_number(sub.get(_TAG_FOCAL35)),
        focal_plane_xres=_number(sub.get(_TAG_FP_XRES)),
        focal_plane_yres=_number(sub.get(_TAG_FP_YRES)),
        focal_plane_unit=int(unit) if isinstance(unit, int) and unit in _UNIT_MM else None,
        pixel_x_dimension=int(px) if isinstance(px, int) and 0 < px < 1_000_000 else None,
        pixel_y_dimension=int(py) if isinstance(py, int) and 0 < py < 1_000_000 else None,
    )


def exif_focal_px(info: ExifInfo) -> tuple[tuple[float, float] | None, str | None, float]:
    """((fx, fy) in pixels of the stored image (before orientation) or None, why not, tolerance).

    FocalLengthIn35mmFilm first (it does not depend on the pixel count), else FocalLength with
    the focal-plane resolution. ``why`` is None when the EXIF simply has no focal length.
    tolerance: the relative uncertainty the tag carries: half a millimetre of the whole-mm
    35 mm equivalent (0.5 / f35), else EXIF_FOCAL_PLANE_TOLERANCE.
    """
    w, h = info.stored_size
    if w <= 0 or h <= 0:
        return None, "image has no pixels", 0.0
    lo, hi = EXIF_FOCAL_RANGE
    if info.focal_35mm is not None:
        f = info.focal_35mm * math.hypot(w, h) / DIAGONAL_35MM
        if lo <= f / max(w, h) <= hi:
            return (f, f), None, 0.5 / info.focal_35mm
        bad = f"FocalLengthIn35mmFilm={info.focal_35mm:g} mm"
    else:
        bad = None
    if info.focal_mm is not None and info.focal_plane_xres is not None:
        unit_mm = _UNIT_MM[info.focal_plane_unit or 2]
        yres = info.focal_plane_yres or info.focal_plane_xres
        fx = info.focal_mm * info.focal_plane_xres / unit_mm
        fy = info.focal_mm * yres / unit_mm
        # The focal-plane resolution is that of the sensor image the camera wrote; a resized copy
        # keeps the tag, so scale by the pixel count the EXIF records when it differs.
        if info.pixel_x_dimension:
            fx *= w / info.pixel_x_dimension
            fy *= w / info.pixel_x_dimension
        if lo <= fx / max(w, h) <= hi and lo <= fy / max(w, h) <= hi and 0.5 < fx / fy < 2:
            return (fx, fy), None, EXIF_FOCAL_PLANE_TOLERANCE
        bad = (bad + ", " if bad else "") + (
            f"FocalLength={info.focal_mm:g} mm with FocalPlaneXResolution="
            f"{info.focal_plane_xres:g}/{unit_mm:g} mm")
    if bad is not None:
        return None, (f"EXIF focal length is implausible ({bad} gives a focal length outside "
                      f"{lo:g}-{hi:g} x max(w, h)); ignored"), 0.0
    return None, None, 0.0


def exif_intrinsics(
    path: str | os.PathLike, image_size: tuple[int, int] | None = None
) -> tuple[Camera | None, str | None, ExifInfo | None]:
    """(camera from EXIF or None, a warning or None, the EXIF info or None) of one image.

    image_size: (w, h) of the image as vsmatch loaded it (``cv2.imread``, orientation applied);
    default: the stored size with the orientation applied. When the loaded size is the stored
    size transposed, fx and fy are swapped; the principal point is the loaded image's centre.
    """
    info = read_exif(path)
    if info is None:
        return None, None, None
    sw, sh = info.stored_size
    transposed = info.orientation in _TRANSPOSING_ORIENTATIONS
    if image_size is None:
        image_size = (sh, sw) if transposed else (sw, sh)
    w, h = int(image_size[0]), int(image_size[1])
    if (w, h) not in ((sw, sh), (sh, sw)):
        return None, (f"{path}: EXIF is for a {sw}x{sh} image, the image is {w}x{h}; ignored"), info
    focal, why, _ = exif_focal_px(info)
    if focal is None:
        return None, (f"{path}: {why}" if why else None), info
    fx, fy = focal
    if (w, h) != (sw, sh) or (transposed and sw == sh):
        fx, fy = fy, fx  # the pixels were turned by 90 degrees, so are the focal lengths
    return Camera(make_K(fx, fy, (w - 1) / 2.0, (h - 1) / 2.0), None, w, h), None, info


def camera_from_exif(path: str | os.PathLike, image_size: tuple[int, int] | None = None) -> Camera | None:
    """The Camera EXIF gives for an image (see :func:`exif_intrinsics`), or None.

    For batch: call it per image when no --K/--cameras is given; images without one get their
    focal length from the pairs (:func:`estimate_focals`), one value per camera.
    """
    return exif_intrinsics(path, image_size)[0]


def prior_camera(image_size: tuple[int, int]) -> Camera:
    """COLMAP's prior: f = 1.2 · max(w, h), principal point at the centre, no distortion."""
    w, h = int(image_size[0]), int(image_size[1])
    f = PRIOR_FOCAL_FACTOR * max(w, h)
    return Camera(make_K(f, f, (w - 1) / 2.0, (h - 1) / 2.0), None, w, h)


def centred_camera(focal: float, image_size: tuple[int, int]) -> Camera:
    """fx = fy = focal, principal point at the image centre."""
    w, h = int(image_size[0]), int(image_size[1])
    return Camera(make_K(focal, focal, (w - 1) / 2.0, (h - 1) / 2.0), None, w, h)


# ----------------------------------------------------------------------------- the pair


@dataclass
class FocalEstimate:
    """The focal lengths of a pair (pixels; None for an image whose focal was given).

    ok: False when the focal length is not recoverable (``reason`` says why); method:
    'shared_focal', 'fundamental' or 'one_focal'; num_inliers: matches that support it.
    """

    focal0: float | None
    focal1: float | None
    ok: bool
    reason: str | None
    method: str
    num_inliers: int = 0


def _pp(size: tuple[int, int]) -> np.ndarray:
    return np.array([(size[0] - 1) / 2.0, (size[1] - 1) / 2.0], dtype=np.float64)


def _K(f: float, size: tuple[int, int]) -> np.ndarray:
    c = _pp(size)
    return make_K(f, f, c[0], c[1])


def fundamental_from_essential(E: np.ndarray, K0: np.ndarray, K1: np.ndarray) -> np.ndarray:
    """F = K1⁻ᵀ E K0⁻¹ (x1ᵀ F x0 = 0 in pixels), scaled to unit Frobenius norm."""
    F = np.linalg.inv(K1).T @ np.asarray(E, np.float64).reshape(3, 3) @ np.linalg.inv(K0)
    n = np.linalg.norm(F)
    return F / n if n > 0 and np.isfinite(n) else F


def _profile_cost(p0, p1, R, t, f0, f1, size0, size1) -> float:
    """Robust calibrated cost (truncated Sampson, px²) of the matches at focal lengths f0, f1,
    the pose refined for them (PoseLib), starting from R, t."""
    import poselib

    def cam(f, size):
        c = _pp(size)
        return {"model": "SIMPLE_PINHOLE", "width": int(size[0]), "height": int(size[1]),
                "params": [float(f), float(c[0]), float(c[1])]}

    pose = poselib.CameraPose()
    pose.R, pose.t = np.asarray(R, np.float64), np.asarray(t, np.float64).reshape(3)
    pose, _ = poselib.refine_relative_pose(p0, p1, pose, cam(f0, size0), cam(f1, size1),
                                           {"max_iterations": 50})
    tx = np.array([[0, -pose.t[2], pose.t[1]], [pose.t[2], 0, -pose.t[0]], [-pose.t[1], pose.t[0], 0]])
    F = np.linalg.inv(_K(f1, size1)).T @ (tx @ pose.R) @ np.linalg.inv(_K(f0, size0))
    return float(np.sum(sampson_sq(F, p0, p1)))


def _homography_explains(p0, p1, threshold: float) -> bool:
    """True when one homography fits (nearly) every match: one plane, or a pure rotation."""
    if len(p0) < 8:
        return True
    H, mask = cv2.findHomography(p0.astype(np.float64), p1.astype(np.float64), cv2.USAC_MAGSAC,
                                 threshold)
    if H is None or mask is None:
        return False
    return float(mask.mean()) > 0.9


# Profile test: the focal length is "recoverable" when the calibrated cost, the pose refined for
# each focal length, rises clearly when the focal length is off by this factor...
PROFILE_FACTOR = 1.5
# ...by more than this many times the per-match noise (chi-square units: 9 = three sigmas).
PROFILE_MIN_RISE = 9.0


def _check_profile(p0, p1, R, t, f0, f1, size0, size1, unknown: tuple[bool, bool]) -> str | None:
    """None when the cost curve has a clear minimum at the estimate, else the reason it is flat."""
    base = _profile_cost(p0, p1, R, t, f0, f1, size0, size1)
    sigma2 = max(base / max(len(p0) - 6, 1), 1e-6)
    scalings = []
    if unknown[0] and unknown[1] and f0 == f1:
        scalings = [(s, s) for s in (1 / PROFILE_FACTOR, PROFILE_FACTOR)]
    else:
        for which in (0, 1):
            if unknown[which]:
                scalings += [((s, 1.0) if which == 0 else (1.0, s))
                             for s in (1 / PROFILE_FACTOR, PROFILE_FACTOR)]
    for s0, s1 in scalings:
        rise = (_profile_cost(p0, p1, R, t, f0 * s0, f1 * s1, size0, size1) - base) / sigma2
        if rise < PROFILE_MIN_RISE:
            return ("the matches fit a focal length {:.0f}% {} as well (flat cost: forward or "
                    "sideways motion with parallel optical axes, or optical axes that meet)").format(
                        100 * abs(max(s0, s1, 1 / min(s0, s1)) - 1),
                        "larger" if max(s0, s1) > 1 else "smaller")
    return None


def _pose_from_F(F, p0, p1, f0, f1, size0, size1):
    from vsmatch.geometry import pose_from_essential

    K0, K1 = _K(f0, size0), _K(f1, size1)
    E = K1.T @ F @ K0
    x0 = (p0 - _pp(size0)) / f0
    x1 = (p1 - _pp(size1)) / f1
    R, t, _ = pose_from_essential(E, x0, x1)
    return R, t


def _one_focal(F: np.ndarray, known: float, unknown_index: int, size0, size1) -> float:
    """The unknown focal length given F and the other one: the f whose E = K1ᵀ F K0 has two
    equal singular values (log grid over the plausible range, then golden-section refinement)."""
    m = max(size0[0], size0[1]) if unknown_index == 0 else max(size1[0], size1[1])

    def cost(log_f: float) -> float:
        f = math.exp(log_f)
        f0, f1 = (f, known) if unknown_index == 0 else (known, f)
        s = np.linalg.svd(_K(f1, size1).T @ F @ _K(f0, size0), compute_uv=False)
        return float((s[0] - s[1]) / max(s[0] + s[1], 1e-300))

    grid = np.linspace(math.log(0.1 * m), math.log(20 * m), 300)
    vals = [cost(g) for g in grid]
    i = int(np.argmin(vals))
    a, b = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    g = (math.sqrt(5) - 1) / 2
    for _ in range(60):
        c, d = b - g * (b - a), a + g * (b - a)
        if cost(c) < cost(d):
            b = d
        else:
            a = c
    return math.exp(0.5 * (a + b))


def estimate_focals(
    p0: np.ndarray,
    p1: np.ndarray,
    size0: tuple[int, int],
    size1: tuple[int, int],
    known0: float | None = None,
    known1: float | None = None,
    shared: bool = False,
    threshold: float = 1.0,
) -> FocalEstimate:
    """Focal lengths (pixels) of the images whose focal is unknown, principal points at the centre.

    p0, p1: (N, 2) matched pixels (the matches the pruning kept, outliers allowed: each solver
    runs PoseLib's LO-RANSAC); size0, size1: (w, h); known0/known1: a focal length that is
    given (None: unknown); shared: both unknown and one camera (same size, same EXIF camera),
    solved with one focal. threshold: inlier threshold in pixels. Never raises for geometry:
    returns ok=False with the reason when the focal length is not recoverable.
    """
    import poselib

    p0 = np.asarray(p0, np.float64).reshape(-1, 2)
    p1 = np.asarray(p1, np.float64).reshape(-1, 2)
    unknown = (known0 is None, known1 is None)
    method = "shared_focal" if shared and all(unknown) else (
        "fundamental" if all(unknown) else "one_focal")

    def fail(reason: str, n: int = 0) -> FocalEstimate:
        return FocalEstimate(None, None, False, reason, method, n)

    if not any(unknown):
        return FocalEstimate(None, None, True, None, "none", len(p0))
    if shared and size0 != size1:
        raise ValueError("a shared focal length needs two images of the same size")
    need = 7 if method != "shared_focal" else 6
    if len(p0) < 2 * need:
        return fail(f"only {len(p0)} matches to estimate the focal length from")
    ransac = {"max_epipolar_error": float(threshold), "max_iterations": 10000}
    if method == "shared_focal":
        pair, info = poselib.estimate_shared_focal_relative_pose(p0, p1, _pp(size0), ransac, {})
        f = float(pair.camera1.focal())
        f0 = f1 = f
        R, t = np.asarray(pair.pose.R), np.asarray(pair.pose.t)
        inl = np.asarray(info.get("inliers", []), bool)
    else:
        F, info = poselib.estimate_fundamental(p0, p1, ransac, {})
        inl = np.asarray(info.get("inliers", []), bool)
        if len(inl) != len(p0) or inl.sum() < 2 * need:
            return fail("too few matches fit one fundamental matrix", int(inl.sum()))
        if method == "fundamental":
            prior0 = PRIOR_FOCAL_FACTOR * max(size0)
            prior1 = PRIOR_FOCAL_FACTOR * max(size1)
            c0 = {"model": "SIMPLE_PINHOLE", "width": size0[0], "height": size0[1],
                  "params": [prior0, *_pp(size0)]}
            c1 = {"model": "SIMPLE_PINHOLE", "width": size1[0], "height": size1[1],
                  "params": [prior1, *_pp(size1)]}
            cam0, cam1, _ = poselib.focals_from_fundamental_iterative(F, c0, c1)
            f0, f1 = float(cam0.focal()), float(cam1.focal())
        elif known0 is None:
            f1 = float(known1)
            f0 = _one_focal(F, f1, 0, size0, size1)
        else:
            f0 = float(known0)
            f1 = _one_focal(F, f0, 1, size0, size1)
        if not (np.isfinite(f0) and np.isfinite(f1) and f0 > 0 and f1 > 0):
            return fail("the fundamental matrix gives no real focal length", int(inl.sum()))
        R, t = _pose_from_F(F, p0[inl], p1[inl], f0, f1, size0, size1)
    n_inl = int(inl.sum()) if len(inl) == len(p0) else 0
    if n_inl < 2 * need:
        return fail(f"only {n_inl} matches support the focal length estimate", n_inl)
    lo, hi = ESTIMATED_FOCAL_RANGE
    for which, f, size in ((0, f0, size0), (1, f1, size1)):
        if unknown[which] and not (np.isfinite(f) and lo <= f / max(size) <= hi):
            return fail(f"implausible focal length {f:.4g} px for image {which} "
                        f"({f / max(size):.3g} x max(w, h), outside {lo:g}-{hi:g})", n_inl)
    q0, q1 = p0[inl], p1[inl]
    if _homography_explains(q0, q1, threshold):
        return fail("the matches fit one homography (one plane, or a rotation without "
                    "translation): the focal length is not determined", n_inl)
    flat = _check_profile(q0, q1, R, t, f0, f1, size0, size1, unknown)
    if flat is not None:
        return fail(flat, n_inl)
    return FocalEstimate(f0 if unknown[0] else None, f1 if unknown[1] else None, True, None,
                         method, n_inl)


# ----------------------------------------------------------------------------- per image


@dataclass
class CameraGuess:
    """The intrinsics of one image before the pair is seen.

    camera: what the first pass uses; source: 'file', 'exif' or 'prior' (a prior is replaced by
    an estimate from the pair when one is recoverable); camera_id: EXIF 'Make Model' (None when
    unknown); warning: why EXIF was present but not used (None: nothing to say).
    """

    camera: Camera
    source: str
    camera_id: str | None = None
    warning: str | None = None
    image_size: tuple[int, int] | None = None  # (w, h); default: the camera's width/height
    # EXIF focal lengths are rounded (whole mm of the 35 mm equivalent): the pair may refine
    # the focal length within this relative interval (0: fixed).
    focal_tolerance: float = 0.0

    @property
    def size(self) -> tuple[int, int]:
        if self.image_size is not None:
            return int(self.image_size[0]), int(self.image_size[1])
        if not (self.camera.width and self.camera.height):
            raise ValueError("CameraGuess needs image_size when its camera has no width/height")
        return int(self.camera.width), int(self.camera.height)


def guess_camera(image, image_size: tuple[int, int], use_exif: bool = True) -> CameraGuess:
    """EXIF intrinsics of ``image`` (a path; arrays have no EXIF) or else the prior.

    image_size: (w, h) as loaded (orientation applied).
    """
    size = (int(image_size[0]), int(image_size[1]))
    if use_exif and isinstance(image, (str, os.PathLike)):
        cam, warning, info = exif_intrinsics(image, size)
        camera_id = info.camera_id if info is not None else None
        if cam is not None:
            return CameraGuess(cam, "exif", camera_id, None, size, exif_focal_px(info)[2])
        return CameraGuess(prior_camera(size), "prior", camera_id, warning)
    return CameraGuess(prior_camera(size), "prior")


def same_camera(g0: CameraGuess, g1: CameraGuess) -> bool:
    """Both images look like one camera, so one focal length is estimated for both: both
    without a focal length, same size and same EXIF camera (or neither has one); or both from
    EXIF with the same camera, size and K."""
    if g0.size != g1.size or g0.camera_id != g1.camera_id or g0.source != g1.source:
        return False
    if g0.source == "prior":
        return True
    return g0.source == "exif" and np.array_equal(g0.camera.K, g1.camera.K)


def jpeg_with_exif(jpeg: bytes, focal_35mm: int | None = None, make: str | None = None,
                   model: str | None = None, extra: dict[int, object] | None = None,
                   orientation: int | None = None) -> bytes:
    """The JPEG bytes with an EXIF APP1 segment put in after SOI, pixels untouched.

    For tests and evaluations (EXIF from a known focal length); ``extra`` maps EXIF sub-IFD
    tags to values. An existing EXIF segment stays after the new one (readers take the first).
    """
    from PIL import Image

    if jpeg[:2] != b"\xff\xd8":
        raise ValueError("not a JPEG (no SOI marker)")
    exif = Image.Exif()
    if make:
        exif[_TAG_MAKE] = make
    if model:
        exif[_TAG_MODEL] = model
    if orientation is not None:
        exif[_TAG_ORIENTATION] = int(orientation)
    sub = exif.get_ifd(_IFD_EXIF)
    if focal_35mm is not None:
        sub[_TAG_FOCAL35] = int(focal_35mm)
    for tag, value in (extra or {}).items():
        sub[tag] = value
    payload = exif.tobytes()
    if len(payload) + 2 > 0xFFFF:
        raise ValueError("EXIF block too large for one APP1 segment")
    return jpeg[:2] + b"\xff\xe1" + (len(payload) + 2).to_bytes(2, "big") + payload + jpeg[2:]
