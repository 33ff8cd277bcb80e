"""The ONNX graph of the VSFormer pruner: the module that is traced (``PrunerGraph``) and the
passes run on the exported graph (reductions as MatMul, parameters as inputs, constant folding).
See :mod:`vsmatch.export` for what the graph computes and why these changes keep its arithmetic.
"""
from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from vsmatch.model.context import ContextFormer
from vsmatch.model.visual import CrossAttention

FORMAT = "vsmatch.vsformer-pruner"
FORMAT_VERSION = "1"
INPUT_NAMES = ("x", "image0", "image1")
OUTPUT_NAMES = ("scores", "E", "epi", "kept", "idx_prune1", "idx_prune2", "knn_it1", "knn_it2")
DECISIONS = ("knn_it1", "idx_prune1", "knn_it2", "idx_prune2")
#: The length-similarity attention in this many query slices (blocks.attention): each slice's
#: (h, N/8, N) scores stay in cache instead of one (h, N, N) tensor (64 MB at N = 2000).
QUERY_SLICES = 8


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

    Only the code paths change, never the weights: in-graph Jacobi eigen-solver, the
    length-similarity attention in ``QUERY_SLICES`` query slices, explicit-softmax
    cross-attention (see the module docstring).
    """
    net = copy.deepcopy(net).float().eval()
    net.eigen_solver = "jacobi"
    for m in net.modules():
        if isinstance(m, ContextFormer):
            m.transformer.fast = False
            m.transformer.query_slices = QUERY_SLICES
        elif isinstance(m, CrossAttention):
            m.fast = False
    return net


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
