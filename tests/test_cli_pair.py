"""End-to-end: ``vsmatch pair`` as a subprocess on the example pair and on real pairs."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import REPO_ROOT, read_gt_pair, run_cli
from vsmatch.geometry import rotation_error_deg, translation_error_deg

JSON_KEYS = {"R", "t", "E", "method", "num_matches", "num_inliers", "timings", "keypoints1",
             "keypoints2", "matches", "scores", "inliers", "threshold", "image1", "image2",
             "K1", "K2", "confidence"}


def write_matrix(path: Path, M: np.ndarray) -> Path:
    path.write_text("".join(" ".join(repr(float(v)) for v in row) + "\n" for row in M))
    return path


def assert_clean_error(r, *needles: str) -> None:
    assert r.returncode != 0
    assert "Traceback" not in r.stderr, r.stderr
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    for n in needles:
        assert n in lines[0], lines[0]


def test_example_pair_all_outputs(example_pair: Path, tmp_path: Path) -> None:
    e = example_pair
    r = run_cli("pair", e / "image0.png", e / "image1.png", "--K", e / "K.txt",
                "--gt", e / "pose_gt.txt", "--method", "magsac", "--json", tmp_path / "o.json",
                "--npz", tmp_path / "o.npz", "--viz", tmp_path / "o.png")
    assert r.returncode == 0, r.stderr
    for text in ("relative pose", "matches", "inliers", "rotation error", "translation error",
                 "time per stage", "sift", "robust", "total"):
        assert text in r.stdout
    d = json.loads((tmp_path / "o.json").read_text())
    assert JSON_KEYS <= set(d)
    assert np.array(d["R"]).shape == (3, 3) and len(d["t"]) == 3 and np.array(d["E"]).shape == (3, 3)
    M = d["num_matches"]
    assert len(d["matches"]) == len(d["scores"]) == len(d["inliers"]) == M > 0
    assert sum(d["inliers"]) == d["num_inliers"]
    assert np.array(d["keypoints1"]).shape[1] == 2 and np.array(d["keypoints2"]).shape[1] == 2
    assert d["rotation_error_deg"] < 2.0 and d["translation_error_deg"] < 2.0
    T = np.loadtxt(e / "pose_gt.txt")
    assert rotation_error_deg(np.array(d["R"]), T[:3, :3]) == pytest.approx(d["rotation_error_deg"])
    with np.load(tmp_path / "o.npz") as z:
        assert np.allclose(z["R"], d["R"]) and z["inliers"].sum() == d["num_inliers"]
        assert z["matches"].shape == (M, 2) and z["keypoints1"].dtype == np.float32
    img = cv2.imread(str(tmp_path / "o.png"))
    assert img is not None and img.shape == (480, 1280, 3)


def test_readme_command_default_method(example_pair: Path, tmp_path: Path) -> None:
    """The README's first command (no --method): the shipped weights prune, PoseLib refines."""
    from vsmatch.pipeline import DEFAULT_METHOD

    e = example_pair
    r = run_cli("pair", e / "image0.png", e / "image1.png", "--K", e / "K.txt",
                "--gt", e / "pose_gt.txt", "--json", tmp_path / "o.json")
    assert r.returncode == 0, r.stderr
    assert f"relative pose ({DEFAULT_METHOD})" in r.stdout and "prune" in r.stdout
    d = json.loads((tmp_path / "o.json").read_text())
    assert d["method"] == DEFAULT_METHOD == "vsformer+poselib"
    assert {"prune", "load model"} <= set(d["timings"]) and d["num_inliers"] >= 100
    assert d["rotation_error_deg"] < 0.5 and d["translation_error_deg"] < 1.0


REAL_PAIRS = [("strecha", 0), ("strecha", 100), ("kitti", 0), ("kitti", 50)]


@pytest.mark.parametrize("folder, index", REAL_PAIRS)
def test_real_pair_magsac(shared_data: Path, tmp_path: Path, folder: str, index: int) -> None:
    g = read_gt_pair(shared_data / folder, index)
    k0 = write_matrix(tmp_path / "K0.txt", g["K0"])
    k1 = write_matrix(tmp_path / "K1.txt", g["K1"])
    gt = write_matrix(tmp_path / "T.txt", g["T"])
    r = run_cli("pair", g["image0"], g["image1"], "--K", k0, "--K2", k1, "--gt", gt,
                "--method", "magsac", "--json", tmp_path / "o.json", "-q")
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == ""  # --quiet
    d = json.loads((tmp_path / "o.json").read_text())
    assert JSON_KEYS <= set(d)
    err = max(rotation_error_deg(np.array(d["R"]), g["T"][:3, :3]),
              translation_error_deg(np.array(d["t"]), g["T"][:3, 3]))
    assert err < 5.0, f"{folder} pair {index}: pose error {err:.2f} deg"
    assert d["num_matches"] == len(d["keypoints1"]) <= 2000


# ----------------------------------------------------------------------------- bad input


@pytest.fixture
def ex(example_pair: Path) -> dict:
    e = example_pair
    return {"i0": e / "image0.png", "i1": e / "image1.png", "K": e / "K.txt"}


def test_missing_image(ex, tmp_path: Path) -> None:
    r = run_cli("pair", tmp_path / "nope.jpg", ex["i1"], "--K", ex["K"])
    assert_clean_error(r, "image not found", "nope.jpg")


def test_not_an_image(ex, tmp_path: Path) -> None:
    bad = tmp_path / "fake.png"
    bad.write_text("definitely not a PNG\n")
    assert_clean_error(run_cli("pair", ex["i0"], bad, "--K", ex["K"]), "cannot decode", "fake.png")


def test_unparsable_intrinsics(ex, tmp_path: Path) -> None:
    k = tmp_path / "K.txt"
    k.write_text("fx=525 fy=525\n")
    assert_clean_error(run_cli("pair", ex["i0"], ex["i1"], "--K", k), "cannot parse", "K.txt")


def test_zero_focal_length(ex, tmp_path: Path) -> None:
    k = tmp_path / "K.txt"
    k.write_text("0 0 319.5\n0 525 239.5\n0 0 1\n")
    assert_clean_error(run_cli("pair", ex["i0"], ex["i1"], "--K", k), "focal length must be positive")


def test_identical_images(ex) -> None:
    r = run_cli("pair", ex["i0"], ex["i0"], "--K", ex["K"])
    assert_clean_error(r, "no baseline")
    assert r.returncode == 3


def test_too_few_matches(ex, tmp_path: Path) -> None:
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((480, 640, 3), 127, np.uint8))
    assert_clean_error(run_cli("pair", ex["i0"], blank, "--K", ex["K"]), "matches", "at least 8")


def test_unknown_method_and_missing_output_folder(ex, tmp_path: Path) -> None:
    assert_clean_error(run_cli("pair", ex["i0"], ex["i1"], "--K", ex["K"], "--method", "lmeds"),
                       "unknown method")
    assert_clean_error(run_cli("pair", ex["i0"], ex["i1"], "--K", ex["K"], "--json",
                               tmp_path / "no" / "such" / "o.json"), "output folder does not exist")


def test_vsformer_with_unusable_weights_is_a_clean_error(ex, tmp_path: Path) -> None:
    r = run_cli("pair", ex["i0"], ex["i1"], "--K", ex["K"], "--method", "vsformer+magsac",
                "--weights", tmp_path / "missing.safetensors")
    assert_clean_error(r)


def test_checkout_entry_point() -> None:
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "cli.py", "pair", "--help"], cwd=REPO_ROOT,
                       capture_output=True, text=True)
    assert r.returncode == 0 and "--K2" in r.stdout and "--method" in r.stdout
