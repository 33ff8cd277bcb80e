"""``export_onnx``: trace the pruner (``graph``), check the graph against PyTorch (``check``),
then write it atomically with its metadata. What the graph computes: :mod:`vsmatch.export`."""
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
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from vsmatch import __version__
from vsmatch.errors import InputError, VsmatchError
from vsmatch.export.check import CHECK_SIZES, TOLERANCE, ExportCheck, compare, sample_input
from vsmatch.export.graph import (FORMAT, FORMAT_VERSION, INPUT_NAMES, OUTPUT_NAMES, PrunerGraph, export_ready,
                                  parameters_as_inputs, reductions_as_matmul, tidy)
from vsmatch.export.request import DEFAULT_OPSET, check_request
from vsmatch.files import weights_digest
from vsmatch.geometry import JACOBI_SWEEPS
from vsmatch.model import DEFAULT_WEIGHTS, MIN_POINTS, load
from vsmatch.runtime.onnx_backend import OnnxPruner


#: N of the sample the graph is traced with (any N works: N is a symbolic dimension)
TRACE_N = 2000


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
    check_request(out, opset, check_sizes)
    net, label, sha = _load_net(weights)
    if weightless and not sha:
        raise InputError("a weightless export is checked with a weights file: pass --weights FILE")
    t0 = time.perf_counter()
    model = _trace(net, opset, TRACE_N, verbose, weightless=weightless)
    n_rewritten = reductions_as_matmul(model) if optimize else 0
    export_s = time.perf_counter() - t0

    cfg = getattr(net, "config", None)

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
