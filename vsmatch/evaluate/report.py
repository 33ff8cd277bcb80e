"""The report of ``vsmatch eval``: the JSON document (keys in docs/formats.md), reading it back,
and the table the CLI prints."""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from vsmatch.errors import InputError
from vsmatch.evaluate.metrics import none_if_inf
from vsmatch.files import write_bytes_atomic

REPORT_VERSION = 1


def _jsonable(obj: Any) -> Any:
    """Floats that are inf/NaN become null (strict JSON); numpy scalars become Python ones."""
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return none_if_inf(float(obj))
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    return obj


def write_report(report: dict[str, Any], path: str | Path) -> None:
    """Write strict JSON atomically (the project's temp-file-and-rename writer)."""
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
