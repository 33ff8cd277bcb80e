"""pycolmap's incremental (or global) mapper on a database -> ``sparse/N/`` (COLMAP's binary
model), written to a temporary folder and renamed."""
from __future__ import annotations

import math
import os
import shutil
import tempfile
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vsmatch.colmap.batch_output import natural_order, remove_stale
from vsmatch.colmap.matching import MIN_NUM_INLIERS
from vsmatch.errors import InputError
from vsmatch.progress import LabelCallback

MAPPERS = ("incremental", "global")


@dataclass
class ModelStats:
    """One sparse model: its folder and COLMAP's statistics of it."""

    index: int
    path: Path
    registered: list[str]
    num_points3D: int
    mean_track_length: float
    mean_reprojection_error_px: float
    mean_observations_per_image: float

    def as_dict(self) -> dict[str, Any]:
        return {"index": self.index, "path": str(self.path), "num_registered": len(self.registered),
                "num_points3D": self.num_points3D, "mean_track_length": self.mean_track_length,
                "mean_reprojection_error_px": self.mean_reprojection_error_px,
                "mean_observations_per_image": self.mean_observations_per_image,
                "registered": self.registered}


def _finite(v: float) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def model_stats(index: int, path: Path, rec) -> ModelStats:
    """Statistics of a pycolmap.Reconstruction (names of the registered images, sorted)."""
    names = sorted((rec.images[i].name for i in rec.reg_image_ids()), key=natural_order)
    return ModelStats(index, path, names, int(rec.num_points3D()),
                      _finite(rec.compute_mean_track_length()),
                      _finite(rec.compute_mean_reprojection_error()),
                      _finite(rec.compute_mean_observations_per_reg_image()))


def _quiet_colmap() -> None:
    import pycolmap

    # COLMAP logs every step through glog on stderr (and Ceres warns about every failed
    # LM step, which is routine, and logs "no model" as an error that vsmatch reports itself
    # in one line): keep only fatal messages.
    pycolmap.logging.minloglevel = 3


def _mapper_callbacks(progress: LabelCallback | None, total: int) -> dict[str, Any]:
    """pycolmap's argument-less mapper callbacks as ``progress("mapping", n, total)`` calls."""
    if progress is None:
        return {}
    seen = [0]

    def add(k: int) -> None:  # capped: a model the mapper throws away counted its images too
        seen[0] = min(total, seen[0] + k) if total else seen[0] + k
        progress("mapping", seen[0], total or seen[0])

    progress("mapping", 0, total)
    return {"initial_image_pair_callback": lambda: add(2), "next_image_callback": lambda: add(1)}


def _interruptible(work: Callable[[], Any], cancel: Callable[[], None]) -> Any:
    """``work()`` in a thread, so that Ctrl-C reaches this one at once: the mapper is C++ and
    would only let Python see the signal when it returns (minutes on a large folder). On
    Ctrl-C ``cancel()`` stops it within milliseconds and KeyboardInterrupt goes on up."""
    out: dict[str, Any] = {}

    def run() -> None:
        try:
            out["value"] = work()
        except BaseException as exc:  # noqa: BLE001 - handed to the calling thread
            out["error"] = exc

    th = threading.Thread(target=run, name="colmap-mapper", daemon=True)
    th.start()
    try:
        while th.is_alive():
            th.join(0.1)
    except KeyboardInterrupt:
        cancel()
        th.join()
        raise
    if "error" in out:
        raise out["error"]
    return out["value"]


def run_mapper(db_path: str | Path, image_dir: str | Path, sparse_dir: str | Path, *,
               mapper: str = "incremental", refine_intrinsics: bool = False,
               min_inliers: int = MIN_NUM_INLIERS, num_threads: int = 1, seed: int = 0,
               verbose: bool = False, progress: LabelCallback | None = None,
               num_images: int = 0) -> list[ModelStats]:
    """pycolmap's mapper on ``db_path`` -> ``sparse_dir/N/`` (binary), largest model first.

    The models are made in a temporary folder next to ``sparse_dir`` and renamed over it,
    so a killed run leaves the previous models (or none), never half of them.
    refine_intrinsics=False keeps known intrinsics fixed in bundle adjustment. Pairs with
    fewer than ``min_inliers`` inlier matches are left out of the mapper's view graph.
    ``progress("mapping", registered, num_images)``: the incremental mapper calls back on its
    initial pair and on every image it registers (counting the models it throws away too); the
    last call gives the images the kept models register.
    """
    import pycolmap

    if mapper not in MAPPERS:
        raise InputError(f"bad --mapper {mapper!r}: use one of {', '.join(MAPPERS)}")
    if not verbose:
        _quiet_colmap()
    sparse_dir = Path(sparse_dir)
    parent = sparse_dir.parent
    remove_stale(parent, f".{sparse_dir.name}.tmp")
    tmp = Path(tempfile.mkdtemp(prefix=f".{sparse_dir.name}.tmp", dir=parent))
    try:
        if mapper == "incremental":
            opts = pycolmap.IncrementalPipelineOptions()
            opts.ba_refine_focal_length = refine_intrinsics
            opts.ba_refine_principal_point = False
            opts.ba_refine_extra_params = refine_intrinsics
            opts.min_num_matches = min_inliers
            opts.num_threads = num_threads
            opts.random_seed = seed
            opts.extract_colors = True
            token = pycolmap.CancellationToken()
            recs = _interruptible(lambda: pycolmap.incremental_mapping(
                str(db_path), str(image_dir), str(tmp), opts, cancellation_token=token,
                **_mapper_callbacks(progress, num_images)), token.cancel)
        else:
            opts = pycolmap.GlobalPipelineOptions()
            opts.min_num_matches = min_inliers
            opts.num_threads = num_threads
            opts.random_seed = seed
            m = opts.mapper
            # This wheel has no CUDA: asking for the GPU only logs a warning per stage.
            m.global_positioning.use_gpu = False
            m.bundle_adjustment.ceres.use_gpu = False
            m.bundle_adjustment.refine_focal_length = refine_intrinsics
            m.bundle_adjustment.refine_principal_point = False
            m.bundle_adjustment.refine_extra_params = refine_intrinsics
            recs = pycolmap.global_mapping(str(db_path), str(image_dir), str(tmp), opts)
        # Largest model first, renumbered 0.. in that order (COLMAP's own numbering is by
        # creation); each rewritten so the folder holds exactly the returned models.
        ordered = sorted(recs.values(), key=lambda r: -r.num_reg_images())
        final = tmp / "models"
        final.mkdir()
        stats = []
        for k, rec in enumerate(ordered):
            d = final / str(k)
            d.mkdir()
            rec.write_binary(str(d))
            stats.append(model_stats(k, sparse_dir / str(k), rec))
        if progress is not None:  # the callbacks also count models the mapper threw away
            progress("mapping", len({n for m in stats for n in m.registered}), num_images)
        old = parent / f".{sparse_dir.name}.tmp-old"
        if sparse_dir.exists():
            os.replace(sparse_dir, old)
        os.replace(final, sparse_dir)
        shutil.rmtree(old, ignore_errors=True)
        return stats
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
