"""How well each method's confidence (``PoseResult.confidence``, P[pose error < 5°]) matches the
outcome on the pairs of one report: the report's ``calibration`` key, its table and the
reliability diagram of ``vsmatch eval --plot``."""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vsmatch.calibration import calibration_summary, plot_reliability, reliability_bins
from vsmatch.confidence import THRESHOLD_DEG

__all__ = ["confidence_calibration", "confidence_outcomes", "plot_calibration", "render_calibration"]


def confidence_outcomes(records: Sequence[dict[str, Any]], method: str) -> tuple[np.ndarray, np.ndarray]:
    """(confidence, pose error < 5 degrees) of the pairs where ``method`` gave a pose with a
    confidence (a failure has neither: it is not a calibration row)."""
    rows = [r["methods"][method] for r in records]
    rows = [o for o in rows if o.get("confidence") is not None and o.get("err_R") is not None]
    p = np.array([o["confidence"] for o in rows], np.float64)
    y = np.array([max(o["err_R"], o["err_t"]) < THRESHOLD_DEG for o in rows], bool)
    return p, y


def confidence_calibration(records: Sequence[dict[str, Any]], method: str) -> dict[str, Any]:
    """ECE over 10 bins, Brier score, AUROC of one method's confidence, with the bins."""
    p, y = confidence_outcomes(records, method)
    return {**calibration_summary(p, y), "bins": reliability_bins(p, y)}


def render_calibration(report: dict[str, Any], title: str | None = None):
    """The rich table of the confidence's calibration, one row per method."""
    from rich import box
    from rich.table import Table

    table = Table(title=title or "confidence: P(pose error < 5°)", title_justify="left",
                  box=box.SIMPLE_HEAD)
    for c in ("method", "poses", "< 5°", "mean conf", "ECE", "Brier", "AUROC"):
        table.add_column(c, justify="left" if c == "method" else "right")

    def num(x: float | None) -> str:
        return "-" if x is None else f"{x:.3f}"

    for name, c in (report.get("calibration") or {}).items():
        table.add_row(name, str(c["n"]), str(c["positives"]), num(c["mean_confidence"]),
                      num(c["ece"]), num(c["brier"]), num(c["auroc"]))
    return table


def plot_calibration(report: dict[str, Any], path: str | Path) -> None:
    """The reliability diagram of every method's confidence in ``report`` (PNG, matplotlib)."""
    curves = {m: confidence_outcomes(report["pairs"], m) for m in report["settings"]["methods"]}
    plot_reliability({m: c for m, c in curves.items() if len(c[0])}, path)
