"""``vsmatch reconstruct``: batch, the database export and mapping chained, and the report of
the run (``summary.json``, the table the CLI prints)."""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vsmatch.batch import list_images, run_batch
from vsmatch.colmap.batch_output import SUMMARY_VERSION, natural_order, read_batch_output, run_settings
from vsmatch.colmap.database import DatabaseStats, write_database
from vsmatch.colmap.mapping import MAPPERS, ModelStats, run_mapper
from vsmatch.colmap.matching import MIN_NUM_INLIERS, SFM_FEATURES, densify
from vsmatch.colmap.model import camera_table_from_model
from vsmatch.errors import EstimationError, InputError
from vsmatch.files import write_bytes_atomic
from vsmatch.progress import label_progress


@dataclass
class ReconstructReport:
    """Everything ``vsmatch reconstruct`` did; ``as_dict`` is DIR/summary.json."""

    out: Path
    num_images: int
    batch: Any
    database: DatabaseStats | None
    models: list[ModelStats]
    left_out: dict[str, str]
    timings: dict[str, float]
    mapper: str
    settings: dict[str, Any] = field(default_factory=dict)

    @property
    def registered(self) -> list[str]:
        return self.models[0].registered if self.models else []

    def as_dict(self) -> dict[str, Any]:
        b = self.batch
        return {
            "version": SUMMARY_VERSION,
            "num_images": self.num_images,
            "num_registered": len(self.registered),
            "mapper": self.mapper,
            "settings": self.settings,
            "pairs": {"total": len(b.records), "ok": b.num_ok, "failed": b.num_failed,
                      "computed": b.computed, "resumed": b.resumed,
                      "verified": self.database.num_verified if self.database else 0},
            "database": None if self.database is None else {
                "path": str(self.database.path), "num_cameras": self.database.num_cameras,
                "num_images": self.database.num_images, "num_pairs": self.database.num_pairs,
                "num_inlier_matches": self.database.num_inlier_matches,
                "calibrated": self.database.calibrated,
                "num_low_confidence": self.database.num_low_confidence},
            "models": [m.as_dict() for m in self.models],
            "left_out": dict(sorted(self.left_out.items(), key=lambda kv: natural_order(kv[0]))),
            "timings_s": self.timings,
        }


def write_summary(report: ReconstructReport) -> Path:

    path = report.out / "summary.json"
    write_bytes_atomic(path, (json.dumps(report.as_dict(), indent=1, allow_nan=False) + "\n").encode())
    return path


def default_pairing(num_images: int) -> str:
    """Exhaustive up to 40 images (780 pairs), else sequential:10 (a video's neighbours)."""
    return "exhaustive" if num_images <= 40 else "sequential:10"


def reconstruct(images: str | Path, out: str | Path, *, k_file: str | Path | None = None,
                cameras: str | Path | None = None, pairing: str | None = None,
                settings=None, workers: int = 1, mapper: str = "incremental",
                min_inliers: int = MIN_NUM_INLIERS, intrinsics_estimated: bool = False,
                sfm_features: int = SFM_FEATURES, min_confidence: float | None = None,
                progress: bool = False,
                console=None) -> ReconstructReport:
    """Folder of photos -> DIR/batch (vsmatch batch), DIR/database.db, DIR/sparse/N, summary.

    ``cameras`` may be a COLMAP sparse model folder (its intrinsics are used).
    ``intrinsics_estimated``: the intrinsics are guesses (EXIF / estimated): the database gets
    F / UNCALIBRATED and bundle adjustment refines focal length and distortion.
    ``min_confidence``: pairs whose confidence is below it get no two-view geometry in the
    database (``write_database``). Raises EstimationError (after writing the summary) when the
    mapper registers nothing.
    """
    if mapper not in MAPPERS:
        raise InputError(f"bad --mapper {mapper!r}: use one of {', '.join(MAPPERS)}")
    images, out = Path(images), Path(out)
    if not images.is_dir():
        raise InputError(f"IMAGES must be a folder of photos: {images}")
    names = list_images(images)
    if len(names) < 2:
        raise InputError(f"{images} has {len(names)} image(s); at least 2 are needed")
    if min_inliers < 1:
        raise InputError(f"--min-inliers must be >= 1, got {min_inliers}")
    if min_confidence is not None and not 0.0 <= min_confidence <= 1.0:
        raise InputError(f"--min-confidence must be a probability in [0, 1], got {min_confidence}")
    if sfm_features < 0:
        raise InputError(f"--sfm-features must be >= 0, got {sfm_features}")
    if out.exists() and not out.is_dir():
        raise InputError(f"--out exists and is not a folder: {out}")
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    t_all = time.perf_counter()
    if cameras is not None and Path(cameras).is_dir():
        cameras = camera_table_from_model(cameras, out / "model_cameras")
    pairing = pairing or default_pairing(len(names))
    t0 = time.perf_counter()
    report = run_batch(images, out / "batch", pairing=pairing, k_file=k_file, cameras=cameras,
                       settings=settings, workers=workers, progress=progress, console=console)
    timings["batch"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    export = read_batch_output(out / "batch")
    # Without --K / --cameras the batch took the cameras from the photos (EXIF, else one
    # estimated focal per camera): they are guesses the mapper refines.
    intrinsics_estimated = intrinsics_estimated or export.self_calibrated
    for n in names:
        if n not in export.images and n not in export.left_out:
            export.left_out[n] = "in no pair"
    timings["database"] = time.perf_counter() - t0
    bar, tell = label_progress(progress, console)
    with bar:
        t0 = time.perf_counter()
        if sfm_features:
            run = run_settings(out / "batch")  # the settings the batch ran with, as batch --colmap
            export = densify(export, images, out / "batch" / "sfm_features", num_features=sfm_features,
                             max_size=run.get("max_size"), threshold=float(run.get("threshold", 1.0)),
                             min_inliers=min_inliers, progress=tell)
        timings["guided matching"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        db = write_database(export, out / "database.db", calibrated=not intrinsics_estimated,
                            min_inliers=min_inliers, min_confidence=min_confidence)
        timings["database"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        models = run_mapper(db.path, images, out / "sparse", mapper=mapper,
                            refine_intrinsics=intrinsics_estimated, min_inliers=min_inliers,
                            num_threads=workers, progress=tell, num_images=len(export.images))
        timings["mapping"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - t_all
    left = dict(export.left_out)
    registered = set(models[0].registered) if models else set()
    for n in export.images:
        if n not in registered:
            where = next((m.index for m in models if n in m.registered), None)
            left[n] = ("not registered by the mapper" if where is None
                       else f"registered only in the smaller model sparse/{where}")
    s = {**report_settings(report, pairing, mapper), "min_inliers": min_inliers,
         "sfm_features": sfm_features, "min_confidence": min_confidence}
    rep = ReconstructReport(out, len(names), report, db, models, left, timings, mapper, s)
    write_summary(rep)
    if not models:
        raise EstimationError(f"the mapper registered no images ({db.num_verified} of "
                              f"{db.num_pairs} pairs have {min_inliers}+ inliers; photos with "
                              f"little texture may need a lower --min-inliers); "
                              f"see {out / 'summary.json'}")
    return rep


def report_settings(batch_report, pairing: str, mapper: str) -> dict[str, Any]:
    """The settings summary.json records: the batch run's (run.json) plus pairing and mapper."""
    return {"pairing": pairing, "mapper": mapper, **run_settings(batch_report.out)}


def render_report(rep: ReconstructReport):
    """A rich table: per model images, points, track length, reprojection error; stage times;
    the images left out."""
    from rich import box
    from rich.console import Group
    from rich.table import Table
    from rich.text import Text

    b = rep.batch
    head = Text(f"{len(rep.registered)} of {rep.num_images} images registered; pairs: {b.num_ok} "
                f"ok, {b.num_failed} failed ({b.computed} computed, {b.resumed} resumed)")
    t = Table(box=box.SIMPLE_HEAD, title=None)
    for c in ("model", "images", "points", "track length", "reproj. error px", "obs./image"):
        t.add_column(c, justify="right")
    for m in rep.models:
        t.add_row(f"sparse/{m.index}", str(len(m.registered)), str(m.num_points3D),
                  _fmt(m.mean_track_length), _fmt(m.mean_reprojection_error_px, 3),
                  _fmt(m.mean_observations_per_image, 1))
    times = Text("seconds: " + ", ".join(f"{k} {v:.1f}" for k, v in rep.timings.items()))
    parts = [head, t, times]
    if rep.database is not None and rep.settings.get("min_confidence") is not None:
        parts.append(Text(f"{rep.database.num_low_confidence} pair(s) below confidence "
                          f"{rep.settings['min_confidence']:g}: not in the database's two-view "
                          "geometries"))
    if rep.left_out:
        lt = Table(box=box.SIMPLE_HEAD)
        lt.add_column("left out")
        lt.add_column("why", overflow="fold")
        items = sorted(rep.left_out.items(), key=lambda kv: natural_order(kv[0]))
        for n, why in items[:20]:
            lt.add_row(n, why)
        if len(items) > 20:
            lt.add_row("…", f"{len(items) - 20} more in summary.json")
        parts.append(lt)
    return Group(*parts)


def _fmt(v: float | None, digits: int = 2) -> str:
    return "-" if v is None else f"{v:.{digits}f}"
