"""Match drawings: inliers coloured by confidence, outliers only on request, a legend."""
from __future__ import annotations

import numpy as np

from vsmatch.viz import RED, confidence_colours, draw_matches, legend


def _scene(m=60):
    rng = np.random.default_rng(0)
    img = np.full((240, 320, 3), 128, np.uint8)
    k0 = rng.uniform(20, 300, (m, 2)).astype(np.float32)
    k1 = k0 + 5
    matches = np.stack([np.arange(m), np.arange(m)], 1)
    inl = np.arange(m) < m // 2
    return img, k0, k1, matches, inl


def _has(canvas, rgb, tol=30):
    return bool((np.abs(canvas.astype(int) - np.array(rgb)).max(-1) < tol).any())


def test_confidence_colours_run_from_blue_to_red():
    c = confidence_colours(np.array([0.0, 1.0, np.nan]))
    assert c[0, 2] > 100 and c[0, 0] < 50  # blue
    assert c[1, 0] > 100 and c[1, 2] < 50  # red
    assert np.array_equal(c[2], c[0])  # unknown -> lowest


def test_outliers_only_on_request_and_inliers_by_confidence():
    img, k0, k1, m, inl = _scene()
    plain = draw_matches(img, img, k0, k1, m, inl, scores=np.zeros(len(m)))
    with_out = draw_matches(img, img, k0, k1, m, inl, scores=np.zeros(len(m)), show_outliers=True)
    faint_red = tuple(int(0.35 * r + 0.65 * 128) for r in RED)
    assert not _has(plain, faint_red, 12) and _has(with_out, faint_red, 12)
    blue = draw_matches(img, img, k0, k1, m, inl, scores=np.zeros(len(m)))
    red = draw_matches(img, img, k0, k1, m, inl, scores=np.ones(len(m)))
    body = slice(0, 200)  # above the colour bar
    assert _has(blue[body], confidence_colours(np.array([0.0]))[0]) and not _has(blue[body], confidence_colours(np.array([1.0]))[0])
    assert _has(red[body], confidence_colours(np.array([1.0]))[0])


def test_legend_says_method_inliers_and_errors():
    text = legend("vsformer+poselib", 449, 2000, {"rotation_error_deg": 0.033, "translation_error_deg": 0.188}, shown=150)
    assert text.splitlines() == ["vsformer+poselib: 449 inliers / 2000 matches (150 drawn)",
                                 "rotation error 0.03 deg, translation error 0.19 deg"]
    assert legend("magsac", 10, 20) == "magsac: 10 inliers / 20 matches"
