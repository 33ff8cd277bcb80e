"""Intrinsics of one image before the pair is seen: from its EXIF (Pillow), else a prior.

* :func:`exif_intrinsics` / :func:`camera_from_exif`: K from an image's EXIF:
  ``FocalLengthIn35mmFilm`` (CIPA's definition, on the diagonal:
  ``f_px = f35 · hypot(w, h) / hypot(36, 24)``; for a 3:2 image that is ``f35 / 36 · max(w, h)``),
  else ``FocalLength`` with ``FocalPlaneXResolution`` / ``FocalPlaneYResolution`` /
  ``FocalPlaneResolutionUnit`` (scaled by ``PixelXDimension`` when the image was resized after
  it was written). The principal point is the image centre, ``((w - 1) / 2, (h - 1) / 2)`` in
  OpenCV's pixel convention. ``cv2.imread`` applies the EXIF orientation to the pixels, so a
  transposing orientation (5-8) swaps fx and fy too.
* :func:`prior_camera`: COLMAP's prior, ``f = 1.2 · max(w, h)``, principal point at the centre.
* :func:`guess_camera`: the camera a first pass uses (``CameraGuess``); the focal length from
  the pair is :mod:`vsmatch.camera.selfcal`'s.

Sources of a camera (``SOURCES``): ``file`` (--K / a Camera / an array), ``exif``, ``estimated``
(from the pair), ``prior`` (1.2 · max(w, h), used when nothing else worked).
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

from vsmatch.camera.types import Camera, make_K
from vsmatch.errors import ImageError

SOURCES = ("file", "exif", "estimated", "prior")
PRIOR_FOCAL_FACTOR = 1.2  # COLMAP's default focal length prior, times max(w, h)
# Focal lengths, as a multiple of max(w, h), that a real camera has: 0.25 is a 9 mm (35 mm
# equivalent) ultra-wide, 20 a 720 mm telephoto. EXIF outside this range is refused.
EXIF_FOCAL_RANGE = (0.25, 20.0)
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

