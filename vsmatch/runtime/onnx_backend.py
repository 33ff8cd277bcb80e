"""The onnxruntime pruner backend: the exported VSFormer graph, without PyTorch.

``OnnxPruner(path)(xn (N,4), img0 (3,120,160), img1, side=None) -> PrunerOutput`` gives what
:class:`vsmatch.runtime.torch_backend.TorchPruner` gives for the same weights (the graph is
made by ``vsmatch export-onnx``; see :mod:`vsmatch.export` for its inputs and outputs).

This module must never import torch (a test blocks the import): it uses numpy, onnxruntime
and the numpy half of :mod:`vsmatch.geometry`.

Loading: onnxruntime's graph optimisation (``ORT_ENABLE_ALL``) is most of a session's start-up
(the default graph's session took 1.3-1.7 s on an AMD EPYC, docs/benchmarks.md). Its result is
kept, as onnxruntime can write it, in :func:`optimised_graph_dir` under a key of the graph's
SHA-256, the onnxruntime version and the CPU (the optimised graph may use the CPU's layouts),
and later sessions load that file with optimisation off (0.25 s there; the same outputs). A cache that cannot be
written or read is skipped: the graph is then optimised at every start, as before.

Weights without a graph: :data:`WEIGHTLESS_GRAPH` is the network's graph with its parameters
as inputs named by their state-dict keys (``vsmatch export-onnx --weightless``).
``OnnxPruner(WEIGHTLESS_GRAPH, weights=FILE)`` fills them from a ``.safetensors`` file of the
same configuration (numpy, no torch) before optimising; the optimised graph is cached under a
key of both files, so later starts read only that.  This is what ``--backend auto`` runs.
"""
from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from vsmatch.errors import VsmatchError, WeightsError
from vsmatch.files import user_cache_dir, weights_digest
from vsmatch.geometry import epipolar_distance
from vsmatch.runtime.base import PrunerOutput, checked_input, with_side
from vsmatch.runtime.precision import cpu_description, cpu_flags

__all__ = ["OnnxPruner", "GRAPH_INPUTS", "REQUIRED_OUTPUTS", "WEIGHTLESS_GRAPH", "fill_weightless",
           "optimised_graph_dir"]

#: name -> (element type, shape); None is a dynamic dimension (the number of correspondences);
#: x has 4 + k columns for weights with k side inputs (metadata ``side_inputs``)
GRAPH_INPUTS: dict[str, tuple[str, tuple[int | None, ...]]] = {
    "x": ("tensor(float)", (1, None, 4)),
    "image0": ("tensor(float)", (1, 3, 120, 160)),
    "image1": ("tensor(float)", (1, 3, 120, 160)),
}
REQUIRED_OUTPUTS = ("scores", "E", "epi", "kept")
FORMAT = "vsmatch.vsformer-pruner"  # = vsmatch.export.FORMAT (not imported: export needs torch)
MIN_POINTS = 16  # = vsmatch.model.MIN_POINTS, unless the graph's metadata says otherwise
#: the default network's graph without weights (module docstring)
WEIGHTLESS_GRAPH = Path(__file__).resolve().parent.parent / "weights" / "vsformer_graph.onnx"


def optimised_graph_dir() -> Path | None:
    """Where optimised graphs are kept: ``$VSMATCH_CACHE_DIR/onnx`` when that is set (set
    empty: no cache), else ``$XDG_CACHE_HOME/vsmatch/onnx``, else ``~/.cache/vsmatch/onnx``."""
    return user_cache_dir("onnx")


def _optimised_graph_path(files: list[Path], ort_version: str) -> Path | None:
    """The cache file of the graph made from ``files`` (the graph, and the weights it is filled
    with) optimised by this onnxruntime on this CPU, or None."""
    folder = optimised_graph_dir()
    if folder is None:
        return None

    digests = "|".join(weights_digest(f) for f in files)
    cpu = cpu_description() + " " + " ".join(sorted(cpu_flags()))
    key = hashlib.sha256(f"{digests}|{ort_version}|{cpu}".encode()).hexdigest()[:32]
    return folder / f"{key}.onnx"


def fill_weightless(graph: str | os.PathLike, weights: str | os.PathLike) -> bytes:
    """The serialised graph of ``graph`` (parameters as inputs) with its parameters taken from
    the ``.safetensors`` file ``weights`` (as float32, the dtype the torch backend computes in).

    WeightsError when the weights' configuration differs from the one the graph was exported
    with, or a parameter is missing or has another shape.
    """
    import onnx
    from onnx import numpy_helper
    from safetensors import safe_open

    graph, weights = Path(graph), Path(weights)
    try:
        model = onnx.load(str(graph))
    except Exception as exc:
        raise WeightsError(f"cannot load ONNX graph {graph}: {_first_line(exc)}") from None
    meta = {p.key: p.value for p in model.metadata_props}
    if meta.get("weightless") != "1":
        raise WeightsError(f"ONNX graph {graph} holds its own weights, so {weights} cannot fill it "
                           "(give one of the two, or export the graph with --weightless)")
    try:
        fh_ctx = safe_open(str(weights), framework="np")
    except Exception as exc:
        raise WeightsError(f"cannot read weights {weights}: {_first_line(exc)}") from None
    with fh_ctx as fh:
        wmeta = fh.metadata() or {}
        try:
            same = json.loads(wmeta.get("config", "null")) == json.loads(meta.get("config", "{}"))
        except ValueError:
            same = False
        if not same:
            raise WeightsError(f"weights {weights} have another configuration than the graph {graph}")
        names = set(fh.keys())
        inputs = []
        for inp in model.graph.input:
            if inp.name in GRAPH_INPUTS:
                inputs.append(inp)
                continue
            if inp.name not in names:
                raise WeightsError(f"weights {weights} have no {inp.name!r} (graph {graph})")
            dtype = onnx.helper.tensor_dtype_to_np_dtype(inp.type.tensor_type.elem_type)
            a = np.ascontiguousarray(fh.get_tensor(inp.name).astype(dtype))
            want = tuple(d.dim_value for d in inp.type.tensor_type.shape.dim)
            if a.shape != want:
                raise WeightsError(f"weights {weights}: {inp.name} has shape {a.shape}, expected {want}")
            model.graph.initializer.append(numpy_helper.from_array(a, inp.name))
    del model.graph.input[:]
    model.graph.input.extend(inputs)
    meta.update(weights=str(weights), weights_sha256=weights_digest(weights), weightless_graph=graph.name)
    meta.pop("weightless", None)
    onnx.helper.set_model_props(model, meta)
    return model.SerializeToString()


def _input_difference(got: set[str], want: set[str]) -> str:
    """'no input 'x'; 2 other inputs: 'a', 'b'' -- short even for a graph of 500 inputs."""
    parts = []
    missing, extra = sorted(want - got), sorted(got - want)
    if missing:
        parts.append("no input " + ", ".join(map(repr, missing)))
    if extra:
        shown = ", ".join(map(repr, extra[:3])) + (", ..." if len(extra) > 3 else "")
        parts.append(f"{len(extra)} other input{'s' if len(extra) > 1 else ''}: {shown}")
    return "; ".join(parts) + f" (expected {', '.join(map(repr, sorted(want)))})"


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    line = text.splitlines()[0] if text else type(exc).__name__
    return line[:300]


class OnnxPruner:
    """VSFormer as an ONNX graph run by onnxruntime (CPU).

    path: a ``.onnx`` file written by ``vsmatch export-onnx``, or with ``weights`` (a
    ``.safetensors`` file) a weightless graph (:func:`fill_weightless`).  threads: intra-op
    threads (None: onnxruntime's default, one per physical core).  reuse_optimised: keep and
    reuse onnxruntime's optimised graph (module docstring; ``optimised_from_cache`` says whether
    this session came from it).  A missing, unreadable or foreign graph (or unfitting weights)
    raises WeightsError with a one-line message.
    """

    def __init__(self, path: str | os.PathLike, threads: int | None = None,
                 reuse_optimised: bool = True, weights: str | os.PathLike | None = None) -> None:
        p = Path(path)
        if not p.is_file():
            raise WeightsError(f"ONNX file not found: {p}")
        files = [p]
        if weights is not None:
            files.append(Path(weights))
            if not files[1].is_file():
                raise WeightsError(f"weights file not found: {files[1]}")
        try:
            import onnxruntime as ort
        except ModuleNotFoundError:
            raise VsmatchError("the onnx backend needs onnxruntime: pip install onnxruntime") from None
        self.path = p
        self.weights = files[1] if weights is not None else None
        self.optimised_from_cache = False
        cached = _optimised_graph_path(files, ort.__version__) if reuse_optimised else None
        if cached is not None and cached.is_file():
            try:
                self.session = ort.InferenceSession(str(cached), self._options(ort, threads, False),
                                                    providers=["CPUExecutionProvider"])
                self.optimised_from_cache = True
            except Exception:  # a damaged cache file: drop it and optimise again
                cached.unlink(missing_ok=True)
        if not self.optimised_from_cache:
            source = p if self.weights is None else fill_weightless(p, self.weights)
            self.session = self._optimise(ort, source, threads, cached)
        self.metadata: dict[str, str] = dict(self.session.get_modelmeta().custom_metadata_map)
        self.side_inputs: tuple[str, ...] = tuple(
            n for n in self.metadata.get("side_inputs", "").split(",") if n)
        try:
            self._check_signature()
        except WeightsError:
            if cached is not None:  # keep no optimised copy of a graph that cannot run
                cached.unlink(missing_ok=True)
            raise
        self.min_points = int(self.metadata.get("min_points", MIN_POINTS))
        self.precision, self.precision_reason = "fp32", "the ONNX graph runs in float32"
        # The exported weights (export metadata); the confidence model's network coefficients
        # belong to one weights file.
        self.weights_sha256 = self.metadata.get("weights_sha256") or None
        self.output_names = [o.name for o in self.session.get_outputs()]

    @staticmethod
    def _options(ort: Any, threads: int | None, optimise: bool) -> Any:
        so = ort.SessionOptions()
        so.graph_optimization_level = (ort.GraphOptimizationLevel.ORT_ENABLE_ALL if optimise
                                       else ort.GraphOptimizationLevel.ORT_DISABLE_ALL)
        so.log_severity_level = 3  # errors only: a CLI prints one line per failure
        # Threads that spin while they wait take the CPU from every other process of a small
        # shared machine (the torch backend's OMP_WAIT_POLICY=PASSIVE, vsmatch/__init__.py);
        # onnxruntime's spin too by default (docs/benchmarks.md: the cost of each setting).
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        if threads is not None:
            so.intra_op_num_threads = int(threads)
        return so

    def _optimise(self, ort: Any, graph: Path | bytes, threads: int | None, cached: Path | None) -> Any:
        """A session on ``graph`` (a file or a serialised model) optimised now; the optimised
        graph is stored at ``cached`` (atomically: written beside it under a temporary name,
        then renamed) when given."""
        so = self._options(ort, threads, optimise=True)
        tmp = None
        if cached is not None:
            try:
                cached.parent.mkdir(parents=True, exist_ok=True)
                fd, name = tempfile.mkstemp(prefix=cached.stem + ".", suffix=".tmp.onnx", dir=cached.parent)
                os.close(fd)
                tmp = Path(name)
                so.optimized_model_filepath = str(tmp)
            except OSError:
                tmp = None  # no cache here: optimise at every start
        try:
            session = ort.InferenceSession(graph if isinstance(graph, bytes) else str(graph), so,
                                           providers=["CPUExecutionProvider"])
        except Exception as exc:  # InvalidProtobuf, Fail, InvalidGraph, NoSuchFile ...
            if tmp is not None:
                tmp.unlink(missing_ok=True)
            raise WeightsError(f"cannot load ONNX graph {self.path}: {_first_line(exc)}") from None
        if tmp is not None:
            try:
                if tmp.stat().st_size > 0:
                    os.replace(tmp, cached)
                else:
                    tmp.unlink()
            except OSError:
                tmp.unlink(missing_ok=True)
        return session

    def _check_signature(self) -> None:
        """WeightsError unless the graph has the pruner's inputs and outputs."""
        p = self.path
        fmt = self.metadata.get("vsmatch_format")
        if fmt is not None and fmt != FORMAT:
            raise WeightsError(f"ONNX graph {p} is a {fmt!r} graph, not a vsmatch pruner ({FORMAT})")
        if self.metadata.get("weightless") == "1":
            raise WeightsError(f"ONNX graph {p} is weightless (its parameters are inputs): run it with "
                               "the weights to fill it, --weights FILE.safetensors")
        got = {i.name: i for i in self.session.get_inputs()}
        if set(got) != set(GRAPH_INPUTS):
            raise WeightsError(f"ONNX graph {p} does not fit the vsmatch pruner: "
                               f"{_input_difference(set(got), set(GRAPH_INPUTS))} (export it with "
                               "vsmatch export-onnx)")
        for name, (dtype, shape) in GRAPH_INPUTS.items():
            if name == "x":
                shape = (1, None, 4 + len(self.side_inputs))
            arg = got[name]
            ok = arg.type == dtype and len(arg.shape) == len(shape) and all(
                (want is None and not isinstance(have, int)) or have == want
                for have, want in zip(arg.shape, shape)
            )
            if not ok:
                want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
                raise WeightsError(
                    f"ONNX graph {p} does not fit the vsmatch pruner: input {name!r} is "
                    f"{arg.type} {list(arg.shape)}, expected float32 {want} (export it with "
                    "vsmatch export-onnx)"
                )
        outs = {o.name for o in self.session.get_outputs()}
        missing = [o for o in REQUIRED_OUTPUTS if o not in outs]
        if missing:
            raise WeightsError(f"ONNX graph {p} has no output {missing[0]!r} (outputs: {sorted(outs)})")

    @property
    def info(self) -> dict[str, Any]:
        """The graph's metadata (variant, weights, opset, ...) as written by the export."""
        d: dict[str, Any] = dict(self.metadata)
        if "config" in d:
            try:
                d["config"] = json.loads(d["config"])
            except ValueError:
                pass
        return d

    def run_graph(self, x: np.ndarray, image0: np.ndarray, image1: np.ndarray) -> dict[str, np.ndarray]:
        """Raw graph outputs by name; x (1, N, 4 + k), images (1, 3, 120, 160) float32."""
        feed = {"x": np.ascontiguousarray(x, np.float32),
                "image0": np.ascontiguousarray(image0, np.float32),
                "image1": np.ascontiguousarray(image1, np.float32)}
        try:
            res = self.session.run(None, feed)
        except Exception as exc:  # a runtime failure inside the graph is not user input
            raise VsmatchError(f"ONNX graph {self.path} failed to run: {_first_line(exc)}") from None
        return dict(zip(self.output_names, res))

    def __call__(self, xn: np.ndarray, img0: np.ndarray, img1: np.ndarray,
                 side: np.ndarray | None = None) -> PrunerOutput:
        xn, img0, img1 = checked_input(xn, img0, img1, self.min_points)
        n = xn.shape[0]
        xs = with_side(xn, side, self.side_inputs)
        r = self.run_graph(xs[None], img0[None], img1[None])
        E = np.asarray(r["E"], np.float64).reshape(3, 3)
        # float64 from E, as the torch backend does (the graph's own float32 epi agrees to
        # float32 rounding; the export check compares the two).
        epi = epipolar_distance(xn[:, :2], xn[:, 2:], E)
        return PrunerOutput(
            scores=np.asarray(r["scores"], np.float32).reshape(n),
            E=E,
            kept=np.asarray(r["kept"], np.int64).reshape(-1),
            epi=epi,
        )
