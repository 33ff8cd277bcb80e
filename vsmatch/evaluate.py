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

import json
import math
import re
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vsmatch.pairs import PairInfo, read_distortion_header, read_pairs
from vsmatch.errors import InputError, as_known, one_line
from vsmatch.features import DEFAULT_MAX_SIZE, check_max_size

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


def median_or_inf(values: Iterable[float | None]) -> float:
    """Median with failures as +inf (so more than half failures gives +inf, honestly)."""
    arr = _as_errors(values)
    return float(np.median(arr)) if len(arr) else math.inf


# ============================================================================ the runner
#
# One pass per pair: features of both images (FeatureCache: each image once per process),
# 1-NN matches once, the GT inlier mask once, then every method on the same matches through
# pipeline.estimate_from_matches. Records are plain dicts so they go straight to JSON and
# cross process boundaries unchanged.


# The classic methods on NN matches (RANSAC / MAGSAC / PoseLib), Lowe's ratio 0.8 then MAGSAC,
# and the default method (pipeline.DEFAULT_METHOD), so a bare `vsmatch eval` shows what users run.
DEFAULT_METHODS: tuple[str, ...] = ("ransac", "magsac", "poselib", "ratio+magsac", "vsformer+poselib")
REPORT_VERSION = 1


def parse_methods(text: str) -> list[str]:
    """Comma-separated method names -> list (order kept, duplicates removed); InputError if unknown."""
    names = [m.strip() for m in text.split(",") if m.strip()]
    if not names:
        raise InputError("no method given")
    from vsmatch.pipeline import METHODS  # the names estimate_from_matches accepts

    names = [m.lower() for m in names]
    unknown = [m for m in names if m not in METHODS]
    if unknown:
        raise InputError(f"unknown method(s) {', '.join(unknown)}; known: {', '.join(METHODS)}")
    return list(dict.fromkeys(names))


def needs_network(methods: Iterable[str]) -> bool:
    from vsmatch.pipeline import is_vsformer

    return any(is_vsformer(m) for m in methods)


def select_pairs(
    pairs: list[PairInfo],
    pair_filter: str | None = None,
    every: int = 1,
    max_pairs: int | None = None,
) -> list[PairInfo]:
    """Subset in this order: regex on ``"name0 name1"`` (re.search), every K-th, first N."""
    if every < 1:
        raise InputError(f"--every must be >= 1, got {every}")
    if max_pairs is not None and max_pairs < 1:
        raise InputError(f"--max-pairs must be >= 1, got {max_pairs}")
    if pair_filter:
        try:
            rx = re.compile(pair_filter)
        except re.error as exc:
            raise InputError(f"bad --pair-filter regex {pair_filter!r}: {exc}") from None
        pairs = [p for p in pairs if rx.search(f"{p.name0} {p.name1}")]
    pairs = pairs[::every]
    if max_pairs is not None:
        pairs = pairs[:max_pairs]
    return pairs


@dataclass
class EvalSettings:
    """Everything that decides the numbers; stored in the report so a run can be repeated."""

    methods: list[str]
    weights: str = "default"
    backend: str = "torch"
    device: str = "cpu"
    onnx: str | None = None  # ONNX graph for backend "onnx"
    threshold: float = 1.0
    dist: list[float] | None = None  # OpenCV distortion shared by all images of the folder
    # torch intra-op threads of every process that runs the network. The network's float32
    # reductions (and so its E) change in the last digits with the thread count, so it is
    # fixed here, independent of the number of workers: --workers N then gives exactly the
    # --workers 1 numbers. Classic methods and SIFT do not depend on it.
    threads: int = 1
    cache_dir: str | None = None  # FeatureCache's on-disk cache (None: in memory only)
    max_size: int = DEFAULT_MAX_SIZE  # longer side SIFT runs at (features.detect; 0 = full)
    # Where the estimators' K come from (INTRINSICS_MODES): 'gt' the pairs file's K; 'exif' the
    # image's EXIF, else the focal length estimated from the pair (what `vsmatch pair` does
    # without --K); 'estimated' always from the pair (EXIF ignored). The GT K still labels the
    # inliers and measures the focal error.
    intrinsics: str = "gt"
    precision: str = "auto"  # the network's arithmetic (vsmatch.runtime.precision)


def _none_if_inf(x: float | None) -> float | None:
    """JSON has no infinity: failures are written as null (and read back as inf)."""
    if x is None or not math.isfinite(x):
        return None
    return float(x)


class PairEvaluator:
    """Runs every method on one pair; holds the feature cache and the pruner (one per process)."""

    def __init__(self, root: str | Path, settings: EvalSettings, pruner: Any = None) -> None:
        from vsmatch.features import FeatureCache

        self.root = Path(root)
        self.settings = settings
        self.cache = FeatureCache(settings.cache_dir, max_size=settings.max_size)
        self.dist = None if settings.dist is None else np.asarray(settings.dist, dtype=np.float64)
        self.pruner = pruner  # a ready Pruner (any backend); else built from the settings
        if self.pruner is None and needs_network(settings.methods):
            from vsmatch.pipeline import default_pruner

            # Loaded once per process (default_pruner memoises per configuration).
            self.pruner = default_pruner(backend=settings.backend, weights=settings.weights,
                                         device=settings.device, onnx=settings.onnx,
                                         precision=settings.precision)

    def __call__(self, pair: PairInfo) -> dict[str, Any]:
        from vsmatch.camera import Camera
        from vsmatch.features import match_nn

        # (run_eval has checked that every pair has GT and rot0 = rot1 = 0)
        t0 = time.perf_counter()
        f0 = self.cache.get(self.root / pair.name0)
        f1 = self.cache.get(self.root / pair.name1)
        matches = match_nn(f0.features, f1.features)
        t_front = time.perf_counter() - t0
        cam0 = Camera(pair.K0, self.dist, int(f0.image_size[0]), int(f0.image_size[1]))
        cam1 = Camera(pair.K1, self.dist, int(f1.image_size[0]), int(f1.image_size[1]))
        self._guesses = None
        if self.settings.intrinsics != "gt":
            from vsmatch.camera.exif import guess_camera

            use_exif = self.settings.intrinsics == "exif"
            self._guesses = (guess_camera(self.root / pair.name0, f0.image_size, use_exif),
                             guess_camera(self.root / pair.name1, f1.image_size, use_exif))
        kpts0, kpts1 = f0.features.keypoints, f1.features.keypoints
        gt_mask = gt_inlier_mask(kpts0, kpts1, matches.matches, cam0, cam1, pair.R, pair.t)
        record: dict[str, Any] = {
            "name0": pair.name0,
            "name1": pair.name1,
            "num_matches": int(len(matches.matches)),
            "gt_inliers": int(np.count_nonzero(gt_mask)),
            "time_frontend": t_front,
            "failure": None,
            "methods": {},
        }
        for method in self.settings.methods:
            record["methods"][method] = self._run_method(
                method, kpts0, kpts1, matches, cam0, cam1, f0.model_image, f1.model_image, pair, gt_mask
            )
        return record

    def _run_method(self, method, kpts0, kpts1, matches, cam0, cam1, img0, img1, pair, gt_mask) -> dict[str, Any]:
        from vsmatch.geometry import rotation_error_deg, translation_error_deg
        from vsmatch.pipeline import estimate_from_matches, estimate_with_guesses

        out: dict[str, Any] = {"err_R": None, "err_t": None, "num_inliers": 0, "time": None,
                               "precision": 0.0, "recall": 0.0, "f1": 0.0, "failure": None}
        t0 = time.perf_counter()
        try:
            kw = dict(pruner=self.pruner if needs_network([method]) else None,
                      threshold=self.settings.threshold)
            if self._guesses is None:
                res = estimate_from_matches(kpts0, kpts1, matches, cam0, cam1, img0, img1,
                                            method, **kw)
            else:
                res = estimate_with_guesses(kpts0, kpts1, matches, *self._guesses, img0, img1,
                                            method, **kw)
                out.update(focal_record(res, cam0, cam1))
        except Exception as exc:  # noqa: BLE001 - as_known decides; bugs are re-raised
            known = as_known(exc)
            if known is None:
                raise
            # An expected failure (too few matches, degenerate geometry): infinite error.
            out["time"] = time.perf_counter() - t0
            out["failure"] = one_line(known)
            return out
        out["time"] = time.perf_counter() - t0
        inliers = np.asarray(res.inliers, dtype=bool)
        if inliers.shape != gt_mask.shape:
            # The contract is one flag per input match; anything else is a pipeline bug.
            raise RuntimeError(f"{method}: inlier mask has shape {inliers.shape}, expected {gt_mask.shape}")
        out["num_inliers"] = int(np.count_nonzero(inliers))
        out["precision"], out["recall"], out["f1"] = precision_recall_f1(inliers, gt_mask)
        if res.R is None or res.t is None:
            out["failure"] = "no pose"
            return out
        out["err_R"] = float(rotation_error_deg(np.asarray(res.R), pair.R))
        out["err_t"] = float(translation_error_deg(np.asarray(res.t).reshape(3), pair.t))
        return out


INTRINSICS_MODES = ("gt", "exif", "estimated")


def focal_record(res, cam0, cam1) -> dict[str, Any]:
    """Per-pair focal lengths used (mean of fx, fy), their relative error against the GT in
    percent, where they came from, and the estimation's warnings."""
    rec: dict[str, Any] = {"warnings": list(res.warnings)}
    for i, (K, src, gt) in enumerate(((res.K0, res.K0_source, cam0), (res.K1, res.K1_source, cam1))):
        f = 0.5 * (float(K[0, 0]) + float(K[1, 1]))
        rec[f"focal{i}"] = f
        rec[f"focal_err{i}_pct"] = 100.0 * abs(f - gt.mean_focal) / gt.mean_focal
        rec[f"K{i}_source"] = src
    return rec


def gt_inlier_mask(
    kpts0: np.ndarray, kpts1: np.ndarray, matches: np.ndarray, cam0, cam1, R: np.ndarray, t: np.ndarray
) -> np.ndarray:
    """Matches whose squared symmetric epipolar distance under the GT E is < 1e-4 (normalised).

    Points are normalised (and undistorted when the cameras have distortion) by camera.py, the
    same function the estimators see, so the label and the prediction use one geometry.
    """
    from vsmatch.camera import normalize_points
    from vsmatch.geometry import epipolar_distance, essential_from_pose

    matches = np.asarray(matches, dtype=np.int64).reshape(-1, 2)
    if len(matches) == 0:
        return np.zeros(0, dtype=bool)
    x0 = normalize_points(np.asarray(kpts0, np.float64)[matches[:, 0]], cam0)
    x1 = normalize_points(np.asarray(kpts1, np.float64)[matches[:, 1]], cam1)
    E = essential_from_pose(np.asarray(R, np.float64), np.asarray(t, np.float64))
    d = epipolar_distance(x0, x1, E)
    return d < GT_EPI_THRESHOLD


def _failed_record(pair: PairInfo, methods: Sequence[str], reason: str) -> dict[str, Any]:
    """A pair whose front end failed (unreadable image, ...): every method fails, none dropped."""
    return {
        "name0": pair.name0,
        "name1": pair.name1,
        "num_matches": 0,
        "gt_inliers": 0,
        "time_frontend": None,
        "failure": reason,
        "methods": {
            m: {"err_R": None, "err_t": None, "num_inliers": 0, "time": None,
                "precision": 0.0, "recall": 0.0, "f1": 0.0, "failure": reason}
            for m in methods
        },
    }


def evaluate_pair(evaluator: PairEvaluator, pair: PairInfo) -> dict[str, Any]:
    """One pair's record; a VsmatchError in the front end becomes a recorded failure."""
    try:
        return evaluator(pair)
    except Exception as exc:  # noqa: BLE001 - as_known decides; bugs are re-raised
        known = as_known(exc)
        if known is None:
            raise
        return _failed_record(pair, evaluator.settings.methods, one_line(known))


# ---------------------------------------------------------------------------- summaries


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


def _validate_pairs(pairs: Sequence[PairInfo]) -> None:
    """Errors that make the whole run meaningless are raised before any work starts."""
    if not pairs:
        raise InputError("no pairs to evaluate (empty file or the selection removed every pair)")
    for p in pairs:
        if not p.has_gt:
            raise InputError(f"pair {p.name0} {p.name1} has no ground truth (K, T_0to1): cannot evaluate")
        if p.rot0 or p.rot1:
            # SuperGlue's rot turns image and K by 90-degree steps; none of our data uses it,
            # and silently ignoring it would give wrong errors.
            raise InputError(f"pair {p.name0} {p.name1}: rotated pairs (rot != 0) are not supported")


# ---------------------------------------------------------------------------- processes

_WORKER: PairEvaluator | None = None


def _worker_init(root: str, settings: EvalSettings) -> None:
    # Each worker builds its own cache and loads the model once (WorkerPool has already split
    # OpenCV's threads between the workers; torch gets the fixed settings.threads).
    global _WORKER
    if needs_network(settings.methods):
        import torch

        torch.set_num_threads(settings.threads)
    _WORKER = PairEvaluator(root, settings)


def _worker_run(item: tuple[int, PairInfo]) -> tuple[int, dict[str, Any]]:
    idx, pair = item
    assert _WORKER is not None, "worker not initialised"
    return idx, evaluate_pair(_WORKER, pair)


def run_eval(
    pairs: Sequence[PairInfo],
    root: str | Path,
    settings: EvalSettings,
    workers: int = 1,
    progress: bool = True,
    console=None,
    pruner: Any = None,
) -> list[dict[str, Any]]:
    """Per-pair records in the order of ``pairs``.

    ``workers > 1`` runs pairs in separate (spawned) processes, consecutive pairs in chunks so
    each worker's image cache is reused; every estimator is deterministic for a given input, so
    the records equal the single-process ones (times aside). ``pruner``: a ready Pruner object
    for the vsformer methods, single process only (it is not sent to workers).
    """
    _validate_pairs(pairs)
    if workers < 1:
        raise InputError(f"--workers must be >= 1, got {workers}")
    if settings.threads < 1:
        raise InputError(f"--threads must be >= 1, got {settings.threads}")
    if pruner is not None and workers > 1:
        raise InputError("a pruner object can only be used with workers=1")
    workers = min(workers, len(pairs))
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    bar = Progress(
        TextColumn("[bold]eval[/]"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
        TextColumn("eta"), TimeRemainingColumn(), console=console, disable=not progress, transient=False,
    )
    records: list[dict[str, Any] | None] = [None] * len(pairs)
    with bar:
        task = bar.add_task("eval", total=len(pairs))
        if workers == 1:
            from vsmatch.threads import fixed_torch_threads

            if needs_network(settings.methods):
                import torch  # noqa: F401 - imported now, so its threads are set below
            with fixed_torch_threads(settings.threads):
                evaluator = PairEvaluator(root, settings, pruner=pruner)
                for i, pair in enumerate(pairs):
                    records[i] = evaluate_pair(evaluator, pair)
                    bar.advance(task)
        else:
            # The shared worker machinery (spawned processes, threads split, an initializer
            # that fails -- e.g. missing weights -- raised here instead of respawning forever).
            from vsmatch.parallel import WorkerPool

            # Chunks of consecutive pairs share images; small enough to keep the bar moving.
            chunk = max(1, min(8, len(pairs) // (workers * 4)))
            with WorkerPool(workers, _worker_init, (str(root), settings)) as pool:
                for idx, rec in pool.imap_unordered(_worker_run, list(enumerate(pairs)), chunksize=chunk):
                    records[idx] = rec
                    bar.advance(task)
    return [r for r in records if r is not None]


# ---------------------------------------------------------------------------- report


def build_report(
    records: Sequence[dict[str, Any]], settings: EvalSettings, meta: dict[str, Any] | None = None
) -> dict[str, Any]:
    """The JSON document: settings, one summary per method, the per-pair records."""
    front = [r["time_frontend"] for r in records if r.get("time_frontend") is not None]
    return {
        "version": REPORT_VERSION,
        **(meta or {}),
        "settings": {
            "methods": list(settings.methods),
            "weights": settings.weights if needs_network(settings.methods) else None,
            "backend": settings.backend if needs_network(settings.methods) else None,
            "onnx": settings.onnx if needs_network(settings.methods) else None,
            "threads": settings.threads if needs_network(settings.methods) else None,
            "precision": settings.precision if needs_network(settings.methods) else None,
            "threshold_px": settings.threshold,
            "dist": settings.dist,
            "gt_epi_threshold": GT_EPI_THRESHOLD,
            "intrinsics": settings.intrinsics,
        },
        "num_pairs": len(records),
        "frontend_time_per_pair": float(np.median(front)) if front else None,
        "methods": {m: summarize_method(records, m) for m in settings.methods},
        "pairs": list(records),
    }


def _jsonable(obj: Any) -> Any:
    """Floats that are inf/NaN become null (strict JSON); numpy scalars become Python ones."""
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return _none_if_inf(float(obj))
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    return obj


def write_report(report: dict[str, Any], path: str | Path) -> None:
    """Write strict JSON atomically (the project's temp-file-and-rename writer)."""
    from vsmatch.files import write_bytes_atomic

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(_jsonable(report), indent=1, allow_nan=False)
    write_bytes_atomic(path, (text + "\n").encode("utf-8"))


_INF_IF_NULL = ("median_err_R", "median_err_t", "median_err_pose")
# (median_focal_err_pct is only present with --intrinsics exif/estimated)


def load_report(path: str | Path) -> dict[str, Any]:
    """Read a report back; null summary medians become inf (per-pair errors stay None = failure)."""
    path = Path(path)
    try:
        report = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"report not found: {path}") from None
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read report {path}: {exc}") from None
    if not isinstance(report, dict) or report.get("version") != REPORT_VERSION:
        raise InputError(f"{path}: not a vsmatch eval report (version {REPORT_VERSION})")
    for summary in report.get("methods", {}).values():
        for key in _INF_IF_NULL:
            if summary.get(key) is None:
                summary[key] = math.inf
        if "median_focal_err_pct" in summary and summary["median_focal_err_pct"] is None:
            summary["median_focal_err_pct"] = math.inf
    return report


def render_table(report: dict[str, Any], title: str | None = None):
    """The rich table: AUC and mAP in percent, errors in degrees, P/R/F in percent, time in s."""
    from rich import box
    from rich.table import Table

    n = report["num_pairs"]
    table = Table(title=title or f"{n} pairs", title_justify="left", box=box.SIMPLE_HEAD)
    # Short headers so the table fits 120 columns; the README explains each one.
    cols = ["method", "AUC@5", "AUC@10", "AUC@20", "mAP5", "mAP10", "mAP20",
            "med eR°", "med et°", "fail", "P", "R", "F", "s/pair"]
    with_focal = any("median_focal_err_pct" in s for s in report["methods"].values())
    if with_focal:
        cols += ["med f err%", "f prior"]
    for c in cols:
        table.add_column(c, justify="left" if c == "method" else "right")

    def pct(x: float) -> str:
        return f"{100 * x:.1f}"

    def deg(x: float | None) -> str:
        return "inf" if x is None or not math.isfinite(x) else f"{x:.2f}"

    for name, s in report["methods"].items():
        table.add_row(
            name, pct(s["auc5"]), pct(s["auc10"]), pct(s["auc20"]),
            pct(s["map5"]), pct(s["map10"]), pct(s["map20"]),
            deg(s["median_err_R"]), deg(s["median_err_t"]), f"{s['failures']}/{s['num_pairs']}",
            pct(s["precision"]), pct(s["recall"]), pct(s["f1"]),
            "-" if s["time_per_pair"] is None else f"{s['time_per_pair']:.3f}",
            *((deg(s.get("median_focal_err_pct")), str(s.get("focal_fallbacks", 0)))
              if with_focal else ()),
        )
    return table


def resolve_distortion(pairs_file: str | Path, root: str | Path, cameras: str | Path | None) -> list[float] | None:
    """Distortion for every image: from ``--cameras`` if given, else the folder's cameras.txt header.

    Our cameras.txt files note a folder-wide OpenCV distortion in a ``#`` header line (fox);
    without it keypoints would be compared with the GT in the distorted image.
    """
    if cameras is not None:
        cam_path = Path(cameras)
        if not cam_path.is_file():
            raise InputError(f"cameras file not found: {cam_path}")
        candidates = [cam_path]
    else:
        candidates = [Path(root) / "cameras.txt", Path(pairs_file).parent / "cameras.txt"]
    for c in candidates:
        if c.is_file():
            d = read_distortion_header(c)
            return None if d is None else [float(v) for v in d]
    return None


def evaluate_file(
    pairs_file: str | Path,
    root: str | Path,
    methods: Sequence[str],
    *,
    weights: str = "default",
    backend: str = "torch",
    device: str = "cpu",
    onnx: str | Path | None = None,
    threshold: float = 1.0,
    cameras: str | Path | None = None,
    pair_filter: str | None = None,
    every: int = 1,
    max_pairs: int | None = None,
    workers: int = 1,
    threads: int = 1,
    cache_dir: str | Path | None = None,
    progress: bool = True,
    console=None,
    max_size: int = DEFAULT_MAX_SIZE,
    intrinsics: str = "gt",
    precision: str = "auto",
) -> dict[str, Any]:
    """Everything ``vsmatch eval`` does except printing: read, select, run, summarise."""
    if intrinsics not in INTRINSICS_MODES:
        raise InputError(f"intrinsics must be one of {', '.join(INTRINSICS_MODES)}, got {intrinsics!r}")
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"--root is not a folder: {root}")
    if not (threshold > 0 and math.isfinite(threshold)):
        raise InputError(f"--threshold must be a positive number of pixels, got {threshold}")
    pairs = select_pairs(read_pairs(pairs_file), pair_filter, every, max_pairs)
    settings = EvalSettings(
        methods=list(methods), weights=str(weights), backend=backend, device=device,
        onnx=None if onnx is None else str(onnx), threshold=threshold, threads=threads,
        max_size=check_max_size(max_size),
        dist=resolve_distortion(pairs_file, root, cameras),
        cache_dir=None if cache_dir is None else str(cache_dir),
        intrinsics=intrinsics, precision=precision,
    )
    records = run_eval(pairs, root, settings, workers=workers, progress=progress, console=console)
    meta = {
        "pairs_file": str(pairs_file),
        "root": str(root),
        "selection": {"pair_filter": pair_filter, "every": every, "max_pairs": max_pairs},
    }
    return build_report(records, settings, meta)
