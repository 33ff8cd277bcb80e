"""The pipeline: method dispatch, index mapping, errors, and the OpenCV-shaped API."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

import vsmatch
from vsmatch import geometry as G
from vsmatch import pipeline as P
from vsmatch.camera import Camera, make_K, normalize_points
from vsmatch.errors import (
    DegenerateGeometryError,
    IntrinsicsError,
    TooFewMatchesError,
    VsmatchError,
)
from vsmatch.features import Matches, load_image
from vsmatch.runtime import PrunerOutput

K = make_K(600.0, 600.0, 320.0, 240.0)
CAM = Camera(K)
IMG = np.zeros((3, 120, 160), np.float32)


def scene(n_in=250, n_out=350, seed=0, noise=0.3):
    rng = np.random.default_rng(seed)
    X = rng.uniform([-3, -2, 4], [3, 2, 10], (n_in, 3))
    R = cv2.Rodrigues(np.array([0.01, -0.12, 0.02]))[0]
    t = np.array([0.9, -0.1, 0.3])
    z = np.zeros(3)
    p0 = cv2.projectPoints(X, z, z, K, None)[0].reshape(-1, 2) + rng.normal(0, noise, (n_in, 2))
    p1 = cv2.projectPoints(X @ R.T + t, z, z, K, None)[0].reshape(-1, 2) + rng.normal(0, noise, (n_in, 2))
    o0 = rng.uniform([0, 0], [640, 480], (n_out, 2))
    o1 = rng.uniform([0, 0], [640, 480], (n_out, 2))
    order = rng.permutation(n_in + n_out)
    k0 = np.concatenate([p0, o0])[order].astype(np.float32)
    k1 = np.concatenate([p1, o1])[order].astype(np.float32)
    is_in = np.concatenate([np.ones(n_in, bool), np.zeros(n_out, bool)])[order]
    m = Matches.identity(len(k0))
    # Side information that looks like SIFT's: inliers mostly distinctive.
    m.ratios = np.where(is_in, rng.uniform(0.2, 0.75, len(k0)), rng.uniform(0.7, 1.0, len(k0))).astype(np.float32)
    return k0, k1, m, is_in, R, t


class OraclePruner:
    """A test double with the Pruner interface: scores from the true epipolar distance."""

    def __init__(self, R, t, keep=200):
        self.E = G.essential_from_pose(R, t)
        self.keep = keep
        self.calls = []

    def __call__(self, xn, img0, img1) -> PrunerOutput:
        self.calls.append((xn, img0, img1))
        epi = G.epipolar_distance(xn[:, :2].astype(np.float64), xn[:, 2:].astype(np.float64), self.E)
        scores = np.exp(-epi / 1e-5).astype(np.float32)
        kept = np.argsort(-scores, kind="stable")[: self.keep].astype(np.int64)
        return PrunerOutput(scores=scores, E=self.E, kept=kept, epi=epi)


@pytest.mark.parametrize("method", ["magsac", "accurate", "ransac", "poselib", "ratio+magsac"])
def test_classic_methods_recover_pose(method: str) -> None:
    k0, k1, m, is_in, R, t = scene()
    res = P.estimate_from_matches(k0, k1, m, CAM, CAM, method=method)
    tol = 3.0 if method == "ransac" else 1.0
    assert G.rotation_error_deg(res.R, R) < tol and G.translation_error_deg(res.t, t) < tol
    assert res.inliers.shape == (len(k0),) and res.scores.shape == (len(k0),)
    assert res.num_matches == len(k0) and res.num_inliers == res.inliers.sum()
    assert (res.inliers & is_in).sum() / res.inliers.sum() > 0.9
    assert np.linalg.norm(res.t) == pytest.approx(1.0)
    assert {"normalize", "robust", "pose"} <= set(res.timings)


def test_ratio_method_only_marks_ratio_survivors() -> None:
    k0, k1, m, is_in, R, t = scene()
    res = P.estimate_from_matches(k0, k1, m, CAM, CAM, method="ratio+magsac")
    assert not res.inliers[m.ratios >= P.LOWE_RATIO].any()
    assert res.inliers.sum() > 100


def test_vsformer_uses_network_E_and_pixel_threshold() -> None:
    k0, k1, m, is_in, R, t = scene()
    pr = OraclePruner(R, t)
    res = P.estimate_from_matches(k0, k1, m, CAM, CAM, IMG, IMG + 1, method="vsformer",
                                  pruner=pr, threshold=2.0)
    xn, a, b = pr.calls[0]
    assert xn.shape == (len(k0), 4) and xn.dtype == np.float32
    assert np.allclose(xn[:, :2], normalize_points(k0, CAM), atol=1e-6)
    assert a is IMG and b[0, 0, 0] == 1
    out = pr(xn, a, b)
    assert np.array_equal(res.inliers, out.epi < (2.0 / 600.0) ** 2)
    assert np.array_equal(res.E, pr.E) and np.array_equal(res.scores, out.scores)
    assert G.rotation_error_deg(res.R, R) < 1e-6 and G.translation_error_deg(res.t, t) < 1e-6
    assert "prune" in res.timings


@pytest.mark.parametrize("robust_method", ["magsac", "ransac", "poselib"])
def test_vsformer_plus_robust_maps_inliers_back(robust_method: str) -> None:
    k0, k1, m, is_in, R, t = scene(seed=1)
    pr = OraclePruner(R, t, keep=150)
    res = P.estimate_from_matches(k0, k1, m, CAM, CAM, IMG, IMG, method=f"vsformer+{robust_method}",
                                  pruner=pr)
    kept = pr(*pr.calls[0]).kept
    outside = np.ones(len(k0), bool)
    outside[kept] = False
    assert not res.inliers[outside].any()  # only kept matches can be inliers
    assert res.inliers.sum() > 100 and is_in[res.inliers].mean() > 0.95
    tol = 3.0 if robust_method == "ransac" else 1.0
    assert G.rotation_error_deg(res.R, R) < tol and G.translation_error_deg(res.t, t) < tol


def test_vsformer_needs_images() -> None:
    k0, k1, m, _, R, t = scene()
    with pytest.raises(VsmatchError, match="needs both images"):
        P.estimate_from_matches(k0, k1, m, CAM, CAM, method="vsformer", pruner=OraclePruner(R, t))


def test_too_few_matches() -> None:
    k0, k1, m, _, _, _ = scene()
    with pytest.raises(TooFewMatchesError, match="only 7 matches"):
        P.estimate_from_matches(k0, k1, m.subset(np.arange(7)), CAM, CAM)


def test_identical_points_have_no_baseline() -> None:
    k0, _, m, _, _, _ = scene()
    with pytest.raises(DegenerateGeometryError, match="no baseline"):
        P.estimate_from_matches(k0, k0.copy(), m, CAM, CAM)


def test_unknown_method() -> None:
    with pytest.raises(VsmatchError, match="unknown method"):
        P.TwoViewEstimator(method="lmeds")
    assert P.parse_method("vsformer+magsac") == ("vsformer", "magsac")
    assert P.parse_method("ratio+magsac") == ("ratio", "magsac")
    assert P.DEFAULT_METHOD in P.METHODS


# ----------------------------------------------------------------------------- whole flow


@pytest.fixture(scope="module")
def example(example_pair: Path):
    K = np.loadtxt(example_pair / "K.txt")
    T = np.loadtxt(example_pair / "pose_gt.txt")
    return example_pair, K, T


def test_estimate_pose_on_example(example) -> None:
    folder, K, T = example
    res = vsmatch.estimate_pose(folder / "image0.png", folder / "image1.png", K, method="magsac")
    assert G.pose_error_deg(res.R, res.t, T[:3, :3], T[:3, 3]) < 2.0
    assert res.image_size1 == (640, 480)
    assert {"read", "sift", "match", "robust", "pose", "total"} <= set(res.timings)
    # Arrays (RGB) give the same result as paths.
    est = vsmatch.TwoViewEstimator(method="magsac")
    res2 = est.estimate(load_image(folder / "image0.png"), load_image(folder / "image1.png"), K)
    assert np.array_equal(res.matches, res2.matches)
    assert np.allclose(res.R, res2.R)


def test_images_and_cameras_are_numbered_1_and_2(example) -> None:
    """estimate_pose(img1, img2, K1=, K2=) as OpenCV's points1, points2: K1 is image 1's camera
    and comes back as res.K1; K2 defaults to K1."""
    folder, K, _ = example
    K2 = K.copy()
    K2[0, 0] = K2[1, 1] = K[0, 0] * 1.01
    res = vsmatch.estimate_pose(folder / "image0.png", folder / "image1.png", K1=K, K2=K2, method="magsac")
    assert np.array_equal(res.K1, K) and np.array_equal(res.K2, K2)
    assert (res.K1_source, res.K2_source) == ("file", "file")
    same = vsmatch.estimate_pose(folder / "image0.png", folder / "image1.png", K1=K, method="magsac")
    assert np.array_equal(same.K2, K)
    d = same.to_dict()
    assert {"keypoints1", "keypoints2", "K1", "K2", "K1_source", "K2_source", "image_size1", "image_size2"} <= set(d)
    assert not {"keypoints0", "K0", "K0_source", "image_size0"} & set(d)


def test_intrinsics_for_another_image_size(example, tmp_path: Path) -> None:
    folder, K, _ = example
    cams = tmp_path / "cameras.txt"
    cams.write_text("1 PINHOLE 1280 960 525 525 320 240\n")
    with pytest.raises(IntrinsicsError, match="intrinsics of image 1 are for 1280x960"):
        vsmatch.estimate_pose(folder / "image0.png", folder / "image1.png", str(cams))


def test_find_essential_mat_and_recover_pose_api() -> None:
    k0, k1, _, is_in, R, t = scene(seed=2)
    E, mask = vsmatch.findEssentialMat(k0, k1, K, method=vsmatch.MAGSAC, threshold=1.0)
    assert E.shape == (3, 3) and mask.shape == (len(k0), 1) and mask.dtype == np.uint8
    assert set(np.unique(mask)) <= {0, 1}
    n, R_est, t_est, m2 = vsmatch.recoverPose(E, k0, k1, K, mask=mask)
    assert t_est.shape == (3, 1) and m2.shape == (len(k0), 1) and m2.dtype == np.uint8
    assert G.rotation_error_deg(R_est, R) < 1.0 and G.translation_error_deg(t_est.ravel(), t) < 1.0
    # Same answer as OpenCV's own recoverPose on the same E and mask.
    n_cv, R_cv, t_cv, m_cv = cv2.recoverPose(E, k0.astype(np.float64), k1.astype(np.float64), K,
                                             mask=mask.copy())
    assert n == n_cv and np.allclose(R_est, R_cv, atol=1e-6) and np.allclose(t_est, t_cv, atol=1e-6)
    # OpenCV's integer codes are accepted.
    E2, _ = vsmatch.findEssentialMat(k0, k1, K, method=cv2.USAC_MAGSAC)
    assert np.allclose(E, E2)


def test_find_essential_mat_two_cameras() -> None:
    k0, k1, _, _, R, t = scene(seed=3)
    K2 = make_K(600.0, 600.0, 320.0, 240.0)
    E, mask = vsmatch.findEssentialMat(k0, k1, K, cameraMatrix2=K2, method=vsmatch.ACCURATE)
    n, R_est, t_est, _ = vsmatch.recoverPose(E, k0, k1, K, mask=mask, cameraMatrix2=K2)
    assert G.rotation_error_deg(R_est, R) < 1.0 and G.translation_error_deg(t_est.ravel(), t) < 1.0


def test_api_constants() -> None:
    assert vsmatch.VSFORMER == "vsformer" and vsmatch.VSFORMER_RANSAC == "vsformer+ransac"
    for name in ("RANSAC", "MAGSAC", "ACCURATE", "POSELIB", "VSFORMER_MAGSAC", "VSFORMER_POSELIB"):
        assert getattr(vsmatch, name) in P.METHODS
