"""Milliseconds per pair of the pruner: onnxruntime against PyTorch, same weights, same process.

    python bench/onnx_speed.py [--weights default|FILE] [--onnx FILE] [--sizes 500,1000,2000]
                               [--repeats 5] [--threads 2]

Both backends run their real per-pair call (``OnnxPruner`` / ``TorchPruner``: numpy in,
``PrunerOutput`` out) on the same synthetic pair (``vsmatch.export.sample_input``) at each N;
one warm-up call each, then ``--repeats`` calls alternating between the two, and the median is
reported.  Without ``--onnx`` the weights are exported to a temporary graph first (about two
minutes here; that graph was checked against PyTorch by the export).  Both get ``--threads``
intra-op threads.  It also times the start of each backend: ``TorchPruner`` (torch already
imported) and ``OnnxPruner`` twice on a fresh optimised-graph cache (the first start optimises
and stores the graph, the second loads it; ``vsmatch.runtime.onnx_backend``).  Prints a table
and ends with one JSON line.  Set LD_PRELOAD=libtcmalloc or
THP_MEM_ALLOC_ENABLE=1 before running to see the allocator effect on PyTorch described in
../shared/design.md (the JSON records both).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from vsmatch.errors import VsmatchError  # noqa: E402
from vsmatch.export import export_onnx, sample_input  # noqa: E402
from vsmatch.runtime.onnx_backend import OnnxPruner  # noqa: E402
from vsmatch.runtime.torch_backend import TorchPruner  # noqa: E402


def _ms(fn, *args) -> float:
    t = time.perf_counter()
    fn(*args)
    return (time.perf_counter() - t) * 1e3


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", default="default", help="'default' or a .safetensors/.pth file")
    ap.add_argument("--onnx", default=None, help="an exported graph of the same weights (else export now)")
    ap.add_argument("--sizes", default="500,1000,2000")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    args = ap.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",")]
    torch.set_num_threads(args.threads)
    try:
        t = time.perf_counter()
        torch_pruner = TorchPruner(args.weights)
        load_s = {"torch_pruner": time.perf_counter() - t}
        tmpdir = None
        onnx_path = args.onnx
        if onnx_path is None:
            tmpdir = tempfile.TemporaryDirectory(prefix="vsmatch-bench-")
            onnx_path = str(Path(tmpdir.name) / "vsformer.onnx")
            t = time.perf_counter()
            export_onnx(args.weights, onnx_path, check_sizes=(max(sizes),))
            print(f"exported {onnx_path} in {time.perf_counter() - t:.0f} s", file=sys.stderr)
        before = os.environ.get("VSMATCH_CACHE_DIR")
        with tempfile.TemporaryDirectory(prefix="vsmatch-bench-cache-") as cache:
            os.environ["VSMATCH_CACHE_DIR"] = cache  # fresh: the first start optimises
            for name in ("onnx_first_start", "onnx_cached_start"):
                t = time.perf_counter()
                onnx_pruner = OnnxPruner(onnx_path, threads=args.threads)
                load_s[name] = time.perf_counter() - t
            assert onnx_pruner.optimised_from_cache
        if before is None:
            del os.environ["VSMATCH_CACHE_DIR"]
        else:
            os.environ["VSMATCH_CACHE_DIR"] = before
    except VsmatchError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    onnx_bytes = Path(onnx_path).stat().st_size

    rows = []
    print(f"{'N':>6} {'torch ms':>10} {'onnx ms':>10} {'torch/onnx':>11}")
    for n in sizes:
        x, i0, i1 = sample_input(n)
        call = (x[0], i0[0], i1[0])
        _ms(torch_pruner, *call)
        _ms(onnx_pruner, *call)
        t_torch, t_onnx = [], []
        for _ in range(args.repeats):
            t_torch.append(_ms(torch_pruner, *call))
            t_onnx.append(_ms(onnx_pruner, *call))
        mt, mo = statistics.median(t_torch), statistics.median(t_onnx)
        rows.append({"n": n, "torch_ms": round(mt, 1), "onnx_ms": round(mo, 1),
                     "torch_over_onnx": round(mt / mo, 2),
                     "torch_ms_all": [round(v, 1) for v in t_torch],
                     "onnx_ms_all": [round(v, 1) for v in t_onnx]})
        print(f"{n:>6} {mt:>10.1f} {mo:>10.1f} {mt / mo:>10.2f}x")
    print("start (s): " + ", ".join(f"{k} {v:.3f}" for k, v in load_s.items())
          + f"; the cached start is {load_s['onnx_first_start'] / load_s['onnx_cached_start']:.1f}x faster")
    if tmpdir is not None:
        tmpdir.cleanup()
    import onnxruntime

    print(json.dumps({
        "bench": "onnx_speed", "weights": args.weights, "onnx_bytes": onnx_bytes,
        "threads": args.threads, "repeats": args.repeats, "torch": torch.__version__,
        "onnxruntime": onnxruntime.__version__, "ld_preload": os.environ.get("LD_PRELOAD", ""),
        "thp_mem_alloc_enable": os.environ.get("THP_MEM_ALLOC_ENABLE", ""), "rows": rows,
        "start_s": {k: round(v, 3) for k, v in load_s.items()},
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())
