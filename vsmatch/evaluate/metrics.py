"""Pose-estimation metrics (reference §6, without the official code's mistakes):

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

``summarize_method`` turns the per-pair records of one method into its table row.
"""
from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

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


def paired_auc_difference(
    a: dict[str, Sequence[float | None]],
    b: dict[str, Sequence[float | None]] | Sequence[dict[str, Sequence[float | None]]],
    threshold: float = 5.0,
    resamples: int = 2000,
    seed: int = 0,
) -> dict[str, float]:
    """How sure is "B beats A"? The mean over sources of AUC@threshold(B) - AUC@threshold(A)
    and its 95 % paired bootstrap interval.

    a, b: {source: per-pair errors}, the same pairs in the same order for both (failures None
    or inf). b may also be a list of such dicts, several runs of B (training seeds): then B's
    AUC is the mean over the runs, so the interval covers both the pairs and those runs' spread
    of weights (not the spread of seeds never run). Each resample draws every source's pairs
    with replacement, the same draw for A and every B, so what they have in common (a pair that
    is hard for all) cancels. Returns {"diff", "lo", "hi", "wins", "losses", "runs"} (fractions;
    wins / losses: pairs where B's error is lower / higher than A's, counted over every run).
    """
    runs = [b] if isinstance(b, dict) else list(b)
    if not runs:
        raise ValueError("no run of B")
    for r in runs:
        if a.keys() != r.keys():
            raise ValueError(f"different sources: {sorted(a)} vs {sorted(r)}")
    ea = {k: _as_errors(v) for k, v in a.items()}
    ebs = [{k: _as_errors(v) for k, v in r.items()} for r in runs]
    for k, e in ea.items():
        for eb in ebs:
            if len(e) != len(eb[k]) or not len(e):
                raise ValueError(f"source {k}: {len(e)} vs {len(eb[k])} pairs (need the same, > 0)")

    def auc(e: np.ndarray) -> float:
        return pose_auc(e, (threshold,))[0]

    def diff(idx: dict[str, np.ndarray]) -> float:
        return float(np.mean([np.mean([auc(eb[k][i]) for eb in ebs]) - auc(ea[k][i]) for k, i in idx.items()]))

    rng = np.random.default_rng(seed)
    boots = [diff({k: rng.integers(0, len(v), len(v)) for k, v in ea.items()}) for _ in range(resamples)]
    lo, hi = np.quantile(boots, [0.025, 0.975])
    both = [(x, y) for eb in ebs for k in ea for x, y in zip(ea[k], eb[k])]
    return {"diff": diff({k: np.arange(len(v)) for k, v in ea.items()}), "lo": float(lo), "hi": float(hi),
            "wins": int(sum(y < x for x, y in both)), "losses": int(sum(y > x for x, y in both)),
            "runs": len(ebs)}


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


def none_if_inf(x: float | None) -> float | None:
    """JSON has no infinity: failures are written as null (and read back as inf)."""
    if x is None or not math.isfinite(x):
        return None
    return float(x)


def median_or_inf(values: Iterable[float | None]) -> float:
    """Median with failures as +inf (so more than half failures gives +inf, honestly)."""
    arr = _as_errors(values)
    return float(np.median(arr)) if len(arr) else math.inf


def summarize_method(records: Sequence[dict[str, Any]], method: str) -> dict[str, Any]:
    """The table row of one method from the per-pair records (also used after loading a JSON)."""
    rows = [r["methods"][method] for r in records]
    err_R = [row["err_R"] for row in rows]
    err_t = [row["err_t"] for row in rows]
    errs = pose_errors(err_R, err_t)
    aucs = pose_auc(errs, AUC_THRESHOLDS)
    maps = pose_map(errs, MAP_THRESHOLDS)
    times = [row["time"] for row in rows if row["time"] is not None]
    n = len(rows)
    focal = {}
    if any("focal0" in row for row in rows):
        # Both images of every pair; a pair that failed before a focal was chosen counts as +inf.
        ferr = [row.get(f"focal_err{i}_pct") for row in rows for i in (0, 1)]
        focal = {
            "median_focal_err_pct": median_or_inf(ferr),
            "focal_within_3pct": float(np.mean(_as_errors(ferr) < 3.0)) if ferr else 0.0,
            "focal_fallbacks": sum(1 for row in rows
                                   if "prior" in (row.get("K0_source"), row.get("K1_source"))),
        }
    return {
        **focal,
        "auc5": aucs[0],
        "auc10": aucs[1],
        "auc20": aucs[2],
        "map5": maps[0],
        "map10": maps[1],
        "map15": maps[2],
        "map20": maps[3],
        "median_err_R": median_or_inf(err_R),
        "median_err_t": median_or_inf(err_t),
        "median_err_pose": float(np.median(errs)) if n else math.inf,
        "failures": int(np.count_nonzero(~np.isfinite(errs))),
        "precision": float(np.mean([row["precision"] for row in rows])) if n else 0.0,
        "recall": float(np.mean([row["recall"] for row in rows])) if n else 0.0,
        "f1": float(np.mean([row["f1"] for row in rows])) if n else 0.0,
        "mean_inliers": float(np.mean([row["num_inliers"] for row in rows])) if n else 0.0,
        "time_per_pair": float(np.median(times)) if times else None,
        "num_pairs": n,
    }
