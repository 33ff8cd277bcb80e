"""Pose-estimation metrics and the evaluation runner behind ``vsmatch eval``.

Metrics (reference §6, without the official code's mistakes):

- pose error of a pair = max(rotation angle error, translation-direction angle error), the
  translation error sign-agnostic (min(e, 180 - e)); a pair whose estimation fails has error
  +inf and stays in every denominator (never dropped).
- AUC@t: SuperGlue's ``pose_auc``: errors sorted, recall curve starting at (0, 0), trapezoid
  area up to t, divided by t.
- mAP@t: OANet's ``dump_res``: accuracy acc@s = fraction of pairs with error < s for
  s = 5, 10, 15, 20 (the 5-degree histogram, cumulated), and mAPt = mean of acc@5 … acc@t.
- inlier precision / recall / F per pair, against the ground-truth symmetric epipolar distance
  (squared, normalised coordinates, < 1e-4), averaged over pairs. Unlike the official code a pair
  with no predicted inlier has precision 0 (not NaN, which made the official mean NaN).

The official evaluation inverted the cheirality mask (it let all but the best 10 % vote) and its
"with RANSAC" path raised TypeError (reference §6.2-6.3). Here every method is run by
``pipeline.estimate_from_matches``, the code path users run, and R, t come from its PoseResult.
"""
from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np

AUC_THRESHOLDS: tuple[int, ...] = (5, 10, 20)
MAP_THRESHOLDS: tuple[int, ...] = (5, 10, 15, 20)
# Ground-truth inlier threshold on the squared symmetric epipolar distance (normalised coords),
# the threshold the official training labels and precision/recall use (reference §6.1).
GT_EPI_THRESHOLD = 1e-4


def _as_errors(errors: Iterable[float | None]) -> np.ndarray:
    """Errors as float64 with failures (None, NaN) mapped to +inf: a failure is never dropped."""
    arr = np.array([np.inf if e is None else float(e) for e in errors], dtype=np.float64)
    arr[np.isnan(arr)] = np.inf
    if np.any(arr < 0):
        raise ValueError("pose errors must be non-negative angles in degrees")
    return arr


def pose_errors(err_R: Iterable[float | None], err_t: Iterable[float | None]) -> np.ndarray:
    """Per-pair pose error = max(err_R, err_t), failures +inf."""
    r, t = _as_errors(err_R), _as_errors(err_t)
    if r.shape != t.shape:
        raise ValueError("err_R and err_t must have the same length")
    return np.maximum(r, t)


def pose_auc(errors: Iterable[float | None], thresholds: Sequence[float] = AUC_THRESHOLDS) -> list[float]:
    """SuperGlue's pose AUC: area under recall(error) from 0 to t, divided by t; fractions.

    The recall curve jumps by 1/N at each sorted error and starts at (0, 0); the area is taken
    with the trapezoid rule up to t, where the curve is held at its last value below t.
    """
    errs = np.sort(_as_errors(errors))
    n = len(errs)
    if n == 0:
        return [0.0 for _ in thresholds]
    recall = np.arange(1, n + 1, dtype=np.float64) / n
    errs = np.r_[0.0, errs]
    recall = np.r_[0.0, recall]
    aucs = []
    for t in thresholds:
        last = int(np.searchsorted(errs, t))  # first index with errs >= t
        r = np.r_[recall[:last], recall[last - 1]]
        e = np.r_[errs[:last], t]
        aucs.append(float(np.trapezoid(r, x=e) / t))
    return aucs


def accuracy_at(errors: Iterable[float | None], threshold: float) -> float:
    """Fraction of all pairs whose error is below ``threshold`` (failures count as misses)."""
    errs = _as_errors(errors)
    return float(np.mean(errs < threshold)) if len(errs) else 0.0


def pose_map(errors: Iterable[float | None], thresholds: Sequence[float] = MAP_THRESHOLDS) -> list[float]:
    """OANet's mAP: entry i is mean(acc@thresholds[0..i]); for (5,10,15,20): mAP5 … mAP20.

    OANet histograms the errors into 5-degree bins and cumulates; with bin edges at the
    thresholds that is exactly the fraction of pairs with error < threshold.
    """
    errs = _as_errors(errors)
    accs = [accuracy_at(errs, t) for t in thresholds]
    return [float(np.mean(accs[: i + 1])) for i in range(len(accs))]


def precision_recall_f1(predicted: np.ndarray, gt: np.ndarray) -> tuple[float, float, float]:
    """Inlier precision, recall and F of one pair (boolean masks over the same matches).

    P = TP / #predicted (0 when nothing is predicted: no NaN), R = TP / #GT (0 when the pair has
    no GT inlier, as the official 1e-15 epsilon gives), F = 2PR / (P + R) (0 when both are 0).
    """
    predicted = np.asarray(predicted, dtype=bool)
    gt = np.asarray(gt, dtype=bool)
    if predicted.shape != gt.shape:
        raise ValueError(f"mask shapes differ: {predicted.shape} vs {gt.shape}")
    tp = int(np.count_nonzero(predicted & gt))
    n_pred, n_gt = int(np.count_nonzero(predicted)), int(np.count_nonzero(gt))
    p = tp / n_pred if n_pred else 0.0
    r = tp / n_gt if n_gt else 0.0
    f = 2 * p * r / (p + r) if (p + r) > 0 else 0.0
    return p, r, f


def median_or_inf(values: Iterable[float | None]) -> float:
    """Median with failures as +inf (so more than half failures gives +inf, honestly)."""
    arr = _as_errors(values)
    return float(np.median(arr)) if len(arr) else math.inf
