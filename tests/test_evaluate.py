"""Metric functions on hand-made error lists whose AUC and mAP are known."""
from __future__ import annotations

import math

import numpy as np
import pytest

from vsmatch.evaluate import (
    accuracy_at,
    median_or_inf,
    pose_auc,
    pose_errors,
    pose_map,
    precision_recall_f1,
)

# 4 pairs, one failure. Recall curve (0,0) (1,.25) (3,.5) (7,.75) (inf,1), computed by hand:
#   AUC@5  = [.125 + .75 + .5*2] / 5            = 0.375
#   AUC@10 = [.125 + .75 + 2.5 + .75*3] / 10     = 0.5625
#   AUC@20 = [.125 + .75 + 2.5 + .75*13] / 20    = 0.65625
#   acc@5,10,15,20 = .5, .75, .75, .75 -> mAP5 .5, mAP10 .625, mAP15 2/3, mAP20 .6875
HAND = [1.0, 3.0, 7.0, math.inf]


def test_auc_hand_computed() -> None:
    assert pose_auc(HAND) == pytest.approx([0.375, 0.5625, 0.65625])


def test_map_hand_computed() -> None:
    assert pose_map(HAND) == pytest.approx([0.5, 0.625, 2 / 3, 0.6875])
    assert accuracy_at(HAND, 5) == 0.5


def test_failures_count_never_dropped() -> None:
    # None and NaN are failures: the same as +inf, and they stay in the denominator.
    assert pose_auc([1.0, 3.0, 7.0, None]) == pose_auc(HAND)
    assert pose_map([1.0, 3.0, 7.0, float("nan")]) == pose_map(HAND)
    assert pose_auc([1.0, 3.0, 7.0]) != pose_auc(HAND)  # dropping would change the number
    assert pose_auc([None, None]) == [0.0, 0.0, 0.0]
    assert pose_map([]) == [0.0, 0.0, 0.0, 0.0]


def test_threshold_boundaries() -> None:
    # OANet's bins are [0,5), [5,10): an error of exactly 5 is not within 5 degrees.
    assert accuracy_at([5.0], 5) == 0.0 and accuracy_at([4.999], 5) == 1.0
    assert pose_auc([0.0, 0.0]) == pytest.approx([1.0, 1.0, 1.0])
    assert pose_auc([5.0])[0] == 0.0
    # one pair at 2 degrees: curve (0,0) -> (2,1), then flat: AUC@5 = (1 + 3) / 5
    assert pose_auc([2.0])[0] == pytest.approx(0.8)


def _superglue_pose_auc(errors, thresholds):
    """SuperGlue's utils.pose_auc verbatim (with np.trapezoid), the oracle."""
    sort_idx = np.argsort(errors)
    errors = np.array(errors.copy())[sort_idx]
    recall = (np.arange(len(errors)) + 1) / len(errors)
    errors = np.r_[0.0, errors]
    recall = np.r_[0.0, recall]
    aucs = []
    for t in thresholds:
        last_index = np.searchsorted(errors, t)
        r = np.r_[recall[:last_index], recall[last_index - 1]]
        e = np.r_[errors[:last_index], t]
        aucs.append(np.trapezoid(r, x=e) / t)
    return aucs


def _oanet_map(errors):
    """OANet's dump_res histogram, the oracle (bins of 5 degrees up to 30, cumulated)."""
    hist, _ = np.histogram(errors, np.arange(0, 35, 5))
    acc = np.cumsum(hist / len(errors))
    return [float(np.mean(acc[:k])) for k in (1, 2, 3, 4)]


def test_random_lists_match_the_official_definitions() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        errs = rng.exponential(8.0, size=int(rng.integers(1, 60)))
        errs[rng.random(len(errs)) < 0.2] = np.inf
        assert pose_auc(errs) == pytest.approx(_superglue_pose_auc(errs, [5, 10, 20]))
        assert pose_map(errs) == pytest.approx(_oanet_map(errs))
        # The recall curve is below acc@t everywhere on [0, t], so AUC@t <= acc@t.
        for auc, t in zip(pose_auc(errs), (5, 10, 20)):
            assert 0.0 <= auc <= accuracy_at(errs, t) + 1e-12


def test_pose_errors_is_the_max_and_rejects_bad_input() -> None:
    np.testing.assert_array_equal(pose_errors([1, None, 3], [2, 1, 0.5]), [2, np.inf, 3])
    with pytest.raises(ValueError):
        pose_errors([1], [1, 2])
    with pytest.raises(ValueError):
        pose_auc([-1.0])


def test_precision_recall_f1() -> None:
    pred = np.array([1, 1, 1, 0, 0, 1], bool)
    gt = np.array([1, 0, 1, 1, 0, 0], bool)
    p, r, f = precision_recall_f1(pred, gt)  # TP 2, 4 predicted, 3 GT
    assert (p, r) == pytest.approx((0.5, 2 / 3)) and f == pytest.approx(2 * 0.5 * (2 / 3) / (0.5 + 2 / 3))
    # nothing predicted: 0, not the official NaN
    assert precision_recall_f1(np.zeros(6, bool), gt) == (0.0, 0.0, 0.0)
    assert precision_recall_f1(pred, np.zeros(6, bool)) == (0.0, 0.0, 0.0)
    with pytest.raises(ValueError):
        precision_recall_f1(pred, gt[:3])


def test_median_counts_failures() -> None:
    assert median_or_inf([1.0, None, 3.0]) == 3.0
    assert median_or_inf([1.0, None, None]) == math.inf
