"""ONNX export of the VSFormer pruner: one self-contained graph, checked against PyTorch.

The graph (``vsmatch export-onnx``, :func:`export_onnx`) computes exactly what
:class:`vsmatch.runtime.torch_backend.TorchPruner` computes, for one pair:

    inputs   x (1, N, 4+k) float32 normalised correspondences [x1, y1, x2, y2], N dynamic (>= 16),
                                   then the k side columns of weights with ``side_inputs``
                                   (``vsmatch.side``; k = 0 for official weights; the graph's
                                   metadata ``side_inputs`` names them)
             image0, image1 (1, 3, 120, 160) float32, RGB 0-255 (``features.model_image``)
    outputs  scores (N) float32    per input: sigmoid(w2_mask) for the N2 kept by both prunings,
                                   sigmoid(w1_it2) for those dropped by the second pruning,
                                   sigmoid(w1_it1) for those dropped by the first
             E (3, 3) float32      e_hat (unit norm, sign arbitrary, no rank-2 projection)
             epi (N) float32       squared symmetric epipolar distance of every input under E
             kept (N2) int64       the N2 final correspondences, by decreasing score
             idx_prune1 (N1), idx_prune2 (N2), knn_it1 (N, 9), knn_it2 (N1, 6) int64
                                   the network's discrete decisions, so a check can replay
                                   them in PyTorch (``VSFormer(..., inject=...)``)
    with N1 = N // 2 and N2 = N1 // 2 computed from the real N at run time.

What the export changes (reference §8), all without changing the arithmetic:

* the eigen-solve runs in the graph: ``VSFormer.eigen_solver = "jacobi"`` (float64 cyclic
  Jacobi, ``geometry.smallest_eigenvector_jacobi``); ``torch.linalg.eigh`` has no ONNX operator;
* the length-similarity attention of the ContextFormers takes the unchunked path (the chunk
  loop is a Python loop over a size that depends on N) and the visual cross-attention the
  explicit softmax path (the exporter's SDPA translation takes 4-D inputs only);
* after export, point-axis means and sums (every InstanceNorm: 160 reductions) are rewritten
  as MatMul with a ones row: ONNX Runtime's ReduceMean over a leading axis was ~10x slower
  than a GEMV (:func:`reductions_as_matmul`).

The export checks itself before the file appears (written to a temporary file, then renamed):
onnxruntime runs the graph on a synthetic pair at each size of ``check_sizes``; PyTorch runs the
real inference path (``eigh``) once with its own decisions and once with the graph's discrete
decisions injected.  Gates: the pruning sizes follow N; every graph decision is one PyTorch
would make up to float32 score margins (:func:`decision_violation`); with the decisions
replayed, scores and E (up to sign) agree within ``tolerance``.  The own-decision differences
are reported too (they are what a user sees; near-ties of random weights can flip a decision).
"""
from __future__ import annotations

import contextlib
import copy
import io
import json
import logging
import os
import tempfile
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from vsmatch.errors import InputError, VsmatchError
from vsmatch.geometry import JACOBI_SWEEPS, epipolar_distance

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "INPUT_NAMES",
    "OUTPUT_NAMES",
    "DEFAULT_OPSET",
    "PrunerGraph",
    "export_ready",
    "sample_input",
    "torch_outputs",
    "decision_violation",
    "float32_margins",
    "compare",
    "reductions_as_matmul",
    "ExportCheck",
    "ExportReport",
    "export_onnx",
]

FORMAT = "vsmatch.vsformer-pruner"
FORMAT_VERSION = "1"
INPUT_NAMES = ("x", "image0", "image1")
OUTPUT_NAMES = ("scores", "E", "epi", "kept", "idx_prune1", "idx_prune2", "knn_it1", "knn_it2")
DECISIONS = ("knn_it1", "idx_prune1", "knn_it2", "idx_prune2")
DEFAULT_OPSET = 18
OPSETS = range(18, 24)  # what torch 2.13's exporter writes and onnxruntime 1.32 runs
CHECK_SIZES = (2000, 1500)
#: N of the sample the graph is traced with (any N works: N is a symbolic dimension)
TRACE_N = 2000
#: max |difference| of scores and of E (up to sign) with the graph's decisions replayed
TOLERANCE = 1e-3


# ----------------------------------------------------------------------------- the graph


def graph_outputs(out: dict[str, Any]) -> tuple[Tensor, ...]:
    """The graph's outputs (``OUTPUT_NAMES``) from a batch-1 ``VSFormer`` output dict.

    Same definitions as ``torch_backend.scores_from_output``: the deepest stage's sigmoid per
    input, ``kept`` by decreasing sigmoid(w2_mask).  ``topk`` over all N2 is the sort: ONNX
    TopK puts equal values in index order, as the stable argsort of the torch backend does.
    """
    _, w1_1, _, w1_2, w2m = out["logits"]
    idx1, idx2o = out["idx_prune1"], out["idx_prune2_orig"]
    p2 = torch.sigmoid(w2m)
    s = torch.sigmoid(w1_1).scatter(1, idx1, torch.sigmoid(w1_2)).scatter(1, idx2o, p2)
    order = p2.topk(p2.shape[1], dim=1, sorted=True)[1]
    kept = torch.gather(idx2o, 1, order)
    return (
        s[0],
        out["e_hat"][0].reshape(3, 3),
        out["y_hat"][0],
        kept[0],
        idx1[0],
        out["idx_prune2"][0],
        out["knn_it1"][0],
        out["knn_it2"][0],
    )


class PrunerGraph(nn.Module):
    """``VSFormer`` -> the exported function: (x (1, N, 4 + k), image0, image1) -> ``OUTPUT_NAMES``."""

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, x: Tensor, image0: Tensor, image1: Tensor) -> tuple[Tensor, ...]:
        return graph_outputs(self.net(x, image0, image1))


def export_ready(net: nn.Module) -> nn.Module:
    """A copy of ``net`` (float32, eval) whose forward traces to a static ONNX graph.

    Only the code paths change, never the weights: in-graph Jacobi eigen-solver, unchunked
    length-similarity attention, explicit-softmax cross-attention (see the module docstring).
    """
    from vsmatch.model.context import ContextFormer
    from vsmatch.model.visual import CrossAttention

    net = copy.deepcopy(net).float().eval()
    net.eigen_solver = "jacobi"
    for m in net.modules():
        if isinstance(m, ContextFormer):
            m.transformer.fast = False
        elif isinstance(m, CrossAttention):
            m.fast = False
    return net


# ----------------------------------------------------------------------------- check inputs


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
        from vsmatch.side import side_array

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


# ----------------------------------------------------------------------------- graph passes


def reductions_as_matmul(model: Any) -> int:
    """Rewrite ReduceMean / ReduceSum over the leading point axes as MatMul with a ones row.

    A reduction of x (1, d1..dj, r...) over axes 1..j (the InstanceNorm pattern: the point axis,
    or points x neighbours) with static trailing dims r becomes Reshape to (1, M, R), MatMul of
    a (1, M) ones row (one per distinct M) and, for a mean, a multiplication by 1 / M; then a
    Reshape to the reduction's output shape.  Same sums in another order (float32 rounding).
    Returns the number of rewritten nodes.  ``model`` (onnx.ModelProto) is changed in place.
    """
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    g = model.graph
    shapes: dict[str, list] = {}
    for vi in list(g.value_info) + list(g.input) + list(g.output):
        t = vi.type.tensor_type
        if t.HasField("shape"):
            shapes[vi.name] = [d.dim_value if d.HasField("dim_value") else (d.dim_param or None) for d in t.shape.dim]
    consts: dict[str, np.ndarray] = {i.name: numpy_helper.to_array(i) for i in g.initializer if len(i.dims) <= 1}
    for nd in g.node:
        if nd.op_type == "Constant" and nd.attribute and nd.attribute[0].name == "value":
            consts[nd.output[0]] = numpy_helper.to_array(nd.attribute[0].t)
    elem = {vi.name: vi.type.tensor_type.elem_type for vi in list(g.value_info) + list(g.input)}

    new_nodes: list = []
    extra_init: list = []
    ones_rows: dict[tuple, tuple[str, str]] = {}
    count = 0
    uid = 0

    def name(stem: str) -> str:
        nonlocal uid
        uid += 1
        return f"vsmatch_rm_{stem}_{uid}"

    for nd in g.node:
        if nd.op_type not in ("ReduceMean", "ReduceSum") or len(nd.input) < 2:
            new_nodes.append(nd)
            continue
        xs = shapes.get(nd.input[0])
        axes = consts.get(nd.input[1])
        attrs = {a.name: helper.get_attribute_value(a) for a in nd.attribute}
        keep = int(attrs.get("keepdims", 1))
        ok = (xs is not None and axes is not None and elem.get(nd.input[0]) == TensorProto.FLOAT
              and len(xs) >= 3 and xs[0] == 1)
        if ok:
            r = len(xs)
            ax = sorted(int(a) % r for a in np.atleast_1d(axes))
            j = ax[-1]
            rest = xs[j + 1:]
            ok = ax == list(range(1, j + 1)) and len(rest) > 0 and all(isinstance(d, int) and d > 0 for d in rest)
        if not ok:
            new_nodes.append(nd)
            continue
        R = int(np.prod(rest))
        key = tuple(xs[1:j + 1])
        x_in = nd.input[0]
        shape3 = name("shape3")
        extra_init.append(numpy_helper.from_array(np.array([1, -1, R], np.int64), shape3))
        flat = name("flat")
        new_nodes.append(helper.make_node("Reshape", [x_in, shape3], [flat], name=name("reshape")))
        if key not in ones_rows:
            # ones row (1, M) and 1/M, from the runtime shape: M is the product of point axes.
            shp, m_, ones, inv = name("shape"), name("m"), name("ones"), name("inv")
            one_f = name("one")
            extra_init.append(numpy_helper.from_array(np.array([1.0], np.float32), one_f))
            one_i = name("one_i")
            extra_init.append(numpy_helper.from_array(np.array([1], np.int64), one_i))
            row_shape, m_f = name("row_shape"), name("m_f")
            new_nodes += [
                helper.make_node("Shape", [flat], [shp], start=1, end=2, name=name("shape_n")),
                helper.make_node("Concat", [one_i, shp], [row_shape], axis=0, name=name("concat")),
                helper.make_node("Expand", [one_f, row_shape], [ones], name=name("expand")),
                helper.make_node("Cast", [shp], [m_f], to=TensorProto.FLOAT, name=name("cast")),
                helper.make_node("Reciprocal", [m_f], [inv], name=name("recip")),
            ]
            ones_rows[key] = (ones, inv)
        ones, inv = ones_rows[key]
        summed = name("sum")
        new_nodes.append(helper.make_node("MatMul", [ones, flat], [summed], name=name("matmul")))  # (1, 1, R)
        if nd.op_type == "ReduceMean":
            scaled = name("mean")
            new_nodes.append(helper.make_node("Mul", [summed, inv], [scaled], name=name("scale")))
            summed = scaled
        out_shape = [1] + ([1] * j if keep else []) + list(rest)
        oshape = name("oshape")
        extra_init.append(numpy_helper.from_array(np.array(out_shape, np.int64), oshape))
        new_nodes.append(helper.make_node("Reshape", [summed, oshape], [nd.output[0]], name=name("out")))
        count += 1
    if count:
        del g.node[:]
        g.node.extend(new_nodes)
        g.initializer.extend(extra_init)
        onnx.checker.check_model(model)
    return count


# ----------------------------------------------------------------------------- export


@dataclass
class ExportReport:
    path: str
    size_bytes: int
    opset: int
    variant: str
    weights: str
    export_seconds: float
    rewritten_reductions: int
    checks: list[ExportCheck]

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["checks"] = [asdict(c) for c in self.checks]
        return d


def _load_net(weights: str | Path | nn.Module) -> tuple[nn.Module, str, str]:
    """(net, label, sha256 of the file or '')."""
    from vsmatch.model import DEFAULT_WEIGHTS, load
    from vsmatch.runtime import weights_digest

    if isinstance(weights, nn.Module):
        return weights.float().eval(), "<in-memory VSFormer>", ""
    net = load(weights)  # WeightsError (one line) for a missing or unusable file
    path = DEFAULT_WEIGHTS if str(weights) == "default" else Path(weights)
    return net.float().eval(), str(weights), weights_digest(path)


@contextlib.contextmanager
def _quiet_exporter(verbose: bool):
    """The dynamo exporter prints progress and warns about torchvision; keep a CLI quiet."""
    if verbose:
        yield
        return
    loggers = [logging.getLogger(n) for n in ("torch.onnx", "torch.export", "torch._dynamo", "onnxscript")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.ERROR)
    sink = io.StringIO()
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(sink), contextlib.redirect_stderr(sink):
            warnings.simplefilter("ignore")
            yield
    finally:
        for lg, lv in zip(loggers, levels):
            lg.setLevel(lv)


def _side_inputs(net: nn.Module) -> tuple[str, ...]:
    cfg = getattr(net, "config", None)
    return tuple(getattr(cfg, "side_inputs", ()))


def parameters_as_inputs(model: Any, keys: set[str]) -> int:
    """Turn the initializers of ``model`` (an ``onnx_ir.Model`` fresh from the exporter) that
    hold the state-dict entries ``keys`` (named ``net.KEY`` there) into graph inputs named KEY;
    returns how many.  Done before :func:`tidy` so that constant folding leaves every computation
    on a parameter in the graph: the weightless graph then takes any weights of its configuration,
    and onnxruntime folds those computations itself when it optimises the filled graph."""
    g = model.graph
    moved = 0
    for name in list(g.initializers):
        key = name.removeprefix("net.")
        if name.startswith("net.") and key in keys:
            value = g.initializers.pop(name)
            value.const_value = None
            value.name = key
            g.inputs.append(value)
            moved += 1
    return moved


def _trace(net: nn.Module, opset: int, sample_n: int, verbose: bool, weightless: bool = False) -> Any:
    """torch.onnx.export (dynamo) of ``PrunerGraph(export_ready(net))`` -> onnx.ModelProto
    (``weightless``: the parameters as inputs, :func:`parameters_as_inputs`)."""
    x, i0, i1 = sample_input(sample_n, side_inputs=_side_inputs(net))
    graph = PrunerGraph(export_ready(net)).eval()
    dim_n = torch.export.Dim("N", min=16)
    try:
        with _quiet_exporter(verbose), torch.inference_mode(False), torch.no_grad():
            prog = torch.onnx.export(
                graph, (torch.from_numpy(x), torch.from_numpy(i0), torch.from_numpy(i1)), None,
                dynamo=True, opset_version=opset, input_names=list(INPUT_NAMES),
                output_names=list(OUTPUT_NAMES), external_data=False, optimize=False,
                dynamic_shapes={"x": {1: dim_n}, "image0": None, "image1": None},
            )
            if weightless:
                parameters_as_inputs(prog.model, set(net.state_dict()))
            tidy(prog.model)
    except Exception as exc:  # the exporter raises many types; the message is what matters
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise VsmatchError(f"ONNX export failed ({type(exc).__name__}): {first[:300]}") from exc
    return prog.model_proto


def tidy(model: Any) -> None:
    """The exporter's ``optimize=True`` without onnxscript's pattern rewriter; ``model`` is an
    ``onnx_ir.Model``, changed in place.

    Inlining, constant folding (twice, as onnxscript's optimiser does), dead-node removal,
    constants lifted to initializers, deduplication and common subexpressions: what makes the
    file small and standard. The rewriter's pattern matching was two thirds of an export of this
    graph (394 of 599 profiled seconds on an AMD EPYC: 623,194 match attempts over its
    5,000-odd nodes) for a graph that onnxruntime's own ``ORT_ENABLE_ALL`` fusions then run at
    the same speed with bit-identical outputs (808.6 vs 804.0 ms at N = 2000, one thread).
    """
    import onnx_ir.passes.common as common
    from onnx_ir.passes import PassManager, Sequential
    from onnxscript.optimizer import _constant_folding as cf  # the pass optimize_ir runs

    fold = cf.FoldConstantsPass(shape_inference=True, input_size_limit=cf.DEFAULT_CONSTANT_FOLD_INPUT_SIZE_LIMIT,
                                output_size_limit=cf.DEFAULT_CONSTANT_FOLD_OUTPUT_SIZE_LIMIT)
    Sequential(
        common.InlinePass(),
        PassManager([fold, common.RemoveUnusedNodesPass(),
                     common.RemoveUnusedFunctionsPass(), common.RemoveUnusedOpsetsPass()],
                    steps=2, early_stop=True),
        common.RemoveUnusedNodesPass(),
        common.LiftConstantsToInitializersPass(lift_all_constants=True, size_limit=0),
        common.LiftSubgraphInitializersToMainGraphPass(),
        common.DeduplicateInitializersPass(),
        common.CommonSubexpressionEliminationPass(),
        common.OutputFixPass(),
        common.NameFixPass(),
    )(model)


def export_onnx(
    weights: str | Path | nn.Module = "default",
    out: str | Path = "vsformer.onnx",
    opset: int = DEFAULT_OPSET,
    check_sizes: tuple[int, ...] = CHECK_SIZES,
    tolerance: float = TOLERANCE,
    optimize: bool = True,
    verbose: bool = False,
    weightless: bool = False,
) -> ExportReport:
    """Export the pruner with ``weights`` to ``out`` and check it (see the module docstring).

    ``weightless``: the graph without its parameters (inputs named by their state-dict keys,
    ``vsmatch.runtime.onnx_backend.fill_weightless``), checked filled with ``weights`` (a
    ``.safetensors`` file or "default"); ``vsmatch/weights/vsformer_graph.onnx`` is this graph
    of the default weights' configuration.

    Raises WeightsError for unusable weights, InputError for a bad ``out``/``opset``, and
    VsmatchError when the export or its check fails (``out`` is then left untouched).
    """
    import onnx

    out = Path(out)
    if opset not in OPSETS:
        raise InputError(f"--opset {opset} is not supported; choose {OPSETS.start}..{OPSETS.stop - 1}")
    if out.suffix != ".onnx":
        raise InputError(f"output file must end in .onnx, got {out}")
    if not out.parent.is_dir():
        raise InputError(f"output folder does not exist: {out.parent}")
    if not check_sizes:
        raise InputError("the export check needs at least one sample size")
    from vsmatch.model import MIN_POINTS

    if min(check_sizes) < MIN_POINTS:
        raise InputError(f"check sizes must be >= {MIN_POINTS}")
    net, label, sha = _load_net(weights)
    if weightless and not sha:
        raise InputError("a weightless export is checked with a weights file: pass --weights FILE")
    t0 = time.perf_counter()
    model = _trace(net, opset, TRACE_N, verbose, weightless=weightless)
    n_rewritten = reductions_as_matmul(model) if optimize else 0
    export_s = time.perf_counter() - t0

    cfg = getattr(net, "config", None)
    from vsmatch import __version__

    meta = {
        "vsmatch_format": FORMAT,
        "vsmatch_format_version": FORMAT_VERSION,
        "vsmatch_version": __version__,
        "variant": getattr(cfg, "variant", "default"),
        "config": cfg.to_json() if cfg is not None else "",
        "weights": label,
        "weights_sha256": sha,
        "min_points": str(MIN_POINTS),
        "side_inputs": ",".join(_side_inputs(net)),
        "image_size": json.dumps(list(getattr(cfg, "image_size", (120, 160)))),
        "eigen_solver": f"jacobi (float64, {JACOBI_SWEEPS} cyclic sweeps)",
        "opset": str(opset),
        "exported_with": f"torch {torch.__version__}, onnx {onnx.__version__}",
        "outputs": ",".join(OUTPUT_NAMES),
    }
    if weightless:  # the graph holds no weights: fill_weightless records the ones it is given
        meta.update(weights="", weights_sha256="", weightless="1")
    # The exporter annotates every node with its Python stack trace and FX node (a third of
    # the file, and local paths); a deployed graph needs none of it.
    for nd in model.graph.node:
        del nd.metadata_props[:]
        nd.doc_string = ""
    onnx.helper.set_model_props(model, meta)
    model.doc_string = "vsmatch VSFormer pruner: (x (1,N,4+k side columns), image0, image1 (1,3,120,160) RGB 0-255) -> scores, E, epi, kept"
    onnx.checker.check_model(model)

    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=f".{out.name}.", suffix=".tmp")
    os.close(fd)
    try:
        onnx.save_model(model, tmp)
        from vsmatch.runtime.onnx_backend import OnnxPruner

        from vsmatch.model import DEFAULT_WEIGHTS

        filled_with = None
        if weightless:
            filled_with = DEFAULT_WEIGHTS if str(weights) == "default" else Path(weights)
        sess = OnnxPruner(tmp, reuse_optimised=False, weights=filled_with)  # a check, not a graph to keep
        checks = []
        net64 = copy.deepcopy(net).double()
        for n in check_sizes:
            x, i0, i1 = sample_input(n, seed=1, side_inputs=_side_inputs(net))
            checks.append(compare(sess.run_graph(x, i0, i1), net, x, i0, i1, tolerance=tolerance,
                                  net64=net64))
        failures = [f for c in checks for f in c.failures]
        if failures:
            raise VsmatchError("ONNX export check failed: " + "; ".join(failures))
        os.chmod(tmp, 0o644)
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return ExportReport(
        path=str(out), size_bytes=out.stat().st_size, opset=opset, variant=meta["variant"],
        weights=label, export_seconds=export_s, rewritten_reductions=n_rewritten, checks=checks,
    )
