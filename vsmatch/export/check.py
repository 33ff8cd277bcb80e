"""The export's self-check: synthetic pairs, the graph's outputs against PyTorch's (with its own
decisions and with the graph's replayed), and the gates an export must pass."""
from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from vsmatch.export.graph import DECISIONS, OUTPUT_NAMES, graph_outputs
from vsmatch.geometry import epipolar_distance
from vsmatch.side import side_array

CHECK_SIZES = (2000, 1500)
#: max |difference| of scores and of E (up to sign) with the graph's decisions replayed
TOLERANCE = 1e-3


def _smooth_image(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """(3, h, w) float32 integer-valued 0-255: multi-scale noise plus a colour gradient."""
    img = np.zeros((3, h, w))
    for cell in (4, 8, 20, 40):
        g = rng.normal(size=(3, h // cell + 2, w // cell + 2))
        ys, xs = np.arange(h) / cell, np.arange(w) / cell
        y0, x0 = ys.astype(int), xs.astype(int)
        fy, fx = (ys - y0)[:, None], (xs - x0)[None]
        img += (g[:, y0][:, :, x0] * (1 - fy) * (1 - fx) + g[:, y0 + 1][:, :, x0] * fy * (1 - fx)
                + g[:, y0][:, :, x0 + 1] * (1 - fy) * fx + g[:, y0 + 1][:, :, x0 + 1] * fy * fx)
    img += np.linspace(-1, 1, w)[None, None] * rng.normal(size=(3, 1, 1))
    img = (img - img.min()) / (np.ptp(img) + 1e-9) * 255.0
    return np.round(img).astype(np.float32)


def sample_input(n: int, seed: int = 0, inlier_ratio: float = 0.3,
                 side_inputs: tuple[str, ...] = ()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A synthetic pair: x (1, n, 4 + k) float32, image0, image1 (1, 3, 120, 160) float32.

    A random relative pose (rotation up to 20 degrees, unit translation), ``inlier_ratio`` of
    the rows projected from points at depth 2-10 (noise 1e-3), the rest uniform outliers in
    [-0.6, 0.6]^4; image1 is a shifted view of image0's texture mixed with its own. The k side
    columns: a ratio uniform in [0.2, 1] and a random mutual flag per row.
    """
    rng = np.random.default_rng([seed, n])
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    ang = np.deg2rad(rng.uniform(0, 20))
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    R = np.eye(3) + np.sin(ang) * K + (1 - np.cos(ang)) * K @ K
    t = rng.normal(size=3)
    t /= np.linalg.norm(t)
    rows = []
    while len(rows) < int(round(n * inlier_ratio)):
        u = rng.uniform(-0.6, 0.6, 2)
        X = np.array([u[0], u[1], 1.0]) * rng.uniform(2, 10)
        X2 = R @ X + t
        if X2[2] <= 0:
            continue
        v = X2[:2] / X2[2]
        if np.all(np.abs(v) <= 0.6):
            rows.append([u[0], u[1], v[0], v[1]])
    x = np.concatenate([np.array(rows).reshape(-1, 4) + rng.normal(0, 1e-3, (len(rows), 4)),
                        rng.uniform(-0.6, 0.6, (n - len(rows), 4))])
    x = x[rng.permutation(n)].astype(np.float32)
    if side_inputs:
        x = np.concatenate([x, side_array(side_inputs, rng.uniform(0.2, 1.0, n),
                                          rng.random(n) < 0.5, n)], axis=1)
    x = x[None]
    base = _smooth_image(rng, 120, 200)
    img0 = base[:, :, :160]
    img1 = np.round(0.7 * base[:, :, 24:184] + 0.3 * _smooth_image(rng, 120, 160)).astype(np.float32)
    return x, img0[None].copy(), img1[None].copy()


# ----------------------------------------------------------------------------- comparison


def torch_outputs(net: nn.Module, x: np.ndarray, image0: np.ndarray, image1: np.ndarray,
                  inject: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """``OUTPUT_NAMES`` from PyTorch (net as given: eigh unless its solver was switched; float32
    or float64 as its parameters), plus ``w1_it1``, ``w1_it2``, ``emb_it1``, ``emb_it2`` for the
    margin checks.  ``inject`` replays discrete decisions (graph outputs, no batch dimension)."""
    dtype = next(net.parameters()).dtype
    inj = None if inject is None else {k: torch.from_numpy(np.asarray(inject[k]))[None] for k in DECISIONS}
    args = [torch.from_numpy(np.asarray(a)).to(dtype) for a in (x, image0, image1)]
    with torch.inference_mode():
        out = net(*args, inject=inj, intermediates=True)
        res = {k: v.numpy() for k, v in zip(OUTPUT_NAMES, graph_outputs(out))}
        res.update(w1_it1=out["logits"][1][0].numpy(), w1_it2=out["logits"][3][0].numpy(),
                   emb_it1=out["emb_it1"][0].numpy(), emb_it2=out["emb_it2"][0].numpy())
    return res


def _topk_violation(scores: np.ndarray, chosen: np.ndarray) -> np.ndarray:
    """How far ``chosen`` (rows of k indices, best first) is from the descending top-k of
    ``scores`` (rows), in score units, per row: 0 where it is exactly a valid top-k in a valid
    order.  Per row: max(best score left out - worst score taken, 0) and every increase along
    the chosen order.  A swap of two near-equal scores gives their (tiny) difference.
    """
    s = np.atleast_2d(scores).astype(np.float64)
    c = np.atleast_2d(chosen)
    taken = np.take_along_axis(s, c, axis=1)
    rest = s.copy()
    np.put_along_axis(rest, c, -np.inf, axis=1)
    left_out = rest.max(axis=1) if rest.shape[1] > c.shape[1] else np.full(len(s), -np.inf)
    v_set = np.maximum(left_out - taken.min(axis=1), 0.0)
    v_ord = np.maximum(np.diff(taken, axis=1), 0.0).max(axis=1) if c.shape[1] > 1 else 0.0
    return np.maximum(v_set, v_ord)


def _knn_scores(f: np.ndarray) -> np.ndarray:
    """The official kNN score (``context.knn_indices``: (-|f_j|^2 + 2 f_i.f_j) - |f_i|^2) in
    f's own precision, so a float32 embedding gives the score float32 PyTorch ranks by."""
    sq = (f * f).sum(1)
    return (-sq[None, :] + 2 * (f @ f.T)) - sq[:, None]


def _decision_scores(out: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The scores each discrete decision ranks (the kept order: the final probabilities)."""
    return {"knn_it1": _knn_scores(out["emb_it1"]), "idx_prune1": out["w1_it1"][None],
            "knn_it2": _knn_scores(out["emb_it2"]), "idx_prune2": out["w1_it2"][None],
            "kept": out["scores"][None]}


def decision_violation(graph: dict[str, np.ndarray], replay: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per discrete decision and row (kNN: one per point), how far the graph's choice is from
    PyTorch's, in score units.

    ``replay`` is :func:`torch_outputs` with the graph's decisions injected, so each decision is
    judged on PyTorch's scores computed from the same upstream decisions: kNN rows on the
    embeddings, prunings on the w1 logits, the order of ``kept`` on the final scores.  0 means
    PyTorch would have chosen exactly the same.
    """
    sc = _decision_scores(replay)
    chosen = {"knn_it1": graph["knn_it1"], "idx_prune1": graph["idx_prune1"][None],
              "knn_it2": graph["knn_it2"], "idx_prune2": graph["idx_prune2"][None]}
    v = {k: _topk_violation(sc[k], c) for k, c in chosen.items()}
    # kept: only its order is a decision of its own (the set is idx_prune2's).
    taken = sc["kept"][0][graph["kept"]].astype(np.float64)
    v["kept"] = np.array([np.maximum(np.diff(taken), 0.0).max() if len(taken) > 1 else 0.0])
    return v


def float32_margins(replay32: dict[str, np.ndarray], replay64: dict[str, np.ndarray],
                    factor: float = 4.0) -> dict[str, np.ndarray]:
    """How much float32 rounding moves each decision's scores, per row: ``factor`` x the max
    |float32 - float64| of PyTorch's own scores in that row, with the same decisions replayed.
    A float32 graph (other kernels, other summation orders) errs by about as much again, so a
    decision within this margin of PyTorch's is one float32 cannot resolve."""
    a, b = _decision_scores(replay32), _decision_scores(replay64)
    return {k: factor * np.abs(a[k].astype(np.float64) - b[k]).max(axis=1) + 1e-9 for k in a}


def _e_diff(a: np.ndarray, b: np.ndarray) -> float:
    a, b = np.asarray(a, np.float64).ravel(), np.asarray(b, np.float64).ravel()
    return float(min(np.abs(a - b).max(), np.abs(a + b).max()))


def _epi_rel(a: np.ndarray, b: np.ndarray) -> float:
    """Max relative difference of epipolar distances where they are not ~0 (>= 1e-6)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    m = np.abs(b) >= 1e-6
    return float((np.abs(a - b)[m] / np.abs(b[m])).max()) if m.any() else 0.0


@dataclass
class ExportCheck:
    """Graph vs PyTorch on one sample of n correspondences."""

    n: int
    kept: int
    pruned1: int
    kept_identical: bool  # same kept indices in the same order as PyTorch's own run
    kept_overlap: int  # |graph kept & PyTorch kept|
    scores_max_diff: float  # PyTorch's own decisions
    E_max_diff: float  # up to sign
    epi_max_rel_diff: float
    replay_scores_max_diff: float  # PyTorch with the graph's decisions replayed
    replay_E_max_diff: float
    replay_epi_max_rel_diff: float
    graph_epi_max_rel_diff: float  # the graph's epi vs float64 numpy from the graph's E
    #: per decision: max over rows of (graph choice vs PyTorch's) in score units, and of that
    #: divided by the row's float32 margin (<= 1: within float32 noise)
    decision_violation: dict[str, float] = field(default_factory=dict)
    decision_margin_ratio: dict[str, float] = field(default_factory=dict)
    decisions_identical: dict[str, bool] = field(default_factory=dict)
    failures: list[str] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return not self.failures

    @property
    def all_decisions_identical(self) -> bool:
        return all(self.decisions_identical.values())


def compare(graph: dict[str, np.ndarray], net: nn.Module, x: np.ndarray, image0: np.ndarray,
            image1: np.ndarray, tolerance: float = TOLERANCE, net64: nn.Module | None = None) -> ExportCheck:
    """Check one onnxruntime result ``graph`` against PyTorch's inference path ``net`` (eigh).

    ``net64``: the same network in float64 (default: a copy of ``net``), whose replay measures
    the float32 margins of the decisions (:func:`float32_margins`).
    """
    n = x.shape[1]
    own = torch_outputs(net, x, image0, image1)
    rep = torch_outputs(net, x, image0, image1, inject=graph)
    net64 = net64 if net64 is not None else copy.deepcopy(net).double()
    margins = float32_margins(rep, torch_outputs(net64, x, image0, image1, inject=graph))
    viol = decision_violation(graph, rep)
    ratio = {k: float((viol[k] / margins[k]).max()) for k in viol}
    chk = ExportCheck(
        n=n, kept=len(graph["kept"]), pruned1=len(graph["idx_prune1"]),
        kept_identical=bool(np.array_equal(graph["kept"], own["kept"])),
        kept_overlap=len(np.intersect1d(graph["kept"], own["kept"])),
        scores_max_diff=float(np.abs(graph["scores"] - own["scores"]).max()),
        E_max_diff=_e_diff(graph["E"], own["E"]),
        epi_max_rel_diff=_epi_rel(graph["epi"], own["epi"]),
        replay_scores_max_diff=float(np.abs(graph["scores"] - rep["scores"]).max()),
        replay_E_max_diff=_e_diff(graph["E"], rep["E"]),
        replay_epi_max_rel_diff=_epi_rel(graph["epi"], rep["epi"]),
        graph_epi_max_rel_diff=_epi_rel(graph["epi"], epipolar_distance(x[0, :, :2], x[0, :, 2:4], graph["E"])),
        decision_violation={k: float(v.max()) for k, v in viol.items()},
        decision_margin_ratio=ratio,
        decisions_identical={k: bool(np.array_equal(graph[k], own[k])) for k in (*DECISIONS, "kept")},
    )
    n1, n2 = n // 2, n // 2 // 2
    if chk.pruned1 != n1 or chk.kept != n2:
        chk.failures.append(f"N={n}: pruning kept {chk.pruned1} then {chk.kept}, expected {n1} then {n2}")
    for k, r in ratio.items():
        if not r <= 1.0:
            chk.failures.append(f"N={n}: {k} differs from PyTorch's choice by {r:.1f}x its float32 "
                                f"margin ({chk.decision_violation[k]:.2e} in score units)")
    if not chk.replay_scores_max_diff <= tolerance:
        chk.failures.append(f"N={n}: scores differ by {chk.replay_scores_max_diff:.2e} (> {tolerance:.0e})")
    if not chk.replay_E_max_diff <= tolerance:
        chk.failures.append(f"N={n}: E differs by {chk.replay_E_max_diff:.2e} (> {tolerance:.0e})")
    if not chk.graph_epi_max_rel_diff <= 1e-3:
        chk.failures.append(f"N={n}: the graph's epi differs from its E's by {chk.graph_epi_max_rel_diff:.2e}")
    return chk
