"""Classic estimators on synthetic pixel correspondences of known pose, with outliers."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from vsmatch import geometry as G
from vsmatch import robust
from vsmatch.camera import Camera, make_K, normalize_points
from vsmatch.errors import TooFewMatchesError, VsmatchError

K0 = make_K(700.0, 700.0, 319.5, 239.5)
K1 = make_K(1000.0, 990.0, 512.0, 380.0)


def synthetic(K0, K1, n_in=300, n_out=300, noise_px=0.3, seed=0, dist0=None, dist1=None):
    """Pixel correspondences: n_in projections of a 3D scene (+ noise), n_out random pairs."""
    rng = np.random.default_rng(seed)
    X = rng.uniform([-3, -2, 4], [3, 2, 12], (n_in, 3))
    R = cv2.Rodrigues(np.array([0.02, 0.15, -0.03]))[0]
    t = np.array([-1.0, 0.05, 0.2])
    X1 = X @ R.T + t
    z = np.zeros(3)
    p0 = cv2.projectPoints(X, z, z, K0, dist0)[0].reshape(-1, 2)
    p1 = cv2.projectPoints(X1, z, z, K1, dist1)[0].reshape(-1, 2)
    p0 += rng.normal(0, noise_px, p0.shape)
    p1 += rng.normal(0, noise_px, p1.shape)
    o0 = rng.uniform([0, 0], [2 * K0[0, 2], 2 * K0[1, 2]], (n_out, 2))
    o1 = rng.uniform([0, 0], [2 * K1[0, 2], 2 * K1[1, 2]], (n_out, 2))
    order = rng.permutation(n_in + n_out)
    pts0 = np.concatenate([p0, o0])[order]
    pts1 = np.concatenate([p1, o1])[order]
    is_in = np.concatenate([np.ones(n_in, bool), np.zeros(n_out, bool)])[order]
    return pts0, pts1, is_in, R, t


def check_pose(E, pts0, pts1, cam0, cam1, mask, R, t, tol_deg):
    x0 = normalize_points(pts0, cam0)
    x1 = normalize_points(pts1, cam1)
    R_est, t_est, _ = G.pose_from_essential(E, x0, x1, mask=mask)
    assert G.rotation_error_deg(R_est, R) < tol_deg
    assert G.translation_error_deg(t_est, t) < tol_deg


METHOD_TOL = {"ransac": 3.0, "magsac": 1.0, "accurate": 1.0, "poselib": 1.0}


@pytest.mark.parametrize("method", robust.METHODS)
def test_each_method_one_camera(method: str) -> None:
    cam = Camera(K0)
    pts0, pts1, is_in, R, t = synthetic(K0, K0)
    E, mask = robust.estimate_essential(pts0, pts1, cam, cam, method, threshold=1.0)
    assert E.shape == (3, 3) and mask.dtype == bool and mask.shape == (len(pts0),)
    assert (mask & is_in).sum() / is_in.sum() > 0.8  # recall
    assert (mask & is_in).sum() / mask.sum() > 0.9  # precision
    check_pose(E, pts0, pts1, cam, cam, mask, R, t, METHOD_TOL[method])


@pytest.mark.parametrize("method", robust.METHODS)
def test_each_method_two_cameras_with_distortion(method: str) -> None:
    d0 = np.array([-0.2, 0.05, 0.0005, -0.0008, 0.0])
    cam0, cam1 = Camera(K0, d0), Camera(K1)
    pts0, pts1, is_in, R, t = synthetic(K0, K1, seed=1, dist0=d0)
    E, mask = robust.estimate_essential(pts0, pts1, cam0, cam1, method, threshold=1.0)
    assert (mask & is_in).sum() / is_in.sum() > 0.8
    assert (mask & is_in).sum() / mask.sum() > 0.9
    check_pose(E, pts0, pts1, cam0, cam1, mask, R, t, METHOD_TOL[method])


def test_ignoring_distortion_hurts() -> None:
    # The same data without the coefficients: the inlier set at 1 px collapses, proving
    # that undistortion is really applied.
    d0 = np.array([-0.3, 0.08, 0.0005, -0.0008, 0.0])
    pts0, pts1, is_in, R, t = synthetic(K0, K1, seed=1, dist0=d0)
    _, good = robust.estimate_essential(pts0, pts1, Camera(K0, d0), Camera(K1), "accurate")
    _, bad = robust.estimate_essential(pts0, pts1, Camera(K0), Camera(K1), "accurate")
    assert (bad & is_in).sum() < 0.8 * (good & is_in).sum()


@pytest.mark.parametrize("method", ["ransac", "accurate"])
def test_normalised_path_equals_opencv_pixel_path(method: str) -> None:
    # Two cameras that differ by a hair take the normalise-yourself path; its threshold
    # scaling must reproduce what OpenCV does with one K.
    pts0, pts1, _, _, _ = synthetic(K0, K0, seed=2)
    same = Camera(K0)
    near = Camera(K0 + np.diag([1e-9, 1e-9, 0]))
    E_px, m_px = robust.estimate_essential(pts0, pts1, same, same, method)
    E_n, m_n = robust.estimate_essential(pts0, pts1, same, near, method)
    assert (m_px != m_n).sum() <= 2
    E_px, E_n = E_px / np.linalg.norm(E_px), E_n / np.linalg.norm(E_n)
    assert min(np.abs(E_px - E_n).max(), np.abs(E_px + E_n).max()) < 1e-3


@pytest.mark.parametrize("method", ["ransac", "accurate", "poselib"])
def test_threshold_is_in_pixels(method: str) -> None:
    # Inliers displaced by 4 px along the image-1 epipolar line normal are rejected at
    # 1 px and accepted at 8 px.
    cam = Camera(K0)
    pts0, pts1, is_in, R, t = synthetic(K0, K0, n_out=0, noise_px=0.0, seed=3)
    E = G.essential_from_pose(R, t)
    F = np.linalg.inv(K0).T @ E @ np.linalg.inv(K0)
    lines = np.c_[pts0, np.ones(len(pts0))] @ F.T
    normal = lines[:, :2] / np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
    moved = np.zeros(len(pts0), bool)
    moved[::4] = True
    p1 = pts1.copy()
    p1[moved] += 4.0 * normal[moved]
    _, m_tight = robust.estimate_essential(pts0, p1, cam, cam, method, threshold=1.0)
    _, m_loose = robust.estimate_essential(pts0, p1, cam, cam, method, threshold=8.0)
    assert m_tight[~moved].mean() > 0.95 and m_tight[moved].mean() < 0.05
    assert m_loose[moved].mean() > 0.9


def test_too_few_points_and_bad_arguments() -> None:
    cam = Camera(K0)
    pts0, pts1, _, _, _ = synthetic(K0, K0, n_in=4, n_out=0)
    with pytest.raises(TooFewMatchesError):
        robust.estimate_essential(pts0, pts1, cam, cam)
    with pytest.raises(VsmatchError, match="unknown robust method"):
        robust.estimate_essential(pts0, pts1, cam, cam, "lmeds")
    with pytest.raises(VsmatchError, match="differ in length"):
        robust.estimate_essential(pts0, pts1[:3], cam, cam)


def test_poselib_is_available_in_test_environment() -> None:
    # pyproject's [test] extra installs PoseLib; the poselib tests above must not be vacuous.
    assert robust.poselib_available()
    assert "poselib" in robust.available_methods()
