"""The focal length from the pair (synthetic scenes with exact focal lengths, then real pairs
through the pipeline, the API and the CLI without --K)."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import read_gt_pair, run_cli
from exif_writer import jpeg_with_exif
from vsmatch.camera.selfcal import estimate_focals
from vsmatch.geometry import fundamental_from_essential

SIZE = (1024, 768)
R_GENERIC = cv2.Rodrigues(np.array([0.1, -0.25, 0.08]))[0]
T_GENERIC = np.array([1.5, 0.5, 0.8])


def scene(f0: float, f1: float, R: np.ndarray, t: np.ndarray, planar: bool = False,
          n: int = 300, noise: float = 0.3, outliers: int = 0, seed: int = 0):
    """Pixel matches (n, 2) x 2 of random 3-D points seen by two centred cameras."""
    rng = np.random.default_rng(seed)
    X = rng.uniform([-3, -2, 6], [3, 2, 12], (n, 3))
    if planar:
        X[:, 2] = 8.0
    c = np.array([(SIZE[0] - 1) / 2, (SIZE[1] - 1) / 2])

    def proj(f, Y):
        return Y[:, :2] / Y[:, 2:] * f + c + rng.normal(0, noise, (len(Y), 2))

    p0, p1 = proj(f0, X), proj(f1, X @ R.T + t)
    if outliers:
        p1[:outliers] = rng.uniform([0, 0], SIZE, (outliers, 2))
    return p0, p1


def test_shared_focal_from_one_camera() -> None:
    p0, p1 = scene(900, 900, R_GENERIC, T_GENERIC, outliers=60)
    est = estimate_focals(p0, p1, SIZE, SIZE, shared=True)
    assert est.ok and est.method == "shared_focal"
    assert est.focal0 == est.focal1 and abs(est.focal0 - 900) / 900 < 0.01


def test_two_focals_from_the_fundamental_matrix() -> None:
    p0, p1 = scene(900, 1300, R_GENERIC, T_GENERIC)
    est = estimate_focals(p0, p1, SIZE, SIZE)
    assert est.ok and est.method == "fundamental"
    assert abs(est.focal0 - 900) / 900 < 0.02 and abs(est.focal1 - 1300) / 1300 < 0.02


def test_one_unknown_focal() -> None:
    p0, p1 = scene(900, 1300, R_GENERIC, T_GENERIC)
    est = estimate_focals(p0, p1, SIZE, SIZE, known0=900.0)
    assert est.ok and est.method == "one_focal" and est.focal0 is None
    assert abs(est.focal1 - 1300) / 1300 < 0.01


@pytest.mark.parametrize("case", ["plane", "forward", "sideways"])
def test_unrecoverable_focal_is_said(case: str) -> None:
    if case == "plane":
        p0, p1 = scene(900, 900, R_GENERIC, T_GENERIC, planar=True)
    elif case == "forward":
        p0, p1 = scene(900, 900, np.eye(3), np.array([0.0, 0.0, 1.0]))
    else:  # parallel optical axes
        p0, p1 = scene(900, 900, np.eye(3), np.array([1.0, 0.0, 0.0]))
    est = estimate_focals(p0, p1, SIZE, SIZE, shared=True)
    assert not est.ok and est.focal0 is None and est.reason
    if case == "plane":
        assert "homography" in est.reason


def test_fundamental_from_essential_is_epipolar_in_pixels() -> None:
    K0 = np.array([[900.0, 0, 511.5], [0, 900, 383.5], [0, 0, 1]])
    K1 = np.array([[1300.0, 0, 511.5], [0, 1300, 383.5], [0, 0, 1]])
    p0, p1 = scene(900, 1300, R_GENERIC, T_GENERIC, noise=0.0)
    tx = np.array([[0, -T_GENERIC[2], T_GENERIC[1]], [T_GENERIC[2], 0, -T_GENERIC[0]],
                   [-T_GENERIC[1], T_GENERIC[0], 0]])
    F = fundamental_from_essential(tx @ R_GENERIC, K0, K1)
    r = np.abs(np.sum(np.c_[p1, np.ones(len(p1))] * (np.c_[p0, np.ones(len(p0))] @ F.T), axis=1))
    assert np.linalg.norm(F) == pytest.approx(1.0) and r.max() < 1e-9


@pytest.fixture(scope="module")
def strecha_pair(shared_data: Path) -> dict:
    return read_gt_pair(shared_data / "strecha", 0)


def test_api_without_K_estimates_the_focal_and_the_calibrated_pose(strecha_pair: dict) -> None:
    from vsmatch.geometry import rotation_error_deg, translation_error_deg
    from vsmatch.pipeline import TwoViewEstimator

    p = strecha_pair
    est = TwoViewEstimator(method="ratio+poselib")
    res = est.estimate(p["image0"], p["image1"])
    assert (res.K1_source, res.K2_source) == ("estimated", "estimated") and not res.warnings
    f_gt = p["K0"][0, 0]
    assert abs(res.K1[0, 0] - f_gt) / f_gt < 0.03 and np.array_equal(res.K1, res.K2)
    assert rotation_error_deg(res.R, p["T"][:3, :3]) < 1.0
    assert translation_error_deg(res.t, p["T"][:3, 3]) < 2.0
    # F agrees with E and the K used, for the inliers
    kp0 = res.keypoints1[res.matches[res.inliers, 0]].astype(np.float64)
    kp1 = res.keypoints2[res.matches[res.inliers, 1]].astype(np.float64)
    F = res.F
    Fx0 = np.c_[kp0, np.ones(len(kp0))] @ F.T
    d = np.abs(np.sum(np.c_[kp1, np.ones(len(kp1))] * Fx0, axis=1)) / np.hypot(Fx0[:, 0], Fx0[:, 1])
    assert np.median(d) < 1.0  # pixels from the epipolar line
    calib = est.estimate(p["image0"], p["image1"], p["K0"], p["K1"])
    assert calib.K2_source == "file" and np.array_equal(calib.K1, p["K0"])
    assert rotation_error_deg(res.R, calib.R) < 1.0
    assert est.estimate(p["image0"], p["image1"], None, p["K1"]).K2_source == "file"


def test_cli_pair_without_K_writes_the_intrinsics_used(strecha_pair: dict, tmp_path: Path) -> None:
    """End to end with the default method: EXIF on one copy (35 mm equivalent from the GT
    focal), the other image's focal length estimated from the pair given the first."""
    p = strecha_pair
    f35 = round(p["K0"][0, 0] / 1536 * 36)
    img0 = tmp_path / "a.jpg"
    img0.write_bytes(jpeg_with_exif(Path(p["image0"]).read_bytes(), f35, "Cam", "A"))
    out = tmp_path / "r.json"
    npz = tmp_path / "r.npz"
    r = run_cli("pair", img0, p["image1"], "--json", out, "--npz", npz, "-q")
    assert r.returncode == 0, r.stderr
    doc = json.loads(out.read_text())
    assert doc["K1_source"] == "exif" and doc["K2_source"] in ("estimated", "prior")
    assert doc["K1"][0][0] == pytest.approx(f35 / 36 * 1536)
    assert np.array(doc["F"]).shape == (3, 3) and isinstance(doc["warnings"], list)
    if doc["K2_source"] == "prior":
        assert "not recoverable" in r.stderr
    z = np.load(npz)
    assert str(z["K1_source"]) == "exif" and z["F"].shape == (3, 3)
    assert np.allclose(z["K1"], doc["K1"])
