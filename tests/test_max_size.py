"""--max-size: SIFT on a shrunk copy of a large image, keypoints back in the original pixels."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from conftest import read_gt_pair, run_cli
from vsmatch.errors import ImageError
from vsmatch.features import DEFAULT_MAX_SIZE, FeatureCache, check_max_size, detect, detection_scale, load_image


def test_detection_scale():
    assert detection_scale((3072, 2048), 1600) == (1600, 1067)
    assert detection_scale((2048, 3072), 1600) == (1067, 1600)
    assert detection_scale((1600, 1200), 1600) is None  # not larger: untouched
    assert detection_scale((3072, 2048), 0) is None
    assert check_max_size(0) == 0 and check_max_size(1600) == 1600
    for bad in (-1, 1.5, "x"):
        with pytest.raises(ImageError):
            check_max_size(bad)


def test_keypoints_are_the_shrunk_image_keypoints_in_original_pixels(shared_data):
    p = read_gt_pair(shared_data / "strecha_full", 0)
    grey = cv2.cvtColor(load_image(p["image0"]), cv2.COLOR_RGB2GRAY)  # 3072x2048
    full = detect(grey, 2000, max_size=1536)
    half = detect(cv2.resize(grey, (1536, 1024), interpolation=cv2.INTER_AREA), 2000)
    np.testing.assert_array_equal(full.descriptors, half.descriptors)
    # pixel centres: (i + 0.5) * 2 - 0.5
    np.testing.assert_allclose(full.keypoints, (half.keypoints + 0.5) * 2 - 0.5, atol=1e-4)


def test_cache_key_includes_max_size(shared_data, tmp_path):
    img = read_gt_pair(shared_data / "strecha_full", 0)["image0"]
    a = FeatureCache(tmp_path, max_size=1600).get(img)
    b = FeatureCache(tmp_path, max_size=0).get(img)
    c = FeatureCache(tmp_path, max_size=1600)
    again = c.get(img)
    assert c.hits == 1 and c.misses == 0  # same settings: from disk
    assert len(list(tmp_path.glob("*.npz"))) == 2  # one entry per max_size
    assert not np.array_equal(a.features.keypoints, b.features.keypoints)
    np.testing.assert_array_equal(a.features.keypoints, again.features.keypoints)
    assert a.image_size == b.image_size == (3072, 2048)


def test_cli_pair_on_a_full_size_photo(shared_data, tmp_path):
    """A 3072x2048 pair with its own K: max-size keeps the K and the pose accurate."""
    from vsmatch.geometry import rotation_error_deg, translation_error_deg

    p = read_gt_pair(shared_data / "strecha_full", 0)
    K = tmp_path / "K.txt"
    np.savetxt(K, p["K0"])
    errs = {}
    for ms in (DEFAULT_MAX_SIZE, 0):
        out = tmp_path / f"{ms}.json"
        r = run_cli("pair", p["image0"], p["image1"], "--K", K, "--method", "ratio+magsac",
                    "--max-size", ms, "--json", out, "-q")
        assert r.returncode == 0, r.stderr
        d = json.loads(out.read_text())
        kp = np.array(d["keypoints1"])
        assert kp[:, 0].max() > 1600  # keypoints in the original 3072-pixel frame
        R, t = np.array(d["R"]), np.array(d["t"])
        errs[ms] = (rotation_error_deg(R, p["T"][:3, :3]), translation_error_deg(t, p["T"][:3, 3]))
    assert max(errs[DEFAULT_MAX_SIZE]) < 2.0, errs
    r = run_cli("pair", p["image0"], p["image1"], "--K", K, "--max-size", "-5")
    assert r.returncode == 2 and "max-size" in r.stderr.lower()


def test_cli_default_is_the_library_default():
    from vsmatch.cli import main

    opt = next(o for o in main.commands["pair"].params if o.name == "max_size")
    assert opt.default == DEFAULT_MAX_SIZE


def test_training_caches_keep_their_own_default():
    """dataset build / build-shared default to the size the shipped weights' caches used."""
    from vsmatch.cli import main
    from vsmatch.training.build import TRAINING_MAX_SIZE

    dataset = main.commands["dataset"]
    for cmd in (dataset.commands["build"], dataset.commands["build-shared"]):
        opt = next(o for o in cmd.params if o.name == "max_size")
        assert opt.default == TRAINING_MAX_SIZE
