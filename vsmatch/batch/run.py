"""The batch run: its steps in order, on the local process pool or a Dask cluster.

``run_batch`` reads as the steps of a run: pairing, intrinsics, the output folder (lock,
run.json, temporary files of a killed run), what an earlier run already finished, the feature
stage, the pair stage, the summary. A run given no intrinsics calibrates its cameras between
the feature stage and the pair stage (``selfcal``; skipped on resume while OUT/cameras.json
still holds for the images). The two stages run the same task function
(``stages.run_task``) on whichever executor ``parallel.open_pool`` gives: the local
``WorkerPool`` or a Dask cluster (``--dask``); this module does not know which.
"""
from __future__ import annotations

import errno
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rich.progress import (BarColumn, MofNCompleteColumn, Progress, ProgressColumn, TextColumn,
                           TimeElapsedColumn)
from rich.text import Text

from vsmatch.batch.cameras import Intrinsics, camera_signature, resolve_intrinsics
from vsmatch.batch.pairing import BatchPair, build_pairs
from vsmatch.batch.results import (
    Layout,
    PairKey,
    file_stamp,
    json_bytes,
    make_record,
    read_existing,
    write_atomic,
    write_failure,
)
from vsmatch.batch.selfcal import (
    current_cameras,
    read_cameras,
    self_calibrate,
    summary_of,
    with_cameras,
)
from vsmatch.batch.settings import BatchSettings, checked_settings
from vsmatch.batch.stages import WorkerConfig, init_worker, run_task
from vsmatch.batch.summary import BatchReport, write_summary
from vsmatch.errors import (FileSystemError, InputError, Interrupted, VsmatchError, as_known,
                             one_line, out_of_space)
from vsmatch.files import check_output_folder
from vsmatch.parallel import DaskTarget, open_pool

RUN_VERSION = 1


# ---------------------------------------------------------------------------- the output folder


class _Lock:
    """An exclusive lock on OUT for the run (released by the OS when the process dies)."""

    def __init__(self, path: Path) -> None:
        self.path, self.fh = path, None

    def __enter__(self) -> "_Lock":
        try:
            import fcntl
        except ImportError:  # not POSIX: no lock, concurrent runs are the user's business
            return self
        self.fh = open(self.path, "a+")
        try:
            fcntl.flock(self.fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self.fh.close()
            self.fh = None
            raise InputError(f"another vsmatch batch is writing to {self.path.parent}") from None
        return self

    def __exit__(self, *exc: object) -> None:
        if self.fh is not None:
            self.fh.close()  # closing releases the flock


def make_layout(out: str | Path, cache_dir: str | Path | None) -> Layout:
    """OUT's layout, with OUT/pairs and the feature folder created."""
    out = check_output_folder(out)  # one clear line for a file, a read-only place, /proc ...
    layout = Layout(out, Path(cache_dir) if cache_dir is not None else None)
    try:
        layout.pairs.mkdir(parents=True, exist_ok=True)
        layout.features.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create {out}: {exc.strerror or exc}") from None
    return layout


def _remove_stale_temps(layout: Layout) -> int:
    """Temporary files a killed run left (safe: OUT is locked; a shared --cache-dir is not
    touched, other processes may be writing there)."""
    folders = [layout.out, layout.pairs] + ([layout.features] if layout.owns_features else [])
    n = 0
    for d in folders:
        if d.is_dir():
            for f in d.glob(".*.tmp"):
                f.unlink(missing_ok=True)
                n += 1
    return n


def _check_run_file(layout: Layout, fingerprint: dict[str, Any], intrinsics: dict[str, Any]) -> None:
    """Refuse to mix results of different settings in one OUT; write run.json on first use.

    Intrinsics are not compared here: every result carries its cameras, so only the pairs
    whose cameras changed are redone.
    """
    doc = {"version": RUN_VERSION, "settings": fingerprint, "intrinsics": intrinsics}
    if layout.run.is_file():
        try:
            old = json.loads(layout.run.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise InputError(f"cannot read {layout.run}: {exc}") from None
        diffs = [k for k in sorted(set(fingerprint) | set(old.get("settings", {})))
                 if old.get("settings", {}).get(k) != fingerprint.get(k)]
        if diffs:
            was = ", ".join(f"{k}={old.get('settings', {}).get(k)!r}" for k in diffs)
            raise InputError(
                f"{layout.out} holds results made with other settings (earlier run: {was}); "
                "use another --out or delete it"
            )
        return
    write_atomic(layout.run, json_bytes(doc))


# ---------------------------------------------------------------------------- what is left to do


@dataclass
class RunPlan:
    """The pairs of a run split into finished (their records) and pending.

    ``records[i]`` is pair i's record or None while it is pending; ``keys`` the key each
    pending pair's result will carry (results.PairKey); ``images`` the images the pending
    pairs need, each once.
    """

    records: list[dict[str, Any] | None]
    pending: list[BatchPair]
    keys: dict[int, PairKey]
    resumed: int
    images: list[str]


def plan_run(layout: Layout, pairs: list[BatchPair], base: Path, intr: Intrinsics) -> RunPlan:
    """Resume: every pair whose result (or failure record) from an earlier run still holds
    for the images and cameras as they are now is done; the others are pending."""
    records: list[dict[str, Any] | None] = [None] * len(pairs)
    keys = {p.index: (file_stamp(base / p.name0), file_stamp(base / p.name1),
                      camera_signature(intr, p)) for p in pairs}
    pending = []
    for p in pairs:
        records[p.index] = read_existing(layout, p, keys[p.index])
        if records[p.index] is None:
            pending.append(p)
    images = list(dict.fromkeys(n for p in pending for n in (p.name0, p.name1)))
    return RunPlan(records, pending, keys, len(pairs) - len(pending), images)


# ---------------------------------------------------------------------------- the two stages


def _chunk(items: int, workers: int) -> int:
    # Consecutive items share images (each worker's memory cache); small enough that the bar
    # moves and the workers finish together.
    return max(1, min(8, items // (workers * 4)))


def _lost_image(item: tuple[str, Any], reason: str) -> tuple[str, Any]:
    # An image whose task was lost with its worker is not marked bad: the pair stage
    # describes it again through the cache.
    return "image", (item[1], None, None)


def _lost_pair(item: tuple[str, Any], reason: str) -> tuple[str, Any]:
    # Recorded as failed in the summary but without a file: a rerun tries the pair again.
    return "pair", make_record(item[1], "failed", reason)


def feature_stage(pool, images: list[str], bar) -> tuple[dict[str, tuple[str, str]], dict[str, Any]]:
    """Describe every image once -> ({bad image: (reason, error type)}, {image: ImageInfo},
    the infos only in a self-calibrating run)."""
    failed: dict[str, tuple[str, str]] = {}
    infos: dict[str, Any] = {}
    t_img = bar.add_task("features", total=len(images))
    for _, (name, failure, info) in pool.imap_unordered(
            run_task, [("image", n) for n in images],
            chunksize=_chunk(len(images), pool.workers), on_lost=_lost_image):
        if failure is not None:
            failed[name] = failure
        elif info is not None:
            infos[name] = info
        bar.advance(t_img)
    return failed, infos


def calibration_stage(pool, layout: Layout, pairs: list[BatchPair], base: Path, bar
                      ) -> tuple[list[BatchPair], dict[str, Any], dict[str, tuple[str, str]]]:
    """A run without intrinsics: describe every image, calibrate the cameras (``selfcal``) ->
    (the pairs with their cameras, the cameras.json document, the bad images)."""
    names = list(dict.fromkeys(n for p in pairs for n in (p.name0, p.name1)))
    failed, infos = feature_stage(pool, names, bar)
    doc = self_calibrate(pool, layout, pairs, base, infos, failed, bar)
    # An image lost with its workers twice over has no size or EXIF: its pairs fail this run,
    # and cameras.json does not list it, so a rerun calibrates again and retries it.
    lost = {n: ("lost: every worker that described it died; rerun to retry", "ClusterError")
            for n in names if n not in infos and n not in failed}
    return with_cameras(pairs, doc["images"]), doc, {**failed, **lost}


def pair_stage(pool, plan: RunPlan, failed_images: dict[str, tuple[str, str]],
               layout: Layout, bar) -> None:
    """Estimate every pending pair (its record into ``plan.records``); a pair with an image
    the feature stage found unusable fails with that image's reason without estimating."""
    t_pair = bar.add_task("pairs", total=len(plan.records), completed=plan.resumed,
                          base=plan.resumed)
    todo = []
    for p in plan.pending:
        bad = next((n for n in (p.name0, p.name1) if n in failed_images), None)
        if bad is None:
            todo.append(p)
            continue
        plan.records[p.index] = write_failure(layout, p, *failed_images[bad], plan.keys[p.index])
        bar.advance(t_pair)
    # (failed without estimating: instant, so not part of the rate either)
    bar.update(t_pair, base=len(plan.records) - len(todo))
    nfail = sum(r is not None and r["status"] != "ok" for r in plan.records)
    if nfail:
        bar.update(t_pair, description=f"pairs ({nfail} failed)")
    for _, rec in pool.imap_unordered(run_task, [("pair", p) for p in todo],
                                      chunksize=_chunk(len(todo), pool.workers),
                                      on_lost=_lost_pair):
        plan.records[rec["pair"]] = rec
        if rec["status"] != "ok":
            nfail += 1
            bar.update(t_pair, description=f"pairs ({nfail} failed)")
        bar.advance(t_pair)


def _progress(console, enabled: bool, get_time=None):
    """The run's progress bar. A task's rate and ETA count only the items computed in this run:
    ``fields["base"]`` is what it started with (resumed pairs, pairs of unreadable images), and
    the rate is (completed - base) over the task's elapsed time, so neither resumed pairs nor
    a burst of results (a finished chunk of up to 8 pairs) looks like speed."""
    return Progress(TextColumn("[bold]{task.description}[/]"), BarColumn(), MofNCompleteColumn(),
                    RunRateColumn(), TimeElapsedColumn(), TextColumn("eta"), RunEtaColumn(),
                    console=console, disable=not enabled, transient=False, get_time=get_time)


def run_rate(task) -> float | None:
    """Items per second computed in this run (see ``_progress``), None before the first."""
    done = task.completed - task.fields.get("base", 0)
    elapsed = task.finished_time if task.finished else task.elapsed
    if done <= 0 or not elapsed:
        return None
    return done / elapsed


class RunRateColumn(ProgressColumn):
    """Items per second computed in this run."""

    def render(self, task) -> Text:
        rate = run_rate(task)
        return Text("-- /s" if rate is None else f"{rate:.2f}/s", style="progress.data.speed")


class RunEtaColumn(ProgressColumn):
    """Time left at this run's rate."""

    max_refresh = 0.5  # as rich's own ETA column: no flicker

    def render(self, task) -> Text:
        rate = run_rate(task)
        if task.finished:
            return Text("0:00:00", style="progress.remaining")
        if rate is None or task.total is None:
            return Text("-:--:--", style="progress.remaining")
        seconds = int(round((task.total - task.completed) / rate))
        hours, rest = divmod(seconds, 3600)
        return Text(f"{hours}:{rest // 60:02d}:{rest % 60:02d}", style="progress.remaining")


# ---------------------------------------------------------------------------- the run


def run_batch(
    source: str | Path,
    out: str | Path,
    *,
    pairs_file: str | Path | None = None,
    root: str | Path | None = None,
    pairing: str = "sequential:1",
    k_file: str | Path | None = None,
    cameras: str | Path | None = None,
    settings: BatchSettings | None = None,
    workers: int = 1,
    cache_dir: str | Path | None = None,
    progress: bool = False,
    console=None,
    dask: str | None = None,
    dask_scheduler_file: str | Path | None = None,
    min_confidence: float | None = None,
) -> BatchReport:
    """Everything ``vsmatch batch`` does but printing: pairs, features, estimates, summary.

    ``dask`` (a scheduler address) or ``dask_scheduler_file``: run the two stages as tasks of
    that Dask cluster instead of ``workers`` local processes (docs/distributed.md).
    ``min_confidence``: ok pairs whose confidence is below it are listed as unreliable in the
    summary (their results are saved all the same).
    """
    settings = checked_settings(settings)
    if workers < 1:
        raise InputError(f"--workers must be >= 1, got {workers}")
    if min_confidence is not None and not 0.0 <= min_confidence <= 1.0:
        raise InputError(f"--min-confidence must be a probability in [0, 1], got {min_confidence}")
    target = DaskTarget.from_options(dask, dask_scheduler_file)
    if target is not None and workers != 1:
        raise InputError("--workers is for the local pool; with --dask the cluster's workers "
                         "run the pairs")
    if target is not None:
        target.probe()  # a wrong or stale address: one line now, and no OUT created
    pairs, base, desc = build_pairs(source, pairs_file, root, pairing)
    intr = resolve_intrinsics(k_file, cameras, pairs)
    layout = make_layout(out, cache_dir)

    t_start = time.perf_counter()
    with _Lock(layout.lock):
        _check_run_file(layout, settings.fingerprint(), intr.source)
        _remove_stale_temps(layout)
        cams_doc = None
        if intr.auto:  # cameras from the photos: those of an earlier run while they still hold
            cams_doc = read_cameras(layout)
            images = current_cameras(cams_doc, base, [n for p in pairs for n in (p.name0, p.name1)])
            pairs = with_cameras(pairs, images) if images is not None else pairs
            cams_doc = cams_doc if images is not None else None
        calibrate = intr.auto and cams_doc is None
        plan = None if calibrate else plan_run(layout, pairs, base, intr)
        busy = calibrate or bool(plan.pending)
        cfg = WorkerConfig(os.path.abspath(base), os.path.abspath(layout.out),
                           os.path.abspath(layout.features), settings, intr)
        workers = max(1, min(workers, len(pairs) if plan is None else len(plan.pending)))
        failed_images: dict[str, tuple[str, str]] = {}
        bar = _progress(console, progress)
        try:
            with bar, open_pool(workers if busy else 1, init_worker if busy else None,
                                (cfg,), dask=target if busy else None) as pool:
                if calibrate:  # every image described here: the pair stage needs no feature stage
                    pairs, cams_doc, failed_images = calibration_stage(pool, layout, pairs, base, bar)
                    plan = plan_run(layout, pairs, base, intr)
                elif plan.pending:
                    failed_images, _ = feature_stage(pool, plan.images, bar)
                if plan.pending:
                    pair_stage(pool, plan, failed_images, layout, bar)
                workers = pool.workers
                executor = pool.description
        except (OSError, VsmatchError) as exc:
            if not out_of_space(exc):
                raise
            # A full disk: every finished pair's file is complete (atomic writes), the one
            # being written is not there at all; the rerun skips the finished ones.
            raise FileSystemError(f"{one_line(as_known(exc))}; every finished pair is kept in "
                                  f"{layout.out}: free some space and run the same command "
                                  "again to resume", errno.ENOSPC) from None
        except KeyboardInterrupt:
            # Every finished pair's file is on disk (atomic writes); the rerun skips them.
            raise Interrupted(f"interrupted; every finished pair is kept in {layout.out}: run the "
                              "same command again to resume") from None
        # What summary.json says the cameras came from: the calibration when there was one.
        camera_source = summary_of(cams_doc) if cams_doc is not None else intr.source
        # The finished records, in pair order: what a whole-run export would start from.
        report = BatchReport([r for r in plan.records if r is not None],
                             {n: r for n, (r, _) in failed_images.items()}, layout.out,
                             time.perf_counter() - t_start,
                             computed=len(plan.pending), resumed=plan.resumed,
                             cameras=camera_source if cams_doc is not None else None,
                             min_confidence=min_confidence)
        write_summary(report, layout, settings, desc, camera_source, workers, executor)
    return report
