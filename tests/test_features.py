"""Image loading policy, SIFT, exact NN matching, model input and the feature cache."""
from __future__ import annotations

import os
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest

from vsmatch import features as F
from vsmatch.errors import ImageError


@pytest.fixture(scope="module")
def pair_images(example_pair: Path):
    return F.load_image(example_pair / "image0.png"), F.load_image(example_pair / "image1.png")


@pytest.fixture(scope="module")
def pair_features(pair_images):
    return F.detect(pair_images[0]), F.detect(pair_images[1])


def gradient_image(h: int = 40, w: int = 60) -> np.ndarray:
    """RGB uint8 with distinct channels so that channel order mistakes show."""
    y, x = np.mgrid[0:h, 0:w]
    return np.stack([(x * 4) % 256, (y * 6) % 256, np.full_like(x, 200)], -1).astype(np.uint8)


# ----------------------------------------------------------------------------- loading


def test_colour_png_is_rgb(tmp_path: Path) -> None:
    rgb = gradient_image()
    cv2.imwrite(str(tmp_path / "c.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    out = F.load_image(tmp_path / "c.png")
    assert out.dtype == np.uint8 and out.shape == (40, 60, 3)
    assert np.array_equal(out, rgb)


def test_grey_png_becomes_three_channels(tmp_path: Path) -> None:
    g = gradient_image()[:, :, 0]
    cv2.imwrite(str(tmp_path / "g.png"), g)
    out = F.load_image(tmp_path / "g.png")
    assert out.shape == (40, 60, 3)
    assert all(np.array_equal(out[:, :, c], g) for c in range(3))


def test_sixteen_bit_is_scaled_by_its_maximum(tmp_path: Path) -> None:
    g = (np.arange(40 * 60).reshape(40, 60) % 4096).astype(np.uint16)  # 12-bit data in 16 bits
    cv2.imwrite(str(tmp_path / "g16.png"), g)
    out = F.load_image(tmp_path / "g16.png")
    assert out.dtype == np.uint8
    expect = np.clip(np.rint(g.astype(np.float64) * 255.0 / g.max()), 0, 255).astype(np.uint8)
    assert np.array_equal(out[:, :, 0], expect)
    assert out.max() == 255


def test_rgba_alpha_is_dropped(tmp_path: Path) -> None:
    rgb = gradient_image()
    bgra = np.dstack([cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), np.full((40, 60), 7, np.uint8)])
    cv2.imwrite(str(tmp_path / "a.png"), bgra)
    assert np.array_equal(F.load_image(tmp_path / "a.png"), rgb)


def _jpeg_with_orientation(img_bgr: np.ndarray, orientation: int) -> bytes:
    """A JPEG with a minimal EXIF APP1 segment holding only the Orientation tag."""
    ok, buf = cv2.imencode(".jpg", img_bgr, [cv2.IMWRITE_JPEG_QUALITY, 98])
    assert ok
    tiff = b"II*\x00" + struct.pack("<I", 8) + struct.pack("<H", 1)
    tiff += struct.pack("<HHIHH", 0x0112, 3, 1, orientation, 0) + struct.pack("<I", 0)
    payload = b"Exif\x00\x00" + tiff
    app1 = b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload
    data = buf.tobytes()
    return data[:2] + app1 + data[2:]


def test_exif_orientation_is_applied(tmp_path: Path) -> None:
    img = np.zeros((20, 40, 3), np.uint8)
    img[:, :20] = (0, 0, 255)  # left half red (BGR)
    (tmp_path / "o.jpg").write_bytes(_jpeg_with_orientation(img, 6))  # 6: rotate 90° clockwise
    out = F.load_image(tmp_path / "o.jpg")
    assert out.shape == (40, 20, 3)  # portrait, as a viewer shows it
    assert out[5, 10, 0] > 200 and out[35, 10, 0] < 60  # red now on top
    (tmp_path / "n.jpg").write_bytes(_jpeg_with_orientation(img, 1))
    assert F.load_image(tmp_path / "n.jpg").shape == (20, 40, 3)


@pytest.mark.parametrize("content, match", [
    (None, "not found"),
    (b"", "empty"),
    (b"this is not an image at all", "cannot decode"),
    (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR", "corrupt PNG .*runs past the end"),  # truncated PNG
])
def test_bad_images(tmp_path: Path, content: bytes | None, match: str) -> None:
    p = tmp_path / "x.png"
    if content is not None:
        p.write_bytes(content)
    with pytest.raises(ImageError, match=match):
        F.load_image(p)


def test_directory_is_not_an_image(tmp_path: Path) -> None:
    with pytest.raises(ImageError, match="not a file"):
        F.load_image(tmp_path)


# ----------------------------------------------------------------------------- SIFT


def test_detect_caps_and_keeps_strongest(pair_images) -> None:
    img = pair_images[0]
    full = F.detect(img)
    assert 0 < len(full) <= 2000
    assert full.keypoints.dtype == np.float32 and full.descriptors.shape == (len(full), 128)
    few = F.detect(img, num_features=50)
    assert len(few) == 50
    assert few.descriptors.shape == (50, 128)


def test_detect_on_blank_image_is_empty() -> None:
    f = F.detect(np.full((100, 100, 3), 128, np.uint8))
    assert len(f) == 0 and f.descriptors.shape == (0, 128)
    m = F.match_nn(f, f)
    assert len(m) == 0


# ----------------------------------------------------------------------------- matching


def test_match_nn_equals_bfmatcher(pair_features) -> None:
    f0, f1 = pair_features
    m = F.match_nn(f0, f1)
    assert m.matches.shape == (len(f0), 2) and m.matches.dtype == np.int64
    assert np.array_equal(m.matches[:, 0], np.arange(len(f0)))
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(f0.descriptors, f1.descriptors, k=2)
    nn = np.array([k[0].trainIdx for k in knn])
    d1 = np.array([k[0].distance for k in knn])
    d2 = np.array([k[1].distance for k in knn])
    assert np.array_equal(m.matches[:, 1], nn)
    assert np.allclose(m.distances, d1, rtol=1e-5, atol=1e-3)
    assert np.allclose(m.ratios, d1 / d2, rtol=1e-4, atol=1e-5)
    cross = cv2.BFMatcher(cv2.NORM_L2, crossCheck=True).match(f0.descriptors, f1.descriptors)
    mutual = np.zeros(len(f0), bool)
    mutual[[c.queryIdx for c in cross]] = True
    assert np.array_equal(m.mutual, mutual)


def test_match_nn_exact_for_non_integer_descriptors() -> None:
    rng = np.random.default_rng(0)
    d0 = rng.normal(size=(300, 128)).astype(np.float32)
    d1 = rng.normal(size=(250, 128)).astype(np.float32)
    m = F.match_nn(F.Features(np.zeros((300, 2), np.float32), d0),
                   F.Features(np.zeros((250, 2), np.float32), d1))
    d = ((d0[:, None, :].astype(np.float64) - d1[None].astype(np.float64)) ** 2).sum(-1)
    assert np.array_equal(m.matches[:, 1], d.argmin(1))
    s = np.sort(d, axis=1)
    assert np.allclose(m.ratios, np.sqrt(s[:, 0] / s[:, 1]), rtol=1e-5)
    assert np.array_equal(m.mutual, d.argmin(0)[d.argmin(1)] == np.arange(300))


def test_match_nn_single_candidate_ratio() -> None:
    f0 = F.Features(np.zeros((3, 2), np.float32), np.eye(3, 128, dtype=np.float32) * 10)
    f1 = F.Features(np.zeros((1, 2), np.float32), np.ones((1, 128), np.float32))
    m = F.match_nn(f0, f1)
    assert np.array_equal(m.matches[:, 1], [0, 0, 0]) and np.all(m.ratios == 0)


# ----------------------------------------------------------------------------- model input


def test_model_image_is_official_resize(pair_images) -> None:
    img = pair_images[0]
    out = F.model_image(img)
    assert out.shape == (3, 120, 160) and out.dtype == np.float32
    ref = cv2.resize(img, (160, 120), interpolation=cv2.INTER_LINEAR).astype(np.float32)
    assert np.array_equal(out, ref.transpose(2, 0, 1))
    assert out.max() > 1.5  # 0-255, not 0-1
    same = np.full((120, 160, 3), 9, np.uint8)
    assert np.array_equal(F.model_image(same), np.full((3, 120, 160), 9, np.float32))


# ----------------------------------------------------------------------------- cache


def test_feature_cache_memory_and_disk(tmp_path: Path, example_pair: Path) -> None:
    src = tmp_path / "img.png"
    src.write_bytes((example_pair / "image0.png").read_bytes())
    cache = F.FeatureCache(tmp_path / "cache")
    a = cache.get(src)
    assert cache.misses == 1
    assert cache.get(src) is a and cache.hits == 1
    assert len(list((tmp_path / "cache").glob("*.npz"))) == 1
    fresh = F.FeatureCache(tmp_path / "cache")
    b = fresh.get(src)
    assert fresh.misses == 0 and fresh.hits == 1
    assert np.array_equal(a.features.keypoints, b.features.keypoints)
    assert np.array_equal(a.features.descriptors, b.features.descriptors)
    assert np.array_equal(a.model_image, b.model_image) and a.image_size == b.image_size == (640, 480)


def test_feature_cache_sees_changed_files(tmp_path: Path, example_pair: Path) -> None:
    src = tmp_path / "img.png"
    src.write_bytes((example_pair / "image0.png").read_bytes())
    cache = F.FeatureCache(tmp_path / "cache")
    a = cache.get(src)
    src.write_bytes((example_pair / "image1.png").read_bytes())
    st = src.stat()
    os.utime(src, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    b = cache.get(src)
    assert cache.misses == 2
    assert not np.array_equal(a.features.keypoints[:50], b.features.keypoints[:50])


def test_feature_cache_recomputes_corrupt_entries(tmp_path: Path, example_pair: Path) -> None:
    cache = F.FeatureCache(tmp_path / "cache")
    a = cache.get(example_pair / "image0.png")
    for f in (tmp_path / "cache").glob("*.npz"):
        f.write_bytes(b"garbage")
    fresh = F.FeatureCache(tmp_path / "cache")
    b = fresh.get(example_pair / "image0.png")
    assert fresh.misses == 1
    assert np.array_equal(a.features.descriptors, b.features.descriptors)


def test_feature_cache_missing_image(tmp_path: Path) -> None:
    with pytest.raises(ImageError, match="not found"):
        F.FeatureCache().get(tmp_path / "missing.jpg")


def test_feature_cache_lookup_computes_nothing(tmp_path: Path, example_pair: Path) -> None:
    cache = F.FeatureCache(tmp_path / "cache")
    assert cache.lookup(example_pair / "image0.png") is None and cache.misses == 0
    a = cache.get(example_pair / "image0.png")
    assert cache.lookup(example_pair / "image0.png") is a and cache.hits == 1
    with pytest.raises(ImageError, match="not found"):
        cache.lookup(tmp_path / "missing.jpg")


def test_opencv_threads_is_restored() -> None:
    from vsmatch.threads import fixed_opencv_threads

    before = cv2.getNumThreads()
    with pytest.raises(RuntimeError):
        with fixed_opencv_threads(1):
            assert cv2.getNumThreads() == 1
            raise RuntimeError
    assert cv2.getNumThreads() == before


@pytest.mark.parametrize("side_by_side", [True, False])
def test_pair_features_side_by_side_equal_one_after_the_other(tmp_path: Path, example_pair: Path,
                                                              side_by_side: bool) -> None:
    """SIFT on the two images at once (two threads) or one after the other gives the features
    of two separate calls."""
    from vsmatch.pipeline import TwoViewEstimator

    paths = [example_pair / "image0.png", example_pair / "image1.png"]
    ref = [F.FeatureCache().get(p) for p in paths]
    cache = F.FeatureCache(tmp_path / "cache")
    est = TwoViewEstimator(cache=cache, sift_side_by_side=side_by_side)
    assert est.sift_side_by_side is side_by_side
    timings: dict[str, float] = {}
    got = est.features_pair(*paths, timings)
    for r, g in zip(ref, got):
        assert np.array_equal(r.features.keypoints, g.features.keypoints)
        assert np.array_equal(r.features.descriptors, g.features.descriptors)
        assert np.array_equal(r.model_image, g.model_image)
    assert cache.misses == 2 and {"read", "sift", "resize", "features"} <= set(timings)
    # Arrays, and one cached image beside one array.
    arrays = [F.load_image(p) for p in paths]
    got = est.features_pair(arrays[0], paths[1])
    assert np.array_equal(got[0].features.descriptors, ref[0].features.descriptors)
    assert got[1] is cache.lookup(paths[1])
    # The first image's error comes first, whatever the second image is.
    with pytest.raises(ImageError, match="not found"):
        est.features_pair(tmp_path / "missing.jpg", tmp_path / "also-missing.jpg")
    with pytest.raises(ImageError, match="not found"):
        est.features_pair(arrays[0], tmp_path / "missing.jpg")


AMD_CPUINFO = """processor\t: 0
vendor_id\t: AuthenticAMD
cpu family\t: 25
model\t\t: 1
model name\t: AMD EPYC

processor\t: 1
vendor_id\t: GenuineIntel
cpu family\t: 6
model\t\t: 167
"""


def test_sift_schedule_by_cpu() -> None:
    """The pair's SIFT schedule follows the CPU measurements table; unknown CPUs and single
    CPUs run one image after the other (OpenCV's threads)."""
    from vsmatch.runtime.precision import cpu_identity

    assert cpu_identity(AMD_CPUINFO) == ("AuthenticAMD", 25, 1)  # the first processor only
    assert cpu_identity("flags\t: avx2\n") is None
    assert F.sift_schedule(("AuthenticAMD", 25, 1), cpus=2)[0] is False
    ok, why = F.sift_schedule(("GenuineIntel", 6, 167), cpus=2)
    assert ok is True and "measured: side by side" in why
    ok, why = F.sift_schedule(("GenuineIntel", 6, 999), cpus=2)
    assert ok is False and "not measured" in why
    assert F.sift_schedule(("GenuineIntel", 6, 167), cpus=1) == (False, "one CPU: one after the other")
    from vsmatch.pipeline import TwoViewEstimator

    est = TwoViewEstimator()
    assert (est.sift_side_by_side, est.sift_schedule_reason) == F.sift_schedule()


def test_first_pair_loads_the_network_beside_sift(tmp_path: Path, example_pair: Path) -> None:
    """The first vsformer pair loads the weights in a thread while SIFT runs: the same pose as
    with a loaded network, a 'load model' timing; errors keep their order (the images' first,
    then the weights'), and the classic methods load nothing."""
    from vsmatch.errors import WeightsError
    from vsmatch.pipeline import TwoViewEstimator

    paths = [example_pair / "image0.png", example_pair / "image1.png"]
    K = np.loadtxt(example_pair / "K.txt")
    fresh = TwoViewEstimator()
    first = fresh.estimate(*paths, K)
    assert "load model" in first.timings and fresh._pruner is not None
    again = TwoViewEstimator(pruner=fresh.pruner).estimate(*paths, K)
    assert "load model" not in again.timings
    np.testing.assert_array_equal(first.R, again.R)
    np.testing.assert_array_equal(first.inliers, again.inliers)
    missing = tmp_path / "no-such-weights.safetensors"
    with pytest.raises(WeightsError, match="not found"):
        TwoViewEstimator(weights=str(missing)).estimate(*paths, K)
    with pytest.raises(ImageError, match="not found"):
        TwoViewEstimator(weights=str(missing)).estimate(tmp_path / "missing.jpg", paths[1], K)
    classic = TwoViewEstimator(method="ratio+poselib")
    assert "load model" not in classic.estimate(*paths, K).timings and classic._pruner is None
