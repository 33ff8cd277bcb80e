"""How well probabilities match outcomes: ECE, Brier score, AUROC, the reliability diagram.

Used by ``vsmatch eval`` for the calibration of ``PoseResult.confidence`` (the probability that
the pose error is below 5 degrees) and by the confidence model's fit. Numpy only; the plot
needs matplotlib (the ``plot`` extra).
"""
from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np

from vsmatch.errors import InputError
from vsmatch.files import write_bytes_atomic

BINS = 10


def ece(p: np.ndarray, y: np.ndarray, bins: int = BINS) -> float:
    """Expected calibration error: over ``bins`` equal-width bins of p, the mean |mean(p) -
    mean(y)| weighted by the share of rows in the bin (the last bin includes 1.0)."""
    p, y = np.asarray(p, np.float64), np.asarray(y, np.float64)
    if len(p) == 0:
        return float("nan")
    b = np.minimum((p * bins).astype(int), bins - 1)
    total = 0.0
    for k in range(bins):
        s = b == k
        if s.any():
            total += s.mean() * abs(p[s].mean() - y[s].mean())
    return float(total)


def brier(p: np.ndarray, y: np.ndarray) -> float:
    """Mean squared difference between p and the 0/1 outcome."""
    p, y = np.asarray(p, np.float64), np.asarray(y, np.float64)
    return float(np.mean((p - y) ** 2)) if len(p) else float("nan")


def auroc(p: np.ndarray, y: np.ndarray) -> float | None:
    """Probability that a random positive scores above a random negative (ties count half);
    None when only one class is present."""
    p, y = np.asarray(p, np.float64), np.asarray(y, bool)
    pos, neg = p[y], p[~y]
    if len(pos) == 0 or len(neg) == 0:
        return None
    order = np.argsort(np.r_[pos, neg], kind="mergesort")
    ranks = np.empty(len(order))
    allp = np.r_[pos, neg][order]
    # average ranks over ties
    i = 0
    while i < len(allp):
        j = i
        while j + 1 < len(allp) and allp[j + 1] == allp[i]:
            j += 1
        ranks[order[i:j + 1]] = 0.5 * (i + j) + 1
        i = j + 1
    return float((ranks[: len(pos)].sum() - len(pos) * (len(pos) + 1) / 2) / (len(pos) * len(neg)))


def calibration_summary(p: np.ndarray, y: np.ndarray, bins: int = BINS) -> dict[str, Any]:
    """{"n", "positives", "mean_confidence", "accuracy", "ece", "brier", "auroc"}."""
    p, y = np.asarray(p, np.float64), np.asarray(y, bool)
    return {"n": int(len(p)), "positives": int(y.sum()),
            "mean_confidence": float(p.mean()) if len(p) else None,
            "accuracy": float(y.mean()) if len(p) else None,
            "ece": ece(p, y, bins) if len(p) else None, "brier": brier(p, y) if len(p) else None,
            "auroc": auroc(p, y)}


def reliability_bins(p: np.ndarray, y: np.ndarray, bins: int = BINS) -> list[dict[str, Any]]:
    """Per bin: its range, the number of rows, their mean confidence and their accuracy."""
    p, y = np.asarray(p, np.float64), np.asarray(y, np.float64)
    b = np.minimum((p * bins).astype(int), bins - 1)
    out = []
    for k in range(bins):
        s = b == k
        out.append({"lo": k / bins, "hi": (k + 1) / bins, "n": int(s.sum()),
                    "confidence": float(p[s].mean()) if s.any() else None,
                    "accuracy": float(y[s].mean()) if s.any() else None})
    return out


def require_matplotlib():
    """matplotlib.pyplot (Agg backend); InputError naming the extra when it is not installed."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise InputError("--plot needs matplotlib: pip install 'vsmatch[plot]'") from None
    return plt


def plot_reliability(curves: dict[str, tuple[np.ndarray, np.ndarray]], path: str | Path,
                     bins: int = BINS) -> None:
    """A reliability diagram (accuracy against confidence per bin, one line per curve, the
    diagonal is perfect calibration) written to ``path`` (PNG)."""
    plt = require_matplotlib()
    fig, ax = plt.subplots(figsize=(5, 5), dpi=100)
    ax.plot([0, 1], [0, 1], color="grey", lw=1, ls="--", label="perfect calibration")
    for name, (p, y) in curves.items():
        rb = [r for r in reliability_bins(p, y, bins) if r["n"]]
        s = calibration_summary(p, y, bins)
        ax.plot([r["confidence"] for r in rb], [r["accuracy"] for r in rb], marker="o",
                label=f"{name} (n={s['n']}, ECE {s['ece']:.3f})")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_xlabel("confidence (predicted P[pose error < 5°])")
    ax.set_ylabel("share of poses with error < 5°")
    ax.legend(loc="upper left", fontsize=7)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    write_bytes_atomic(Path(path), buf.getvalue())
