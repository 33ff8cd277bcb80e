"""Fuzzing every parser with hypothesis: intrinsics files (all formats), pairs files, EXIF blocks,
images. Random, truncated, binary, huge, NaN/inf and wrong-shaped inputs must give either a
valid result or a one-line VsmatchError, never another exception, a hang or a silently wrong K.

The default run tries FUZZ_EXAMPLES inputs per parser; ``-m slow`` runs FUZZ_EXAMPLES_SLOW.
``-s`` prints how many inputs each parser got.
"""
from __future__ import annotations

import os
import tempfile
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from exif_writer import jpeg_with_exif
from vsmatch.camera import Camera, load_camera_table, load_cameras
from vsmatch.pairs import read_pairs
from vsmatch.errors import VsmatchError
from vsmatch.features import load_image
from vsmatch.camera.exif import EXIF_FOCAL_RANGE, exif_intrinsics

FUZZ_EXAMPLES = 100
FUZZ_EXAMPLES_SLOW = 3000
DEADLINE_MS = 5000  # no single input may take longer (a hang is a failure)
TRIED: Counter = Counter()


@pytest.fixture(scope="module", autouse=True)
def _report_counts():
    yield
    total = sum(TRIED.values())
    print(f"\nfuzz inputs tried: {dict(TRIED)}; total {total}")


def fuzz_settings(n: int, derandomize: bool = True):
    """The default run is derandomized (the same inputs every run: a failure is reproducible,
    never a random red); the long run draws new inputs each time."""
    return settings(max_examples=n, deadline=DEADLINE_MS, derandomize=derandomize,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.function_scoped_fixture])


def _tmpfile(data: bytes, suffix: str = "") -> Path:
    fd, name = tempfile.mkstemp(suffix=suffix, dir=_FUZZ_DIR)
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
    return Path(name)


_FUZZ_DIR = tempfile.mkdtemp(prefix="vsmatch-fuzz-")


def check_one_line(exc: BaseException) -> None:
    assert isinstance(exc, VsmatchError), f"{type(exc).__name__}: {exc}"
    assert str(exc).strip() and "\n" not in str(exc).strip()


def check_camera(cam: Camera) -> None:
    K = cam.K
    assert K.shape == (3, 3) and np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0
    assert np.array_equal(K[2], [0, 0, 1]) and K[1, 0] == 0
    assert cam.dist is None or (cam.dist.size in (4, 5, 8, 12, 14) and np.all(np.isfinite(cam.dist)))


# ----------------------------------------------------------------------------- inputs

NUMBER_TOKENS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=64).map(repr),
    st.integers(-10**30, 10**30).map(str),
    st.sampled_from(["nan", "inf", "-inf", "1e309", "0", "-0", "1e-320", "0x10", "1,5", "", "."]),
)
KEYWORDS = st.sampled_from([
    "%YAML:1.0\n", "---\n", "!!opencv-matrix", "<?xml version='1.0'?>", "<opencv_storage>",
    "</opencv_storage>", "camera_matrix:", "K:", "D:", "P0:", "P2:", "Tr:", "rows: 3", "cols: 3",
    "dt: d", "data:", "[", "]", "{", "}", ":", ",", "\n", "  ", "#", "distortion_model: plumb_bob",
    "image_width:", "height:", "PINHOLE", "SIMPLE_RADIAL", "OPENCV", "1", "&a", "*a", "!!python/object",
    '"type_id": "opencv-matrix"', '"K"', "M1:", "M2:",
])
TEXT = st.lists(st.one_of(NUMBER_TOKENS, KEYWORDS, st.text(max_size=8)), max_size=80).map(" ".join)


def valid_files(K: np.ndarray, dist: np.ndarray | None) -> dict[str, str]:
    """The same camera in every supported text format."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    d = [] if dist is None else list(dist)
    nums = lambda v: " ".join(repr(float(x)) for x in v)  # noqa: E731
    P = np.c_[K, np.zeros(3)].reshape(-1)
    fs = cv2.FileStorage("x.yml", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
    fs.write("camera_matrix", K)
    if dist is not None:
        fs.write("distortion_coefficients", np.asarray(dist).reshape(-1, 1))
    yml = fs.releaseAndGetString()
    return {
        "3x3": "\n".join(nums(r) for r in K) + ("\n" + nums(d) if d else "") + "\n",
        "fxfy": nums([fx, fy, cx, cy, *d]) + "\n",
        "colmap": f"1 PINHOLE 640 480 {nums([fx, fy, cx + 0.5, cy + 0.5])}\n",
        "kitti": f"P0: {nums(P)}\nP1: {nums(P)}\n",
        "opencv": yml,
        "ros": f"K: [{', '.join(repr(float(v)) for v in K.reshape(-1))}]\n"
               f"D: [{', '.join(repr(float(v)) for v in d)}]\ndistortion_model: plumb_bob\n",
    }


cameras = st.tuples(
    st.floats(1.0, 1e5), st.floats(1.0, 1e5), st.floats(-1e4, 1e4), st.floats(-1e4, 1e4),
    st.one_of(st.none(), st.lists(st.floats(-1, 1), min_size=5, max_size=5)),
)


def mutate(text: str, data) -> bytes:
    """Truncated, with a number replaced by nan/inf/huge, a line dropped, or bytes flipped."""
    b = text.encode()
    kind = data.draw(st.sampled_from(["truncate", "nan", "drop", "flip", "dup"]))
    if kind == "truncate" and b:
        return b[: data.draw(st.integers(0, len(b) - 1))]
    if kind == "nan":
        toks = text.split(" ")
        i = data.draw(st.integers(0, max(len(toks) - 1, 0)))
        toks[i] = data.draw(st.sampled_from(["nan", "inf", "-inf", "1e400", "-0", "0", "1e-400"]))
        return " ".join(toks).encode()
    if kind == "drop":
        lines = text.splitlines()
        if lines:
            del lines[data.draw(st.integers(0, len(lines) - 1))]
        return "\n".join(lines).encode()
    if kind == "flip" and b:
        i = data.draw(st.integers(0, len(b) - 1))
        return b[:i] + bytes([data.draw(st.integers(0, 255))]) + b[i + 1:]
    return b * data.draw(st.integers(2, 50))


def _load_intrinsics(data: bytes) -> None:
    p = _tmpfile(data)
    try:
        try:
            c0, c1 = load_cameras(p)
            check_camera(c0)
            check_camera(c1)
        except Exception as exc:  # noqa: BLE001 - the property is about what is raised
            check_one_line(exc)
        try:
            check_camera(load_camera_table(p).get("image.jpg"))
        except Exception as exc:  # noqa: BLE001
            check_one_line(exc)
    finally:
        p.unlink()


def _intrinsics_random(data) -> None:
    TRIED["intrinsics"] += 1
    kind = data.draw(st.sampled_from(["text", "binary", "mutated", "huge"]))
    if kind == "text":
        blob = data.draw(TEXT).encode()
    elif kind == "binary":
        blob = data.draw(st.binary(max_size=2000))
    elif kind == "huge":
        blob = data.draw(st.sampled_from([b"1 ", b"nan ", b"[", b"P0: ", b"a: "])) * (1 << 21)
    else:
        fx, fy, cx, cy, d = data.draw(cameras)
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        files = valid_files(K, None if d is None else np.array(d))
        blob = mutate(files[data.draw(st.sampled_from(sorted(files)))], data)
    _load_intrinsics(blob)


def _intrinsics_roundtrip(params) -> None:
    """Valid files parse to exactly the camera written (no silent wrong K)."""
    TRIED["intrinsics_valid"] += 1
    fx, fy, cx, cy, d = params
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    dist = None if d is None or not any(d) else np.array(d)
    for name, text in valid_files(K, dist).items():
        p = _tmpfile(text.encode())
        try:
            cam, _ = load_cameras(p)
        finally:
            p.unlink()
        # exact up to float rounding relative to the matrix's scale (RQ for the projections)
        assert np.allclose(cam.K, K, rtol=1e-9, atol=1e-9 * max(1.0, fx, fy, abs(cx), abs(cy))), name
        if dist is not None and name not in ("colmap", "kitti"):
            assert np.allclose(cam.dist, dist), name


def _pairs_file(data) -> None:
    TRIED["pairs"] += 1
    kind = data.draw(st.sampled_from(["text", "binary", "line"]))
    if kind == "binary":
        blob = data.draw(st.binary(max_size=2000))
    elif kind == "text":
        blob = data.draw(TEXT).encode()
    else:
        n = data.draw(st.integers(0, 40))
        toks = ["a.jpg", "b.jpg"] + [data.draw(NUMBER_TOKENS) or "0" for _ in range(n)]
        blob = (" ".join(toks) + "\n").encode()
    p = _tmpfile(blob)
    try:
        pairs = read_pairs(p)
        for pr in pairs:
            if pr.has_gt:
                assert np.all(np.isfinite(pr.K0)) and pr.K0[0, 0] > 0 and np.all(np.isfinite(pr.T_0to1))
    except Exception as exc:  # noqa: BLE001
        check_one_line(exc)
    finally:
        p.unlink()


_JPEG = cv2.imencode(".jpg", np.random.default_rng(0).integers(0, 255, (48, 72, 3), np.uint8))[1].tobytes()
EXIF_VALUES = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.integers(-2**31, 2**32),
    st.tuples(st.integers(0, 2**32 - 1), st.integers(0, 2**32 - 1)),
    st.text(max_size=10), st.binary(max_size=10),
)
EXIF_TAGS = st.sampled_from([0x920A, 0xA405, 0xA20E, 0xA20F, 0xA210, 0xA002, 0xA003])


def _exif_block(data) -> None:
    TRIED["exif"] += 1
    kind = data.draw(st.sampled_from(["tags", "raw", "truncated"]))
    if kind == "tags":
        extra = data.draw(st.dictionaries(EXIF_TAGS, EXIF_VALUES, max_size=5))
        try:
            blob = jpeg_with_exif(_JPEG, None, data.draw(st.one_of(st.none(), st.text(max_size=5))),
                                  None, extra, data.draw(st.one_of(st.none(), st.integers(0, 9))))
        except Exception:  # noqa: BLE001 - Pillow cannot write this value: nothing to read
            return
    else:
        payload = b"Exif\x00\x00" + data.draw(st.sampled_from([b"MM\x00*", b"II*\x00", b""])) \
            + data.draw(st.binary(max_size=400))
        if kind == "truncated":
            payload = jpeg_with_exif(_JPEG, 28, "A", "B")[6:6 + data.draw(st.integers(0, 200))]
        seg = b"\xff\xe1" + (len(payload) + 2).to_bytes(2, "big") + payload
        blob = _JPEG[:2] + seg + _JPEG[2:]
    p = _tmpfile(blob, ".jpg")
    try:
        cam, warning, _ = exif_intrinsics(p, (72, 48))
        if cam is not None:
            check_camera(cam)
            lo, hi = EXIF_FOCAL_RANGE
            assert lo <= cam.fx / 72 <= hi and lo <= cam.fy / 72 <= hi  # never a wild K
            assert (cam.K[0, 2], cam.K[1, 2]) == (35.5, 23.5)
        assert warning is None or "\n" not in warning
    except Exception as exc:  # noqa: BLE001
        check_one_line(exc)
    finally:
        p.unlink()


_PNG = cv2.imencode(".png", np.random.default_rng(1).integers(0, 255, (20, 30), np.uint8))[1].tobytes()


def _image(data) -> None:
    TRIED["images"] += 1
    kind = data.draw(st.sampled_from(["binary", "truncated", "flipped", "header"]))
    base = data.draw(st.sampled_from([_JPEG, _PNG]))
    if kind == "binary":
        blob = data.draw(st.binary(max_size=3000))
    elif kind == "truncated":
        blob = base[: data.draw(st.integers(0, len(base) - 1))]
    elif kind == "flipped":
        i = data.draw(st.integers(0, len(base) - 1))
        blob = base[:i] + bytes([data.draw(st.integers(0, 255))]) + base[i + 1:]
    else:
        blob = base[:16] + data.draw(st.binary(max_size=500))
    p = _tmpfile(blob, data.draw(st.sampled_from([".jpg", ".png", ""])))
    try:
        img = load_image(p)
        assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    except Exception as exc:  # noqa: BLE001
        check_one_line(exc)
    finally:
        p.unlink()


# ----------------------------------------------------------------------------- default run


@fuzz_settings(FUZZ_EXAMPLES)
@given(st.data())
def test_fuzz_intrinsics_files(data) -> None:
    _intrinsics_random(data)


@fuzz_settings(FUZZ_EXAMPLES)
@given(cameras)
def test_fuzz_valid_intrinsics_parse_exactly(params) -> None:
    _intrinsics_roundtrip(params)


@fuzz_settings(FUZZ_EXAMPLES)
@given(st.data())
def test_fuzz_pairs_files(data) -> None:
    _pairs_file(data)


@fuzz_settings(FUZZ_EXAMPLES)
@given(st.data())
def test_fuzz_exif_blocks(data) -> None:
    _exif_block(data)


@fuzz_settings(FUZZ_EXAMPLES)
@given(st.data())
def test_fuzz_images(data) -> None:
    _image(data)


def _huge_png() -> bytes:
    """A PNG whose header claims 60000 x 60000 pixels (3.6 GP), with almost no data."""
    import struct
    import zlib

    def chunk(t: bytes, d: bytes) -> bytes:
        return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d) & 0xFFFFFFFF)

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 60000, 60000, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"\x00" * 1000)) + chunk(b"IEND", b""))


def test_image_with_huge_dimensions_is_a_one_line_error() -> None:
    p = _tmpfile(_huge_png(), ".png")
    try:
        with pytest.raises(VsmatchError) as info:
            load_image(p)
        msg = str(info.value)
        assert "60000x60000 pixels, more than OpenCV reads (CV_IO_MAX_IMAGE_PIXELS" in msg, msg
        # OpenCV's own message carries its version and source path: not the user's business
        assert "loadsave.cpp" not in msg and "OpenCV(" not in msg and "\n" not in msg, msg
    finally:
        p.unlink()


def test_png_with_a_corrupt_chunk_length_is_refused_before_decoding() -> None:
    """Found by the long fuzz run: cv2.imread spent 7-20 s on this 1 KB PNG (an IDAT length
    flipped to 6.4 MB). The chunk walk refuses it without decoding."""
    png = bytearray(_PNG)
    png[33] = 98  # IDAT length 0x00000277 -> 0x00620277
    p = _tmpfile(bytes(png), ".png")
    try:
        with pytest.raises(VsmatchError, match="corrupt PNG .*runs past the end"):
            load_image(p)
    finally:
        p.unlink()


def test_exif_of_a_huge_image_is_no_exif_not_an_error() -> None:
    # Pillow's decompression-bomb guard refuses to open it; that only means "no EXIF".
    p = _tmpfile(_huge_png(), ".png")
    try:
        assert exif_intrinsics(p) == (None, None, None)
    finally:
        p.unlink()


# ----------------------------------------------------------------------------- long run


@pytest.mark.slow
@fuzz_settings(FUZZ_EXAMPLES_SLOW, derandomize=False)
@given(st.data())
def test_fuzz_long_intrinsics(data) -> None:
    _intrinsics_random(data)


@pytest.mark.slow
@fuzz_settings(FUZZ_EXAMPLES_SLOW, derandomize=False)
@given(cameras)
def test_fuzz_long_valid_intrinsics(params) -> None:
    _intrinsics_roundtrip(params)


@pytest.mark.slow
@fuzz_settings(FUZZ_EXAMPLES_SLOW, derandomize=False)
@given(st.data())
def test_fuzz_long_pairs(data) -> None:
    _pairs_file(data)


@pytest.mark.slow
@fuzz_settings(FUZZ_EXAMPLES_SLOW, derandomize=False)
@given(st.data())
def test_fuzz_long_exif(data) -> None:
    _exif_block(data)


@pytest.mark.slow
@fuzz_settings(FUZZ_EXAMPLES_SLOW, derandomize=False)
@given(st.data())
def test_fuzz_long_images(data) -> None:
    _image(data)
