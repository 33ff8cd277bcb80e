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

Modules: ``graph`` (the traced module and the graph passes), ``check`` (the self-check),
``exporter`` (``export_onnx``), ``request`` (the checks of a request, torch-free).

What the export changes (reference §8), all without changing the arithmetic:

* the eigen-solve runs in the graph: ``VSFormer.eigen_solver = "jacobi"`` (float64 cyclic
  Jacobi, ``geometry.smallest_eigenvector_jacobi``); ``torch.linalg.eigh`` has no ONNX operator;
* the length-similarity attention of the ContextFormers takes the plain path in
  ``graph.QUERY_SLICES`` query slices with bounds ``i * N // 8`` (the fast path's chunk loop runs
  over a size that depends on N; these bounds stay symbolic): the arithmetic of one whole
  (h, N, N) score tensor (bit-identical outputs on the shipped weights at N = 2000), 3-6 %
  faster under onnxruntime; the visual cross-attention takes the explicit softmax path (the
  exporter's SDPA translation takes 4-D inputs only);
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
import importlib

# Where each name lives.  They are imported on first use (PEP 562), so that
# ``vsmatch.export.request`` -- what ``vsmatch export-onnx`` checks before anything heavy
# loads -- can be imported without torch; everything else here needs torch.
_HOME = {
    **dict.fromkeys(("CHECK_SIZES", "TOLERANCE", "ExportCheck", "compare", "decision_violation",
                     "float32_margins", "sample_input", "torch_outputs"), "check"),
    **dict.fromkeys(("ExportReport", "export_onnx"), "exporter"),
    **dict.fromkeys(("FORMAT", "FORMAT_VERSION", "INPUT_NAMES", "OUTPUT_NAMES", "PrunerGraph", "export_ready",
                     "reductions_as_matmul", "tidy"), "graph"),
    **dict.fromkeys(("DEFAULT_OPSET", "OPSETS", "check_request"), "request"),
}
__all__ = sorted(_HOME)


def __getattr__(name: str):
    if name not in _HOME:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_HOME[name]}"), name)


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_HOME))
