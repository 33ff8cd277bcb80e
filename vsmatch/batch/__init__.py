"""Batch processing behind ``vsmatch batch``: many pairs, resumable, failures recorded.

A run is these steps, one module each:

1. ``pairing``: the pairs (a folder paired by a rule, or a pairs file) and their file stems;
2. ``cameras``: where each image's intrinsics come from, resolved per pair;
3. ``run.plan_run``: under OUT/.lock, what an earlier run already finished (resume);
4. the **feature stage** (``stages``): every image a pending pair needs is read and described
   once into the feature cache (``FeatureCache`` on disk, ``OUT/features`` by default). An image
   that cannot be used is recorded once, with its reason, and every pair that contains it fails
   with that reason without being retried;
5. the **pair stage** (``stages``): each pending pair goes through ``TwoViewEstimator.estimate``
   (features come from the cache) and its result is written by the worker, atomically, as soon
   as it is known (``results``);
6. ``summary``: summary.csv/json and the table the CLI prints.

Stages 4 and 5 run on ``parallel.open_pool``: local worker processes (the model, if the method
needs one, is loaded once per worker), or a Dask cluster with ``--dask`` (docs/distributed.md).

Output folder::

    OUT/run.json                    the settings; a rerun with other settings is refused
    OUT/pairs/<s0>_<s1>_matches.npz one per successful pair (keys: README "Batch results")
    OUT/pairs/<s0>_<s1>_failed.json one per failed pair: the reason, the error type
    OUT/features/                   the feature cache (.npz per image)
    OUT/summary.csv, summary.json   every pair: status, inliers, time, reason

Resuming: a pair is skipped when its result (or failure record) exists, reads back, and was
made from the images as they are now (size and mtime of both files are stored in it), so a
fixed image is retried and an unchanged deterministic failure is not. Every file is written
to a temporary name in its folder and renamed, so a killed run leaves no half file; the
temporary files a kill leaves behind are removed by the next run, which holds ``OUT/.lock``
while it works.
"""
from __future__ import annotations

from vsmatch.batch.cameras import Intrinsics, camera_signature, resolve_intrinsics
from vsmatch.batch.pairing import (
    IMAGE_EXTENSIONS,
    BatchPair,
    build_pairs,
    list_images,
    make_pairs,
    parse_pairing,
    result_stems,
)
from vsmatch.batch.results import (
    RESULT_KEYS,
    Layout,
    file_stamp,
    read_existing,
    result_arrays,
    superglue_matches,
    write_failure,
)
from vsmatch.batch.run import RUN_VERSION, run_batch
from vsmatch.batch.settings import BatchSettings
from vsmatch.batch.stages import PAIR_THREADS, BatchWorker, WorkerConfig
from vsmatch.batch.summary import CSV_COLUMNS, SUMMARY_VERSION, BatchReport, render_summary, write_summary

__all__ = [
    "BatchPair", "BatchReport", "BatchSettings", "BatchWorker", "CSV_COLUMNS", "IMAGE_EXTENSIONS",
    "Intrinsics", "Layout", "PAIR_THREADS", "RESULT_KEYS", "RUN_VERSION", "SUMMARY_VERSION",
    "WorkerConfig", "build_pairs", "camera_signature", "file_stamp", "list_images", "make_pairs",
    "parse_pairing", "read_existing", "render_summary", "resolve_intrinsics", "result_arrays",
    "result_stems", "run_batch", "superglue_matches", "write_failure", "write_summary",
]
