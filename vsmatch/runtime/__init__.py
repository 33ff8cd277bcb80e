"""Pruner backends: VSFormer in PyTorch or onnxruntime behind one interface.

A pruner is called as ``pruner(xn (N,4) float32, img0 (3,120,160) float32, img1, side=None)``
and returns a :class:`PrunerOutput`; ``pruner.side_inputs`` names the (N, k) side columns its
weights need (``vsmatch.side``; () for official weights, and then ``side`` is None). The backends are imported only when asked for, so that
``import vsmatch`` stays light and the ONNX backend runs without torch.

Backend "auto" (the default) runs float32 ``.safetensors`` weights on the CPU under onnxruntime
through the weightless graph (``onnx_backend.WEIGHTLESS_GRAPH``) when that graph was exported
with the weights' configuration, else under PyTorch (:func:`choose_backend`).  Its reason:
``import torch`` is most of a fresh process's wait for its first pose (docs/benchmarks.md),
and the two backends keep the same matches (tests/test_backend_auto.py).
"""
from __future__ import annotations

import importlib
import importlib.util
from pathlib import Path

from vsmatch.errors import InputError, VsmatchError, WeightsError
from vsmatch.runtime.base import MODEL_IMAGE_SHAPE, Pruner, PrunerOutput, checked_input, with_side
from vsmatch.runtime.onnx_backend import WEIGHTLESS_GRAPH, OnnxPruner
from vsmatch.runtime.precision import PRECISIONS, resolve_precision, weights_digest

__all__ = ["BACKENDS", "DEFAULT_WEIGHTS_FILE", "DEVICES", "MODEL_IMAGE_SHAPE", "Pruner", "PrunerOutput", "checked_input",
           "choose_backend", "get_pruner", "weights_digest", "with_side"]

BACKENDS = ("auto", "torch", "onnx")
DEVICES = ("cpu", "cuda")
# = vsmatch.model.DEFAULT_WEIGHTS (not imported from there: that module needs torch)
DEFAULT_WEIGHTS_FILE = Path(__file__).resolve().parent.parent / "weights" / "vsformer_default.safetensors"


def _load(module: str, name: str):
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        raise VsmatchError(f"backend {module} is not available: {exc}") from None
    return getattr(mod, name)


def choose_backend(weights: str = "default", device: str = "cpu", onnx: str | None = None,
                   precision: str = "auto") -> tuple[str, str]:
    """What backend "auto" runs: ("onnx" or "torch", the reason).

    onnx for an ONNX file (``onnx`` or ``weights`` ending in .onnx), and for ``.safetensors``
    weights on the CPU in float32 when onnxruntime is installed and the weightless graph exists
    (whether it fits the weights' configuration is checked when it is filled:
    :func:`get_pruner` falls back to torch when it does not); torch otherwise.
    """
    if onnx is not None or str(weights).endswith(".onnx"):
        return "onnx", "an ONNX graph was given"
    if device != "cpu":
        return "torch", f"device {device}"

    path = DEFAULT_WEIGHTS_FILE if str(weights) == "default" else Path(weights)
    if path.suffix != ".safetensors":
        return "torch", f"{path.name} is not a .safetensors file"
    if resolve_precision(precision, path, device).precision != "fp32":
        return "torch", "bfloat16 runs under PyTorch only"
    if importlib.util.find_spec("onnxruntime") is None:
        return "torch", "onnxruntime is not installed"

    if not WEIGHTLESS_GRAPH.is_file():
        return "torch", f"no weightless graph at {WEIGHTLESS_GRAPH}"
    return "onnx", "float32 on the CPU: onnxruntime starts without importing torch"


def get_pruner(backend: str = "auto", weights: str = "default", device: str = "cpu",
               onnx: str | None = None, precision: str = "auto", threads: int | None = None) -> Pruner:
    """A ready pruner; ``pruner.backend`` and ``pruner.backend_reason`` say what runs and why.

    backend "torch": ``TorchPruner(weights, device, precision=precision)`` with weights
    "default" (the shipped file) or a path (precision: ``vsmatch.runtime.precision``).
    backend "onnx": ``OnnxPruner(onnx)``, or ``OnnxPruner(weights)`` when that names a ``.onnx``
    file; with no graph given, the shipped weightless graph filled with ``weights`` (as "auto"
    runs it, but an unfitting file is an error, not a fall-back to torch); a weightless graph
    given with a weights file is filled with it.  It runs in float32 ("bf16" is refused).
    backend "auto": :func:`choose_backend`; ``.safetensors`` weights chosen for onnx run as
    ``OnnxPruner(WEIGHTLESS_GRAPH, weights=...)``, and under torch when they do not fit it.
    threads: onnxruntime's intra-op threads (None: its default, one per physical core); torch's
    are the process's (``torch.set_num_threads``, which batch and eval fix per call).  Both
    backends' float32 sums change in the last digits with the thread count.
    """
    if precision not in PRECISIONS:
        raise VsmatchError(f"unknown precision {precision!r}; choose from {', '.join(PRECISIONS)}")
    if backend not in BACKENDS:
        raise VsmatchError(f"unknown backend {backend!r}; choose from {', '.join(BACKENDS)}")
    if device not in DEVICES:
        raise VsmatchError(f"unknown device {device!r}; choose from {', '.join(DEVICES)}")
    reason = "requested"
    if backend == "auto":
        backend, reason = choose_backend(weights, device, onnx, precision)
        if backend == "onnx" and onnx is None and not str(weights).endswith(".onnx"):
            path = DEFAULT_WEIGHTS_FILE if str(weights) == "default" else Path(weights)
            try:
                pruner = OnnxPruner(WEIGHTLESS_GRAPH, weights=path, threads=threads)
            except WeightsError as exc:  # another configuration, or an unusable file
                backend, reason = "torch", f"the weightless graph does not fit: {exc}"
            except ImportError as exc:  # filling the graph needs the onnx package
                backend, reason = "torch", f"cannot fill the weightless graph: {exc}"
            else:
                pruner.backend, pruner.backend_reason = "onnx", reason
                return pruner
    pruner = _make(backend, weights, device, onnx, precision, threads)
    pruner.backend, pruner.backend_reason = backend, reason
    return pruner


def _make(backend: str, weights: str, device: str, onnx: str | None, precision: str,
          threads: int | None) -> Pruner:
    if backend == "torch":
        cls = _load("vsmatch.runtime.torch_backend", "TorchPruner")
        return cls(weights=weights, device=device, precision=precision)
    if precision == "bf16":
        raise InputError("--precision bf16 is for the torch backend; the ONNX graph runs in float32")
    cls = _load("vsmatch.runtime.onnx_backend", "OnnxPruner")
    if str(weights).endswith(".onnx") and onnx is None:
        return cls(weights, threads=threads)
    if onnx is None:  # no graph given: the shipped weightless graph, filled with these weights
        return cls(WEIGHTLESS_GRAPH, weights=DEFAULT_WEIGHTS_FILE if str(weights) == "default" else weights,
                   threads=threads)
    # A graph and a weights file: the graph must be weightless (fill_weightless says so if not).
    return cls(onnx, weights=None if str(weights) in ("default", str(onnx)) else weights, threads=threads)
