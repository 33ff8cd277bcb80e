"""Front end: image loading, SIFT, 1-NN matching, the network's image input, a feature cache.

Image policy (applies to keypoints and to the visual input alike, so both always agree):

* images are read with ``cv2.imread``, which applies the EXIF orientation tag, i.e. the
  image is used the way a viewer shows it. Intrinsics must refer to that orientation;
* grey images are replicated to three channels, an alpha channel is dropped;
* 16-bit and float images are scaled linearly to 0–255 by their maximum value (so a 12-bit
  sensor image stored in 16 bits is not left dark), then rounded to uint8.

SIFT runs on the grey conversion of the RGB uint8 image, exactly like the official dump
scripts (``cv2.SIFT_create(nfeatures=2000, contrastThreshold=1e-5)``). With ``max_size`` > 0
an image whose longer side exceeds it is first shrunk with ``cv2.INTER_AREA`` to that longer
side; keypoints are reported in the original pixels (pixel-centre convention), so intrinsics
stay the user's. The network's 160x120 visual input is always made from the full image.
"""
from __future__ import annotations

import hashlib
import os
import tempfile
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from vsmatch.errors import FileSystemError, ImageError
from vsmatch.files import check_image_path
from vsmatch.runtime.precision import cpu_identity

SIFT_NUM_FEATURES = 2000
SIFT_CONTRAST_THRESHOLD = 1e-5
MODEL_IMAGE_SIZE = (160, 120)  # (width, height), the official visual input size
# Longer image side SIFT runs at (0: the full image). Chosen on the held-out split and
# strecha_full together (docs/evaluation.md, "--max-size"): 1024 scored at least as well as
# 1280, 1600 and 2048 for the default method and ratio+poselib on both, and SIFT's cost grows
# with the pixels. Training caches keep their own default (vsmatch.training.build).
DEFAULT_MAX_SIZE = 1024
# Bump when anything that changes cached results changes (detector, image policy, resize).
_CACHE_VERSION = 1


@dataclass
class Features:
    """keypoints (N, 2) float32 pixels (x, y); descriptors (N, 128) float32."""

    keypoints: np.ndarray
    descriptors: np.ndarray

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])


@dataclass
class Matches:
    """1-NN matches from image 0 to image 1 (one per keypoint of image 0, no filtering).

    matches (M, 2) int64 [idx0, idx1]; distances (M,) float32 L2 descriptor distance of the
    nearest neighbour; ratios (M,) float32 d1/d2 (Lowe's ratio: 0 when image 1 has a single
    keypoint, 1 when both distances are 0); mutual (M,) bool, idx0 is also the nearest
    neighbour of idx1 in image 0.
    """

    matches: np.ndarray
    distances: np.ndarray
    ratios: np.ndarray
    mutual: np.ndarray

    def __len__(self) -> int:
        return int(self.matches.shape[0])

    def subset(self, idx: np.ndarray) -> "Matches":
        """The matches at ``idx`` (indices or a boolean mask), in that order."""
        return Matches(self.matches[idx], self.distances[idx], self.ratios[idx], self.mutual[idx])

    @staticmethod
    def identity(n: int) -> "Matches":
        """Match i of image 0 to point i of image 1, for already-corresponding point lists."""
        idx = np.arange(n, dtype=np.int64)
        return Matches(
            np.stack([idx, idx], axis=1),
            np.zeros(n, np.float32),
            np.full(n, np.nan, np.float32),
            np.ones(n, bool),
        )


@dataclass
class ImageFeatures:
    """Everything the pipeline needs from one image: size (w, h), SIFT, the model input."""

    image_size: tuple[int, int]
    features: Features
    model_image: np.ndarray


# ----------------------------------------------------------------------------- images


def to_rgb_uint8(img: np.ndarray) -> np.ndarray:
    """Any OpenCV-style array -> (H, W, 3) uint8 RGB. Input channel order is taken as RGB(A)."""
    a = np.asarray(img)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] not in (3, 4)):
        raise ImageError(f"image must be (H, W), (H, W, 3) or (H, W, 4), got shape {a.shape}")
    if a.shape[0] == 0 or a.shape[1] == 0:
        raise ImageError("image is empty")
    if a.dtype != np.uint8:
        a = _scale_to_uint8(a)
    if a.ndim == 2:
        a = cv2.cvtColor(a, cv2.COLOR_GRAY2RGB)
    elif a.shape[2] == 4:
        a = np.ascontiguousarray(a[:, :, :3])
    return np.ascontiguousarray(a)


def _scale_to_uint8(a: np.ndarray) -> np.ndarray:
    f = a.astype(np.float64)
    f[~np.isfinite(f)] = 0.0
    if a.dtype.kind in "ui" and a.dtype.itemsize == 1:
        return np.clip(f, 0, 255).astype(np.uint8)
    peak = float(f.max()) if f.size else 0.0
    if a.dtype.kind == "f" and 0.0 < peak <= 1.0:
        peak = 1.0  # float images in [0, 1] keep their absolute brightness
    scale = 255.0 / peak if peak > 0 else 0.0
    return np.clip(np.rint(f * scale), 0, 255).astype(np.uint8)


def load_image(path: str | os.PathLike) -> np.ndarray:
    """Read an image file -> (H, W, 3) uint8 RGB (see the module docstring for the policy)."""
    p = check_image_path(path)
    data = p.read_bytes()  # once, for both structure checks
    if _is_truncated_jpeg(data):
        # libjpeg decodes such a file with a warning and paints the missing rows grey, which
        # would silently give keypoints on part of an image.
        raise ImageError(f"truncated JPEG (no end-of-image marker after its scan data): {p}")
    png_problem = _png_structure_problem(data)
    if png_problem:
        # libpng reads a chunk length that runs past the file for seconds before failing.
        raise ImageError(f"corrupt PNG ({png_problem}): {p}")
    # IMREAD_COLOR | IMREAD_ANYDEPTH: 3 channels, 16-bit kept, EXIF orientation applied
    # (OpenCV skips the orientation only for IMREAD_UNCHANGED / IMREAD_IGNORE_ORIENTATION).
    try:
        img = cv2.imread(str(p), cv2.IMREAD_COLOR | cv2.IMREAD_ANYDEPTH)
    except cv2.error as exc:  # e.g. a header above OpenCV's CV_IO_MAX_IMAGE_PIXELS
        raise ImageError(f"cannot decode image ({_opencv_reason(exc, data)}): {p}") from None
    if img is None or img.size == 0:
        raise ImageError(f"cannot decode image (not an image, truncated or unsupported): {p}")
    return to_rgb_uint8(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))


def _opencv_reason(exc: "cv2.error", data: bytes) -> str:
    """What OpenCV's imread refused, in words: its condition, not its message (which carries
    OpenCV's version, source path and line)."""
    err = " ".join(str(getattr(exc, "err", "") or "").split())
    if "CV_IO_MAX_IMAGE_PIXELS" in err:
        size = ""
        if data.startswith(_PNG_SIGNATURE) and data[12:16] == b"IHDR" and len(data) >= 24:
            size = f"{int.from_bytes(data[16:20], 'big')}x{int.from_bytes(data[20:24], 'big')} "
        return (f"its header claims {size}pixels, more than OpenCV reads "
                "(CV_IO_MAX_IMAGE_PIXELS, 2^30 unless that environment variable is raised)")
    return err[:160] or "OpenCV error"


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _png_structure_problem(data: bytes) -> str | None:
    """What is wrong with a PNG file's chunk structure, or None (also for non-PNG files).

    Walks the chunks (length, type, data, CRC-32) without decoding: every chunk must fit in the
    file, have a letter type and a matching CRC, and IEND must come. Corrupt lengths otherwise
    send libpng reading for seconds before it gives up.
    """
    import zlib

    if data[:8] != _PNG_SIGNATURE:
        return None
    i, n = 8, len(data)
    while i + 8 <= n:
        length = int.from_bytes(data[i:i + 4], "big")
        kind = data[i + 4:i + 8]
        if not kind.isalpha():
            return f"bad chunk type at byte {i}"
        end = i + 8 + length + 4
        if end > n:
            return f"{kind.decode('ascii')} chunk of {length} bytes runs past the end of the file"
        if zlib.crc32(data[i + 4:i + 8 + length]) != int.from_bytes(data[end - 4:end], "big"):
            return f"{kind.decode('ascii')} chunk fails its CRC check"
        if kind == b"IEND":
            return None
        i = end
    return "no IEND chunk (truncated)"


def _is_truncated_jpeg(data: bytes) -> bool:
    """True for a JPEG file (its bytes) whose main image stops before its end-of-image marker.

    The marker segments are walked up to the first start-of-scan (SOS), so that an EXIF
    thumbnail (a whole JPEG inside APP1) cannot stand in for the main image; after it an EOI
    (FF D9) must follow: entropy-coded data never contains FF D9 (an FF data byte is stuffed as
    FF 00, restart markers are FF D0-D7). Anything this walk does not understand is left to the
    decoder (False), so a valid file is never rejected here.
    """
    if data[:2] != b"\xff\xd8":
        return False  # not a JPEG
    i, n = 2, len(data)
    while i + 1 < n:
        if data[i] != 0xFF:
            return False  # not a segment boundary: let the decoder judge
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte before a marker
            i += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD8:  # markers without a length
            i += 2
            continue
        if marker == 0xD9:
            return False  # EOI before any scan: the decoder reports "no image"
        if i + 4 > n:
            return True  # the file ends inside a marker segment header
        length = int.from_bytes(data[i + 2:i + 4], "big")
        if marker == 0xDA:
            return data.find(b"\xff\xd9", i + 2 + length) < 0
        i += 2 + length
    return True  # the file ends before the first scan


# ----------------------------------------------------------------------------- SIFT


def detection_scale(size: tuple[int, int], max_size: int) -> tuple[int, int] | None:
    """(w', h') SIFT runs at for an image of ``size`` (w, h), or None for the full image."""
    w, h = size
    if max_size is None or max_size <= 0 or max(w, h) <= max_size:
        return None
    s = max_size / max(w, h)
    return max(1, int(round(w * s))), max(1, int(round(h * s)))


def detect(img_rgb: np.ndarray, num_features: int = SIFT_NUM_FEATURES, max_size: int = 0) -> Features:
    """SIFT on an RGB uint8 image -> Features with N ≤ num_features.

    img_rgb: (H, W, 3) uint8 RGB (grey (H, W) accepted). OpenCV's SIFT can return one more
    keypoint than asked for (ties in retainBest); the strongest ``num_features`` by response
    are kept, in SIFT's own order. max_size > 0: SIFT on the INTER_AREA-shrunk image whose
    longer side is max_size (when larger), keypoints mapped back to the original pixels.
    """
    img = to_rgb_uint8(img_rgb)
    grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    small = detection_scale((grey.shape[1], grey.shape[0]), max_size)
    if small is not None:
        grey = cv2.resize(grey, small, interpolation=cv2.INTER_AREA)
    sift = cv2.SIFT_create(nfeatures=num_features, contrastThreshold=SIFT_CONTRAST_THRESHOLD)
    kps, desc = sift.detectAndCompute(grey, None)
    if not kps or desc is None:
        return Features(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32))
    pts = np.array([k.pt for k in kps], dtype=np.float32)
    desc = np.asarray(desc, dtype=np.float32)
    if len(kps) > num_features:
        resp = np.array([k.response for k in kps], dtype=np.float32)
        keep = np.sort(np.argsort(-resp, kind="stable")[:num_features])
        pts, desc = pts[keep], desc[keep]
    if small is not None:
        # Pixel centres: small pixel i spans original [i / s, (i + 1) / s), centre (i + 0.5) / s.
        sx, sy = small[0] / img.shape[1], small[1] / img.shape[0]
        pts = ((pts + 0.5) / np.array([sx, sy], np.float32) - 0.5).astype(np.float32)
    return Features(np.ascontiguousarray(pts), np.ascontiguousarray(desc))


# ----------------------------------------------------------------------------- matching


# A pair's two SIFT runs: side by side (one OpenCV thread each) or one after the other (OpenCV's
# own threads). Which is faster depends on how well OpenCV splits one image over the cores, so
# it is recorded per CPU (vendor, family, model) that ``bench/pair_stages.py`` has measured
# (docs/benchmarks.md); any other CPU runs them one after the other.
SIFT_SIDE_BY_SIDE = {
    ("GenuineIntel", 6, 167): True,  # measured faster side by side
    ("AuthenticAMD", 25, 1): False,  # measured faster one after the other
}


def sift_schedule(identity: tuple[str, int, int] | None = None,
                  cpus: int | None = None) -> tuple[bool, str]:
    """Whether a pair's two SIFT runs go side by side here, and why (for reports).

    Only on two or more CPUs of a kind measured to gain from it (``SIFT_SIDE_BY_SIDE``); any
    other CPU runs them one after the other with OpenCV's threads, which was never far behind
    where side by side won (docs/benchmarks.md).
    """
    if ((os.cpu_count() or 1) if cpus is None else cpus) < 2:
        return False, "one CPU: one after the other"
    if identity is None:
        identity = cpu_identity()
    if identity is None:
        return False, "CPU unknown: one after the other (OpenCV's threads)"
    name = f"{identity[0]} family {identity[1]} model {identity[2]}"
    known = SIFT_SIDE_BY_SIDE.get(identity)
    if known is None:
        return False, f"{name} not measured: one after the other (OpenCV's threads)"
    return known, f"{name} measured: " + ("side by side" if known else "one after the other (OpenCV's threads)")


def _squared_distances(d0: np.ndarray, d1: np.ndarray) -> np.ndarray:
    """(N0, N1) squared L2 distances, exact for OpenCV SIFT descriptors.

    OpenCV's SIFT descriptors are integers 0..255 stored as float32 (norm ≈ 512), so every
    partial sum of |a|², |b|² and a·b is an integer below 2^24 and float32 BLAS is exact.
    Other descriptors go through float64 so that the nearest neighbour is still exact to
    rounding.
    """
    integral = (
        d0.size and d1.size
        and np.all(d0 == np.round(d0)) and np.all(d1 == np.round(d1))
        and max(np.abs(d0).max(), np.abs(d1).max()) <= 255
    )
    dt = np.float32 if integral else np.float64
    a = d0.astype(dt, copy=False)
    b = d1.astype(dt, copy=False)
    # In place on the BLAS product: the 2000×2000 temporaries otherwise cost as much as it.
    d2 = a @ b.T
    d2 *= -2.0
    d2 += (b * b).sum(1)[None, :]
    d2 += (a * a).sum(1)[:, None]
    np.maximum(d2, 0, out=d2)
    return d2


def match_nn(f0: Features, f1: Features) -> Matches:
    """1-NN (squared L2) from every keypoint of image 0 to image 1, no filtering.

    Returns M = N0 matches (0 when either image has no keypoints), with the ratio and
    mutual-NN flags as side information.
    """
    n0, n1 = len(f0), len(f1)
    if n0 == 0 or n1 == 0:
        return Matches(np.zeros((0, 2), np.int64), np.zeros(0, np.float32),
                       np.zeros(0, np.float32), np.zeros(0, bool))
    d2 = _squared_distances(f0.descriptors, f1.descriptors)
    rows = np.arange(n0)
    nn = np.argmin(d2, axis=1)
    best = d2[rows, nn].astype(np.float64)
    if n1 > 1:
        # Second best: mask out the best column and take the minimum again (cheaper than a sort).
        saved = d2[rows, nn].copy()
        d2[rows, nn] = np.inf
        second = d2.min(axis=1).astype(np.float64)
        d2[rows, nn] = saved
    else:
        second = np.full(n0, np.inf)
    back = np.argmin(d2, axis=0)
    d1n, d2n = np.sqrt(best), np.sqrt(second)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(d2n > 0, d1n / d2n, 1.0)
    return Matches(
        np.stack([rows, nn], axis=1).astype(np.int64),
        d1n.astype(np.float32),
        ratio.astype(np.float32),
        back[nn] == rows,
    )


# ----------------------------------------------------------------------------- model input


def model_image(img_rgb: np.ndarray) -> np.ndarray:
    """The visual input of the network: (H, W, 3) uint8 RGB -> (3, 120, 160) float32 0–255.

    ``cv2.resize(..., (160, 120), INTER_LINEAR)`` on the uint8 image (aspect ratio not kept,
    no /255, no mean/std), exactly as the official training data loader.
    """
    img = to_rgb_uint8(img_rgb)
    if img.shape[:2] != (MODEL_IMAGE_SIZE[1], MODEL_IMAGE_SIZE[0]):
        img = cv2.resize(img, MODEL_IMAGE_SIZE, interpolation=cv2.INTER_LINEAR)
    return np.ascontiguousarray(img.transpose(2, 0, 1).astype(np.float32))


def extract(img_rgb: np.ndarray, num_features: int = SIFT_NUM_FEATURES,
            max_size: int = DEFAULT_MAX_SIZE) -> ImageFeatures:
    """SIFT and the model input of one RGB image."""
    img = to_rgb_uint8(img_rgb)
    return ImageFeatures((img.shape[1], img.shape[0]), detect(img, num_features, max_size),
                         model_image(img))


# ----------------------------------------------------------------------------- cache


def check_max_size(max_size: int | None) -> int:
    """``max_size`` as an int >= 0 (0: off); ImageError for a negative or non-integer value."""
    try:
        v = int(max_size or 0)
    except (TypeError, ValueError):
        raise ImageError(f"max size must be a whole number of pixels, got {max_size!r}") from None
    if v < 0 or v != (max_size or 0):
        raise ImageError(f"max size must be a whole number of pixels >= 0 (0: off), got {max_size!r}")
    return v


def _extract_timed(path: Path, num_features: int, max_size: int, timings: dict[str, float]) -> ImageFeatures:
    def add(name: str, t0: float) -> None:
        timings[name] = timings.get(name, 0.0) + time.perf_counter() - t0

    t0 = time.perf_counter()
    img = load_image(path)
    add("read", t0)
    t0 = time.perf_counter()
    feats = detect(img, num_features, max_size)
    add("sift", t0)
    t0 = time.perf_counter()
    mimg = model_image(img)
    add("resize", t0)
    return ImageFeatures((img.shape[1], img.shape[0]), feats, mimg)


class FeatureCache:
    """Computes each image's ImageFeatures once.

    In memory (an LRU of ``max_items`` entries) and, with ``directory``, on disk as one .npz
    per image, keyed by the resolved path, file size, mtime and the SIFT settings (features,
    ``max_size``), so an edited image or changed settings never reuse stale features. Disk
    writes are atomic, so concurrent processes may share a directory.
    """

    def __init__(self, directory: str | os.PathLike | None = None,
                 num_features: int = SIFT_NUM_FEATURES, max_items: int = 256,
                 max_size: int = DEFAULT_MAX_SIZE) -> None:
        self.directory = Path(directory) if directory is not None else None
        self.num_features = int(num_features)
        self.max_size = check_max_size(max_size)
        self.max_items = int(max_items)
        self._mem: OrderedDict[str, ImageFeatures] = OrderedDict()
        self.hits = 0
        self.misses = 0
        self._lock = threading.Lock()

    def _key(self, p: Path) -> str:
        st = p.stat()
        parts = [str(p.resolve()), str(st.st_size), str(st.st_mtime_ns), str(self.num_features),
                 repr(SIFT_CONTRAST_THRESHOLD), cv2.__version__, str(_CACHE_VERSION)]
        if self.max_size:  # (absent for 0 so that full-image entries keep their old keys)
            parts.append(f"max_size={self.max_size}")
        return hashlib.sha1("\0".join(parts).encode()).hexdigest()

    def lookup(self, path: str | os.PathLike) -> ImageFeatures | None:
        """The cached ImageFeatures of ``path`` (memory, then disk), or None; computes nothing.

        Raises ImageError like load_image when there is no such file.
        """
        return self._cached(self._key_of(path))

    def get(self, path: str | os.PathLike,
            timings: dict[str, float] | None = None) -> ImageFeatures:
        """ImageFeatures of the image at ``path`` (raises ImageError like load_image).

        With ``timings``, the seconds spent reading, detecting and resizing are added to its
        "read", "sift" and "resize" entries (nothing when the features came from the cache).
        Safe to call from several threads at once (``TwoViewEstimator`` runs SIFT on the two
        images of a pair side by side).
        """
        key = self._key_of(path)
        item = self._cached(key)
        if item is None:
            item = _extract_timed(Path(path), self.num_features, self.max_size,
                                  timings if timings is not None else {})
            self._save_disk(key, item)
            self._remember(key, item, hit=False)
        return item

    def _key_of(self, path: str | os.PathLike) -> str:
        p = Path(path)
        if not p.is_file():
            load_image(p)  # raises the right ImageError
        return self._key(p)

    def _cached(self, key: str) -> ImageFeatures | None:
        with self._lock:
            item = self._mem.get(key)
            if item is not None:
                self._mem.move_to_end(key)
                self.hits += 1
                return item
        item = self._load_disk(key)
        if item is not None:
            self._remember(key, item, hit=True)
        return item

    def _remember(self, key: str, item: ImageFeatures, hit: bool) -> None:
        with self._lock:
            if hit:
                self.hits += 1
            else:
                self.misses += 1
            self._mem[key] = item
            while len(self._mem) > self.max_items:
                self._mem.popitem(last=False)

    def _file(self, key: str) -> Path | None:
        return None if self.directory is None else self.directory / f"{key}.npz"

    def _load_disk(self, key: str) -> ImageFeatures | None:
        f = self._file(key)
        if f is None or not f.is_file():
            return None
        try:
            with np.load(f) as z:
                w, h = (int(v) for v in z["image_size"])
                return ImageFeatures((w, h), Features(z["keypoints"], z["descriptors"]),
                                     z["model_image"])
        except Exception:  # noqa: BLE001 - a corrupt cache entry is recomputed, never fatal
            return None

    def _save_disk(self, key: str, item: ImageFeatures) -> None:
        f = self._file(key)
        if f is None:
            return
        f.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=f.parent, prefix=f".{key}.", suffix=".npz.tmp")
        try:
            with os.fdopen(fd, "wb") as fh:
                np.savez(fh, image_size=np.array(item.image_size, np.int64),
                         keypoints=item.features.keypoints,
                         descriptors=item.features.descriptors,
                         model_image=item.model_image)
            os.replace(tmp, f)
        except BaseException as exc:
            try:
                os.unlink(tmp)
            except OSError:
                pass
            if isinstance(exc, OSError):  # named: a bare write error says no file
                raise FileSystemError(f"cannot write the feature cache {f}: "
                                      f"{exc.strerror or exc}", exc.errno) from None
            raise
