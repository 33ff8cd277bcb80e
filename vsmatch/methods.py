"""The method grammar: which estimator turns a pair's matches into E.

Methods (``METHODS``):

* ``ransac``, ``magsac``, ``accurate``, ``poselib``: the classic estimator on all M
  nearest-neighbour matches.
* ``ratio+X``: Lowe's ratio test (d1/d2 < 0.8) on the NN matches, then X on the survivors,
  in increasing ratio order.
* ``vsformer``: the network's own E (weighted eight-point); inliers are the matches whose
  squared symmetric epipolar distance under that E is below (threshold_px / f)² with f the
  mean focal length of both cameras (the pixel threshold converted to normalised units and
  squared, because the distance is squared).
* ``vsformer+X``: robust method X on the matches the network keeps, in score order; the
  inlier mask is mapped back to all M input matches.
"""
from __future__ import annotations

from vsmatch import robust
from vsmatch.errors import InputError

__all__ = ["CLASSIC_METHODS", "DEFAULT_METHOD", "LOWE_RATIO", "METHODS", "REFEREES", "is_vsformer",
           "parse_method"]

# The method used when none is given (CLI, API, batch): the shipped weights' pruning, then
# PoseLib's LO-RANSAC on the kept matches: the best held-out mean AUC@5 of every method
# (README, "Results"), though not on every source; the network's E alone is not good enough.
DEFAULT_METHOD = "vsformer+poselib"

CLASSIC_METHODS = robust.METHODS
METHODS = (
    *CLASSIC_METHODS,
    *(f"ratio+{m}" for m in CLASSIC_METHODS),
    "vsformer",
    *(f"vsformer+{m}" for m in CLASSIC_METHODS),
    "vsformer+ratio+poselib",
)
# A method that runs two hypotheses and keeps the one with the higher confidence (the first
# one when no confidence model is available). docs/confidence.md has its figures.
REFEREES = {"vsformer+ratio+poselib": ("vsformer+poselib", "ratio+poselib")}
LOWE_RATIO = 0.8


def parse_method(method: str) -> tuple[str, str | None]:
    """'magsac' -> ('', 'magsac'); 'ratio+magsac' -> ('ratio', 'magsac');
    'vsformer' -> ('vsformer', None); 'vsformer+poselib' -> ('vsformer', 'poselib');
    a referee -> ('vsformer', its name) (it needs the network)."""
    m = str(method).strip().lower()
    if m not in METHODS:
        raise InputError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
    if m in REFEREES:
        return "vsformer", m
    if m == "vsformer":
        return "vsformer", None
    if "+" in m:
        pre, rob = m.split("+", 1)
        return pre, rob
    return "", m


def is_vsformer(method: str) -> bool:
    return parse_method(method)[0] == "vsformer"
