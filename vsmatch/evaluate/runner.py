"""The evaluation runner behind ``vsmatch eval``: every method on the same matches of each
pair, one process or many, records per pair (metrics: :mod:`vsmatch.evaluate.metrics`).

The official evaluation inverted the cheirality mask (it let all but the best 10 % vote) and its
"with RANSAC" path raised TypeError (reference §6.2-6.3). Here every method is run by
``pipeline.estimate_from_matches``, the code path users run, and R, t come from its PoseResult.
"""
from __future__ import annotations

import math
import re
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vsmatch.camera import Camera, normalize_points
from vsmatch.camera.exif import guess_camera
from vsmatch.errors import InputError, as_known, one_line
from vsmatch.evaluate.calibration import confidence_calibration
from vsmatch.evaluate.metrics import GT_EPI_THRESHOLD, precision_recall_f1, summarize_method
from vsmatch.evaluate.report import REPORT_VERSION
from vsmatch.features import DEFAULT_MAX_SIZE, FeatureCache, check_max_size, match_nn
from vsmatch.geometry import epipolar_distance, essential_from_pose, rotation_error_deg, translation_error_deg
from vsmatch.pairs import PairInfo, read_distortion_header, read_pairs
from vsmatch.parallel import WorkerPool
from vsmatch.pipeline import (METHODS, default_pruner, estimate_from_matches, estimate_with_guesses,
                              is_vsformer)
from vsmatch.threads import fixed_torch_threads

# One pass per pair: features of both images (FeatureCache: each image once per process),
# 1-NN matches once, the GT inlier mask once, then every method on the same matches through
# pipeline.estimate_from_matches. Records are plain dicts so they go straight to JSON and
# cross process boundaries unchanged.


# The classic methods on NN matches (RANSAC / MAGSAC / PoseLib), Lowe's ratio 0.8 then MAGSAC,
# and the default method (pipeline.DEFAULT_METHOD), so a bare `vsmatch eval` shows what users run.
DEFAULT_METHODS: tuple[str, ...] = ("ransac", "magsac", "poselib", "ratio+magsac", "vsformer+poselib")


def parse_methods(text: str) -> list[str]:
    """Comma-separated method names -> list (order kept, duplicates removed); InputError if unknown."""
    names = [m.strip() for m in text.split(",") if m.strip()]
    if not names:
        raise InputError("no method given")

    names = [m.lower() for m in names]
    unknown = [m for m in names if m not in METHODS]
    if unknown:
        raise InputError(f"unknown method(s) {', '.join(unknown)}; known: {', '.join(METHODS)}")
    return list(dict.fromkeys(names))


def needs_network(methods: Iterable[str]) -> bool:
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
    # The network's intra-op threads (torch's or onnxruntime's) in every process that runs it.
    # Its float32 reductions (and so its E) change in the last digits with the thread count,
    # so it is fixed here, independent of the number of workers: --workers N then gives
    # exactly the --workers 1 numbers. Classic methods and SIFT do not depend on it.
    threads: int = 1
    cache_dir: str | None = None  # FeatureCache's on-disk cache (None: in memory only)
    max_size: int = DEFAULT_MAX_SIZE  # longer side SIFT runs at (features.detect; 0 = full)
    # Where the estimators' K come from (INTRINSICS_MODES): 'gt' the pairs file's K; 'exif' the
    # image's EXIF, else the focal length estimated from the pair (what `vsmatch pair` does
    # without --K); 'estimated' always from the pair (EXIF ignored). The GT K still labels the
    # inliers and measures the focal error.
    intrinsics: str = "gt"
    precision: str = "auto"  # the network's arithmetic (vsmatch.runtime.precision)


class PairEvaluator:
    """Runs every method on one pair; holds the feature cache and the pruner (one per process)."""

    def __init__(self, root: str | Path, settings: EvalSettings, pruner: Any = None) -> None:
        self.root = Path(root)
        self.settings = settings
        self.cache = FeatureCache(settings.cache_dir, max_size=settings.max_size)
        self.dist = None if settings.dist is None else np.asarray(settings.dist, dtype=np.float64)
        self.pruner = pruner  # a ready Pruner (any backend); else built from the settings
        if self.pruner is None and needs_network(settings.methods):
            # Loaded once per process (default_pruner memoises per configuration).
            self.pruner = default_pruner(backend=settings.backend, weights=settings.weights,
                                         device=settings.device, onnx=settings.onnx,
                                         precision=settings.precision, threads=settings.threads)

    def __call__(self, pair: PairInfo) -> dict[str, Any]:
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
        # The calibrated verdict and what it came from (the confidence model is fitted on these).
        out["confidence"] = res.confidence
        out["confidence_stats"] = res.confidence_stats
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
    for i, (K, src, gt) in enumerate(((res.K1, res.K1_source, cam0), (res.K2, res.K2_source, cam1))):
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
    # OpenCV's threads between the workers; the network gets the fixed settings.threads:
    # onnxruntime's session is made with them, torch's are set once it is loaded).
    global _WORKER
    _WORKER = PairEvaluator(root, settings)
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(settings.threads)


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
            # The pruner is loaded first (torch only if it runs under torch), then torch's
            # threads are fixed around the pairs (onnxruntime's are the session's).
            evaluator = PairEvaluator(root, settings, pruner=pruner)
            with fixed_torch_threads(settings.threads):
                for i, pair in enumerate(pairs):
                    records[i] = evaluate_pair(evaluator, pair)
                    bar.advance(task)
        else:
            # The shared worker machinery (spawned processes, threads split, an initializer
            # that fails -- e.g. missing weights -- raised here instead of respawning forever).
            # Chunks of consecutive pairs share images; small enough to keep the bar moving.
            chunk = max(1, min(8, len(pairs) // (workers * 4)))
            with WorkerPool(workers, _worker_init, (str(root), settings)) as pool:
                for idx, rec in pool.imap_unordered(_worker_run, list(enumerate(pairs)), chunksize=chunk):
                    records[idx] = rec
                    bar.advance(task)
    return [r for r in records if r is not None]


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
            "max_size": settings.max_size,
        },
        "num_pairs": len(records),
        "frontend_time_per_pair": float(np.median(front)) if front else None,
        "methods": {m: summarize_method(records, m) for m in settings.methods},
        "calibration": {m: confidence_calibration(records, m) for m in settings.methods},
        "pairs": list(records),
    }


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
