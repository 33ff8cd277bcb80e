"""Step 6 of a batch run, the summary: what the run did, as files and as a table.

``BatchReport`` holds the finished records (one per pair, in pair order): the place to hang
anything that uses a whole run's results (an export, a reconstruction).
"""
from __future__ import annotations

import csv
import io
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from vsmatch.batch.results import Layout, json_bytes, write_atomic
from vsmatch.batch.settings import BatchSettings

SUMMARY_VERSION = 1
CSV_COLUMNS = ("pair", "image0", "image1", "status", "num_matches", "num_inliers", "confidence",
               "time_s", "reason", "result")


@dataclass
class BatchReport:
    """What a run did: one record per pair (in pair order), failed images, counts, files."""

    records: list[dict[str, Any]]
    failed_images: dict[str, str]
    out: Path
    elapsed: float
    computed: int
    resumed: int
    # A run without intrinsics: what it says about its cameras (selfcal.summary_of), else None.
    cameras: dict[str, Any] | None = None
    # --min-confidence: ok pairs below it are listed as unreliable (their results stay saved)
    min_confidence: float | None = None

    @property
    def unreliable(self) -> list[dict[str, Any]]:
        """The ok pairs whose confidence is below ``min_confidence`` or unknown."""
        if self.min_confidence is None:
            return []
        return [r for r in self.records if r["status"] == "ok"
                and (r.get("confidence") is None or r["confidence"] < self.min_confidence)]

    @property
    def num_failed(self) -> int:
        return sum(r["status"] != "ok" for r in self.records)

    @property
    def num_ok(self) -> int:
        return sum(r["status"] == "ok" for r in self.records)

    @property
    def rate(self) -> float | None:
        """Pairs computed (not resumed) per second of this run."""
        return self.computed / self.elapsed if self.computed and self.elapsed > 0 else None


def write_summary(report: BatchReport, layout: Layout, settings: BatchSettings,
                  source: dict[str, Any], intrinsics: dict[str, Any], workers: int,
                  executor: str = "local") -> None:
    """summary.csv (one row per pair) and summary.json (the same plus the run), atomically.

    ``workers``: processes of the local pool, or task slots (threads) of the Dask cluster when
    the run started; ``executor``: ``local`` or ``dask <scheduler address>``.
    """
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for r in report.records:
        w.writerow(["" if r.get(c) is None else (f"{r[c]:.4f}" if c in ("time_s", "confidence")
                                                 else r[c]) for c in CSV_COLUMNS])
    write_atomic(layout.csv, buf.getvalue().encode())
    doc = {
        "version": SUMMARY_VERSION,
        "source": source,
        "intrinsics": intrinsics,
        "settings": asdict(settings),
        "workers": workers,
        "executor": executor,
        "num_pairs": len(report.records),
        "num_ok": report.num_ok,
        "num_failed": report.num_failed,
        "computed": report.computed,
        "resumed": report.resumed,
        "elapsed_s": report.elapsed,
        "pairs_per_s": report.rate,
        "failed_images": report.failed_images,
        "min_confidence": report.min_confidence,
        "unreliable": [r["pair"] for r in report.unreliable],
        "pairs": report.records,
    }
    write_atomic(layout.json, json_bytes(doc))


def camera_lines(cameras: dict[str, Any] | None) -> list[str]:
    """A self-calibrated run's cameras in words: each camera's focal length and how sure it is
    (how many pairs gave it, how far they spread), EXIF images counted; [] with intrinsics."""
    if not cameras:
        return []
    lines = []
    for name, g in cameras.get("groups", {}).items():
        what = f"camera {name}, {g.get('images', '?')} image(s): focal {g['focal']:.1f} px"
        if g.get("source") == "estimated":
            spread = g.get("spread")
            sure = f", spread {100 * spread:.1f} %" if spread is not None else ""
            lines.append(f"{what} estimated from {g.get('pairs_used')} of {g.get('pairs_tried')} "
                         f"pairs (median{sure})")
        else:
            lines.append(f"{what} is COLMAP's prior 1.2 x max(w, h), not estimated: "
                         f"{g.get('warning') or 'not recoverable'}")
    if cameras.get("exif_images"):
        lines.append(f"{cameras['exif_images']} image(s) with the focal length of their EXIF")
    return lines


def render_summary(report: BatchReport, max_rows: int = 20):
    """One count line, a self-calibrated run's cameras, the unreliable pairs (below
    ``min_confidence``) and the failed pairs as rich tables (at most ``max_rows`` each)."""
    from rich.console import Group
    from rich.text import Text

    rate = f", {report.rate:.2f} pairs/s" if report.rate else ""
    line = Text(f"{len(report.records)} pairs: {report.num_ok} ok, {report.num_failed} failed "
                f"({report.computed} computed, {report.resumed} from an earlier run{rate})")
    cams = camera_lines(report.cameras)
    if cams:
        line = Text("\n".join([line.plain, "no intrinsics given: cameras calibrated from the pairs "
                               f"({report.out / 'cameras.json'})", *(f"  {c}" for c in cams)]))
    failed = [r for r in report.records if r["status"] != "ok"]
    low = report.unreliable
    parts: list[Any] = [line]
    if low:
        parts.append(Text(f"{len(low)} unreliable (confidence below {report.min_confidence:g}; "
                          "their results are saved):"))
        parts.append(_pairs_table(low, max_rows, "confidence",
                                  lambda r: "unknown" if r["confidence"] is None else f"{r['confidence']:.3f}"))
    if failed:
        parts.append(_pairs_table(failed, max_rows, "reason", lambda r: r["reason"] or ""))
    return parts[0] if len(parts) == 1 else Group(*parts)


def _pairs_table(rows: list[dict[str, Any]], max_rows: int, column: str, value):
    from rich import box
    from rich.table import Table

    table = Table(box=box.SIMPLE_HEAD)
    table.add_column("image0")
    table.add_column("image1")
    table.add_column(column, overflow="fold")
    for r in rows[:max_rows]:
        table.add_row(r["image0"], r["image1"], value(r))
    if len(rows) > max_rows:
        table.add_row("…", "…", f"{len(rows) - max_rows} more in summary.csv")
    return table
