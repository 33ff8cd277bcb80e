"""The synthetic generator: several planes, exact ground truth, real SIFT, documented keys."""
from __future__ import annotations

import numpy as np
import pytest

from vsmatch.camera import Camera, denormalize_points, normalize_points
from vsmatch.training.build import build_synth, synth_one
from vsmatch.training.cache import PairCache, epipolar_distance_np
from vsmatch.training.synth import (HARD_KINDS, _look_at, hard_scene, object_scene, random_scene, render,
                                synth_pair, true_correspondences)


@pytest.fixture(scope="module")
def synth():
    rng = np.random.default_rng(6)
    r = None
    while r is None:
        r = synth_pair(rng, 0)
    return r


def test_scene_has_several_planes_at_different_depths():
    rng = np.random.default_rng(0)
    for _ in range(5):
        sc = random_scene(rng)
        assert len(sc.planes) >= 3
        depths = [float(p.centre[2]) for p in sc.planes]
        assert max(depths) - min(depths) > 1.0
        R, t = sc.relative_pose()
        assert np.allclose(R @ R.T, np.eye(3)) and np.linalg.norm(t) > 1e-3


def test_true_correspondences_have_zero_epipolar_distance_random_ones_not(synth):
    rec, scene, (d0, d1) = synth
    p0, p1 = true_correspondences(scene, d0, d1, 3000, np.random.default_rng(1))
    assert len(p0) > 300  # the two views overlap
    c0, c1 = Camera(scene.K0, None), Camera(scene.K1, None)
    xs = np.c_[normalize_points(p0, c0), normalize_points(p1, c1)]
    y_true = epipolar_distance_np(xs, rec.E)
    assert y_true.max() < 1e-4 and np.median(y_true) < 1e-20
    shuffled = xs.copy()
    shuffled[:, 2:] = shuffled[np.random.default_rng(2).permutation(len(xs)), 2:]
    assert (epipolar_distance_np(shuffled, rec.E) < 1e-4).mean() < 0.2
    # Depth is not a single plane: the eight-point system is not degenerate.
    z = d0[np.isfinite(d0)]
    assert np.percentile(z, 90) / np.percentile(z, 10) > 1.3


def test_sift_inliers_agree_with_the_rendered_geometry(synth):
    """Labelled inliers among the real SIFT NN matches land where the depth map sends them."""
    rec, scene, (d0, d1) = synth
    assert rec.xs.shape[1] == 4 and 200 <= len(rec.xs) <= 2000
    assert rec.ys.shape == (len(rec.xs),) and rec.virt.shape == (400, 4)
    assert rec.img0.shape == (3, 120, 160) and rec.img0.dtype == np.uint8
    inl = rec.ys < 1e-4
    assert inl.sum() >= 20 and inl.mean() < 0.9  # NN matches include outliers, as real data
    def transfer_error(sel: np.ndarray) -> np.ndarray:
        k0 = denormalize_points(rec.xs[sel, :2].astype(np.float64), Camera(scene.K0, None))
        k1 = denormalize_points(rec.xs[sel, 2:].astype(np.float64), Camera(scene.K1, None))
        ix = np.clip(np.rint(k0).astype(int), 0, [scene.size[0] - 1, scene.size[1] - 1])
        z = d0[ix[:, 1], ix[:, 0]]
        X = np.c_[k0, np.ones(len(k0))] @ np.linalg.inv(scene.K0).T * z[:, None]
        X1 = (X - scene.C1) @ scene.R1.T
        proj = (X1 / X1[:, 2:]) @ scene.K1.T
        return np.linalg.norm(proj[:, :2] - k1, axis=1)

    # The epipolar label also admits wrong matches that happen to lie near their epipolar line
    # (as the official labels do), but most labelled inliers are true matches...
    e_in = transfer_error(inl)
    assert (e_in < 3).sum() >= 50 and (e_in < 3).mean() > 0.6
    # ...and no true match is labelled an outlier.
    assert (transfer_error(~inl) < 1).sum() <= 0.01 * (e_in < 3).sum()


def test_render_is_exact_without_photometric_changes():
    rng = np.random.default_rng(3)
    sc = random_scene(rng)
    a, d = render(sc, 0, np.random.default_rng(4), photometric=False)
    b, _ = render(sc, 0, np.random.default_rng(5), photometric=False)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (480, 640, 3) and a.dtype == np.uint8 and np.isfinite(d).all()


def test_build_synth_is_deterministic_and_documented(tmp_path):
    p, n = build_synth(tmp_path / "s.h5", 2, seed=7)
    c = PairCache.open(p)
    assert n == 2 and len(c) == 2 and "seed=7" in c.source
    again = synth_one(7, 1)
    np.testing.assert_array_equal(c[1]["xs"], again.xs)
    np.testing.assert_array_equal(c[1]["ys"], again.ys)
    assert c[0]["name0"] == "synth000000_0"


def _image_down(R: np.ndarray) -> np.ndarray:
    """World "down" (+y) in a camera's image plane (x, y), unit length."""
    d = (R @ np.array([0.0, 1.0, 0.0]))[:2]
    return d / np.linalg.norm(d)


def test_cameras_are_upright_unless_rolled_on_purpose():
    # A camera at the origin looking along +z with world up = -y is the identity (OpenCV axes).
    np.testing.assert_allclose(_look_at(np.zeros(3), np.array([0, 0, 5.0]), np.array([0, -1.0, 0]), 0.0),
                               np.eye(3), atol=1e-12)
    # Every scene but the deliberate "roll" kind shows the world's down as down in both images
    # (the old _look_at turned most second cameras upside down).
    rng = np.random.default_rng(11)
    scenes = [random_scene(rng) for _ in range(6)] + [object_scene(rng) for _ in range(4)]
    scenes += [hard_scene(rng, k) for k in HARD_KINDS if k != "roll" for _ in range(3)]
    for sc in scenes:
        for R in (sc.R0, sc.R1):
            assert _image_down(R)[1] > 0.8  # within ~37 degrees of the image's y axis
    rolled = [hard_scene(rng, "roll") for _ in range(6)]
    assert all(_image_down(sc.R1)[1] < np.cos(np.deg2rad(25)) for sc in rolled)


def test_object_style_is_a_turntable_with_few_correct_matches():
    rng = np.random.default_rng(12)
    sc = object_scene(rng)
    assert len(sc.planes) >= 2 * 6 + 2  # two or more boxes, the turntable and the backdrop
    assert abs(sc.C0[1] - sc.C1[1]) < 1e-9  # both cameras at the same height
    r0, r1 = np.linalg.norm(sc.C0[[0, 2]]), np.linalg.norm(sc.C1[[0, 2]])
    assert abs(r0 - r1) < 1e-9  # ... and distance from the turntable's axis
    turn = np.degrees(np.arccos(np.clip(sc.C0[[0, 2]] @ sc.C1[[0, 2]] / (r0 * r1), -1, 1)))
    assert 8 - 1e-6 <= turn <= 45 + 1e-6
    rec = synth_one(3, 0, style="object")
    assert rec.name0 == "synth_object000000_0"
    inliers = (rec.ys < 1e-4).mean()
    assert 0.005 < inliers < 0.5  # the dark backdrop's noise keypoints match wrongly
