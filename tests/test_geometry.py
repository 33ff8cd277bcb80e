"""Geometry on synthetic scenes of known pose, and against OpenCV on noise-free data."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from vsmatch import geometry as G
from vsmatch.errors import DegenerateGeometryError


def make_scene(seed: int = 0, n: int = 200, forward: bool = False):
    """Random points in front of camera 0, a random pose; normalised correspondences."""
    rng = np.random.default_rng(seed)
    X = rng.uniform([-2, -2, 3], [2, 2, 9], (n, 3))
    R = cv2.Rodrigues(rng.normal(0, 0.15, 3))[0]
    t = np.array([0, 0, 1.0]) + rng.normal(0, 0.1, 3) if forward else rng.normal(0, 1, 3)
    X1 = X @ R.T + t
    x0 = X[:, :2] / X[:, 2:]
    x1 = X1[:, :2] / X1[:, 2:]
    front = X1[:, 2] > 0
    return x0[front], x1[front], R, t


def test_skew_is_cross_product() -> None:
    a, b = np.array([1.0, -2.0, 0.5]), np.array([0.3, 4.0, -1.0])
    assert np.allclose(G.skew(a) @ b, np.cross(a, b))


@pytest.mark.parametrize("seed", range(5))
def test_essential_from_pose_satisfies_epipolar_constraint(seed: int) -> None:
    x0, x1, R, t = make_scene(seed)
    E = G.essential_from_pose(R, t)
    h0 = np.c_[x0, np.ones(len(x0))]
    h1 = np.c_[x1, np.ones(len(x1))]
    assert np.abs(np.einsum("ni,ij,nj->n", h1, E, h0)).max() < 1e-12
    s = np.linalg.svd(E, compute_uv=False)
    assert np.allclose(s, [1, 1, 0], atol=1e-12)  # unit t: singular values 1, 1, 0
    assert np.allclose(E, G.skew(t / np.linalg.norm(t)) @ R)


def test_essential_from_zero_translation_is_an_error() -> None:
    with pytest.raises(DegenerateGeometryError):
        G.essential_from_pose(np.eye(3), np.zeros(3))


@pytest.mark.parametrize("seed", range(8))
def test_pose_from_essential_recovers_pose(seed: int) -> None:
    x0, x1, R, t = make_scene(seed, forward=seed % 2 == 1)
    E = G.essential_from_pose(R, t) * (-3.0 if seed % 3 == 0 else 1.0)  # scale/sign free
    R_est, t_est, mask = G.pose_from_essential(E, x0, x1)
    assert np.allclose(R_est, R, atol=1e-9)
    assert np.allclose(t_est, t / np.linalg.norm(t), atol=1e-9)  # sign fixed by cheirality
    assert mask.dtype == bool and mask.shape == (len(x0),)
    assert mask.mean() > 0.9


@pytest.mark.parametrize("seed", range(6))
def test_pose_from_essential_matches_opencv_recover_pose(seed: int) -> None:
    x0, x1, R, t = make_scene(seed)
    E = G.essential_from_pose(R, t)
    n, R_cv, t_cv, m_cv = cv2.recoverPose(E, x0, x1, np.eye(3))
    R_est, t_est, mask = G.pose_from_essential(E, x0, x1)
    assert np.allclose(R_est, R_cv, atol=1e-8)
    assert np.allclose(t_est, t_cv.ravel(), atol=1e-8)
    assert mask.sum() == n
    assert np.array_equal(mask, m_cv.ravel() > 0)


@pytest.mark.parametrize("seed", range(4))
def test_pose_from_opencv_find_essential_noise_free(seed: int) -> None:
    x0, x1, R, t = make_scene(seed, n=120)
    E_cv, m = cv2.findEssentialMat(x0, x1, np.eye(3), cv2.USAC_MAGSAC, 0.999, 1e-4)
    assert m.all()
    R_est, t_est, _ = G.pose_from_essential(E_cv[:3], x0, x1)
    assert G.rotation_error_deg(R_est, R) < 1e-3
    assert G.translation_error_deg(t_est, t) < 1e-3
    # Our E from the GT pose and OpenCV's E agree up to scale and sign.
    E = G.essential_from_pose(R, t)
    E_cv = E_cv[:3] / np.linalg.norm(E_cv[:3]) * np.linalg.norm(E)
    assert min(np.abs(E - E_cv).max(), np.abs(E + E_cv).max()) < 1e-5


def test_mask_restricts_voting_and_output() -> None:
    x0, x1, R, t = make_scene(3)
    mask = np.zeros(len(x0), bool)
    mask[::3] = True
    R_est, t_est, ok = G.pose_from_essential(G.essential_from_pose(R, t), x0, x1, mask=mask)
    assert np.allclose(R_est, R, atol=1e-9)
    assert not ok[~mask].any() and ok[mask].mean() > 0.9


def test_pose_from_essential_raises_when_nothing_passes() -> None:
    x0, x1, R, t = make_scene(4)
    with pytest.raises(DegenerateGeometryError):
        G.pose_from_essential(G.essential_from_pose(R, t), x0, x1, mask=np.zeros(len(x0), bool))


def test_pose_from_non_essential_matrix() -> None:
    # The network's E has no rank-2 projection: decomposition must still find the pose.
    x0, x1, R, t = make_scene(5)
    E = G.essential_from_pose(R, t) + 1e-3 * np.random.default_rng(0).normal(size=(3, 3))
    R_est, t_est, _ = G.pose_from_essential(E, x0, x1)
    assert G.rotation_error_deg(R_est, R) < 0.5
    assert G.translation_error_deg(t_est, t) < 1.0


def test_rotation_error_known_angles() -> None:
    for deg in (0.0, 1e-4, 0.5, 10.0, 90.0, 179.0):
        Rd = cv2.Rodrigues(np.array([0.0, 0.0, np.radians(deg)]))[0]
        R0 = cv2.Rodrigues(np.array([0.3, -0.2, 0.1]))[0]
        assert G.rotation_error_deg(R0 @ Rd, R0) == pytest.approx(deg, abs=1e-7)


def test_translation_error_is_sign_agnostic() -> None:
    a = np.array([1.0, 0.0, 0.0])
    b = np.array([np.cos(np.radians(30)), np.sin(np.radians(30)), 0.0])
    assert G.translation_error_deg(a, b) == pytest.approx(30.0)
    assert G.translation_error_deg(-a, b) == pytest.approx(30.0)  # 150 -> 30
    assert G.translation_error_deg(3 * a, b) == pytest.approx(30.0)
    assert G.translation_error_deg(a, [0, 1.0, 0]) == pytest.approx(90.0)
    assert np.isnan(G.translation_error_deg(a, np.zeros(3)))


def test_pose_error_is_max_of_both() -> None:
    R = cv2.Rodrigues(np.array([0.0, np.radians(3.0), 0.0]))[0]
    t_gt = np.array([1.0, 0, 0])
    t = np.array([np.cos(np.radians(7)), np.sin(np.radians(7)), 0])
    assert G.pose_error_deg(R, t, np.eye(3), t_gt) == pytest.approx(7.0)
    assert G.pose_error_deg(R, t_gt, np.eye(3), t_gt) == pytest.approx(3.0)
    assert np.isnan(G.pose_error_deg(R, t, np.eye(3), np.zeros(3)))


def test_numpy_and_torch_epipolar_distances_agree() -> None:
    x0, x1, R, t = make_scene(6)
    rng = np.random.default_rng(1)
    x1n = x1 + rng.normal(0, 1e-2, x1.shape)
    E = G.essential_from_pose(R, t)
    d_np = G.epipolar_distance(x0, x1n, E)
    d_t = G.symmetric_epipolar_distance(
        torch.from_numpy(x0)[None], torch.from_numpy(x1n)[None], torch.from_numpy(E.reshape(1, 9))
    )[0].numpy()
    assert np.allclose(d_np, d_t, rtol=1e-9, atol=1e-15)
    assert np.allclose(G.epipolar_distance(x0, x1, E), 0, atol=1e-20)
    # Sampson <= symmetric distance (the symmetric one sums both one-sided terms).
    assert (G.sampson_distance(x0, x1n, E) <= d_np + 1e-18).all()


def test_import_vsmatch_does_not_import_torch() -> None:
    # The ONNX backend and the classic methods must run without torch.
    import subprocess
    import sys

    code = ("import sys, numpy as np, vsmatch, vsmatch.cli, vsmatch.geometry as g; "
            "R, t, m = g.pose_from_essential(g.essential_from_pose(np.eye(3), [1.0, 0, 0]), "
            "np.array([[0.1, 0.0], [0.0, 0.1], [-0.1, 0.05]]), "
            "np.array([[0.35, 0.0], [0.25, 0.1], [0.15, 0.05]])); "
            "assert 'torch' not in sys.modules, 'torch was imported'")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
