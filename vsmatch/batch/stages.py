"""Steps 4 and 5 of a batch run, on a worker: the feature stage and the pair stage.

A worker (a local process of ``parallel.WorkerPool`` or a thread of a Dask worker, see
``parallel``) builds one ``BatchWorker`` from the run's ``WorkerConfig`` and keeps it for every
task it runs: its feature cache and its estimator, and so the network, loaded once. ``run_task``
is the one function both executors call:

* ``("image", name)`` -> ``("image", (name, None | (reason, error type), None | ImageInfo))``:
  describe one image into the feature cache (OUT/features, or --cache-dir), so that every pair
  that needs it reads it from there; in a run without intrinsics also its size and EXIF camera
  (``cameras.ImageInfo``);
* ``("focal", BatchPair)`` -> ``("focal", {"pair", "focal0", "focal1", "error"})``: the focal
  lengths one pair estimates without K (self-calibration, ``selfcal``);
* ``("pair", BatchPair)`` -> ``("pair", record)``: estimate one pair and write its result or
  failure file (atomically) before returning its summary record.
"""
from __future__ import annotations

import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vsmatch.batch.cameras import Intrinsics, camera_signature, image_info
from vsmatch.batch.pairing import BatchPair
from vsmatch.batch.results import Layout, file_stamp, write_failure, write_result
from vsmatch.batch.settings import BatchSettings
from vsmatch.errors import as_known, one_line, out_of_space
from vsmatch.features import FeatureCache
from vsmatch.parallel import worker_state
from vsmatch.pipeline import TwoViewEstimator, default_pruner, is_vsformer
from vsmatch.threads import fixed_torch_threads

#: The network's threads for a pair in every process, whatever --workers is: torch's are set
#: per task (fixed_torch_threads), onnxruntime's when the worker's session is made.
PAIR_THREADS = 1


@dataclass
class WorkerConfig:
    """What a worker needs, sent to each worker (absolute paths: a cluster's workers do not
    share the driver's working directory)."""

    root: str
    out: str
    cache_dir: str
    settings: BatchSettings
    intrinsics: Intrinsics


def failure_reason(exc: BaseException) -> str:
    """A failure's one-line reason; a bug says so (its traceback goes to the failure file)."""
    known = as_known(exc)
    if known is not None:
        return one_line(known)
    return f"internal error ({type(exc).__name__}): {one_line(exc)}"


class BatchWorker:
    """Holds one worker's feature cache and estimator (and so its loaded model)."""

    def __init__(self, cfg: WorkerConfig) -> None:
        s = cfg.settings
        self.root = Path(cfg.root)
        self.layout = Layout(Path(cfg.out), Path(cfg.cache_dir))
        self.intrinsics = cfg.intrinsics
        # A small memory LRU on top of the disk cache: consecutive pairs share images.
        self.cache = FeatureCache(cfg.cache_dir, num_features=s.num_features, max_items=32,
                                  max_size=s.max_size)
        # The model is loaded now, once per worker (bad weights fail here).
        pruner = (default_pruner(s.backend, s.weights, s.device, s.onnx, s.precision, threads=PAIR_THREADS)
                  if is_vsformer(s.method) else None)
        self.est = TwoViewEstimator(method=s.method, weights=s.weights, backend=s.backend,
                                    device=s.device, threshold=s.threshold, prob=s.prob,
                                    max_iters=s.max_iters, onnx=s.onnx,
                                    num_features=s.num_features, cache=self.cache,
                                    precision=s.precision, pruner=pruner)

    def extract(self, name: str) -> tuple[str, tuple[str, str] | None, Any]:
        """The feature stage of one image: its features into the cache ->
        (name, None or (reason, error type), its ImageInfo when the run self-calibrates)."""

        try:
            feats = self.cache.get(self.root / name)
            info = image_info(self.root / name, feats.image_size) if self.intrinsics.auto else None
            return name, None, info
        except Exception as exc:  # noqa: BLE001 - one bad image must not stop the run
            if out_of_space(exc):
                raise  # a full disk stops the run (resumable), it is no image's failure
            return name, (failure_reason(exc), type(exc).__name__), None

    def focal(self, pair: BatchPair) -> dict[str, Any]:
        """Self-calibration's estimate from one pair: the estimated focal length (pixels) of
        each image, None where it was not estimated (EXIF, not recoverable, a failure)."""
        out: dict[str, Any] = {"pair": pair.index, "focal0": None, "focal1": None, "error": None}
        try:
            res = self.est.estimate(self.root / pair.name0, self.root / pair.name1)
        except Exception as exc:  # noqa: BLE001 - a pair that fails just gives no estimate
            if out_of_space(exc):
                raise
            out["error"] = failure_reason(exc)
            return out
        for i, (K, src) in enumerate(((res.K1, res.K1_source), (res.K2, res.K2_source))):
            if src == "estimated":
                out[f"focal{i}"] = float((K[0, 0] + K[1, 1]) / 2.0)
        return out

    def run_pair(self, pair: BatchPair) -> dict[str, Any]:
        """The pair stage of one pair: estimate it, write its result or failure record;
        returns the record."""
        p0, p1 = self.root / pair.name0, self.root / pair.name1
        key = (file_stamp(p0), file_stamp(p1), camera_signature(self.intrinsics, pair))
        t0 = time.perf_counter()
        try:
            cam0, cam1 = self.intrinsics.cameras(pair)
            res = self.est.estimate(p0, p1, cam0, cam1)
        except Exception as exc:  # noqa: BLE001 - recorded; the run goes on
            if out_of_space(exc):
                raise  # (the feature cache's write): stop, do not record a failure
            detail = None if as_known(exc) is not None else traceback.format_exc()
            return write_failure(self.layout, pair, failure_reason(exc), type(exc).__name__,
                                 key, time.perf_counter() - t0, detail)
        return write_result(self.layout, pair, res, cam0, cam1, time.perf_counter() - t0, key)


def init_worker(cfg: WorkerConfig) -> BatchWorker:
    """The executors' initializer: the worker's state, kept for all its tasks."""
    return BatchWorker(cfg)


def run_task(item: tuple[str, Any]) -> tuple[str, Any]:
    """One task of either stage, on the calling worker's BatchWorker."""
    kind, arg = item
    worker = worker_state()
    assert isinstance(worker, BatchWorker), "batch worker not initialised"
    if kind == "image":
        return kind, worker.extract(arg)
    with fixed_torch_threads(PAIR_THREADS):
        if kind == "focal":
            return kind, worker.focal(arg)
        return kind, worker.run_pair(arg)
