"""VSFormer inference speed: ms per pair, peak memory, FLOPs, speed-up over the plain path.

    python bench/model_speed.py [--sizes 500,1000,2000,4000] [--threads T] [--repeats R]
                                [--variant default|light] [--allocator mallopt|tcmalloc|system]
                                [--omp-wait passive|active] [--no-reference]

For every N it runs, each in a fresh worker process (so the peak RSS belongs to that
configuration alone), one pair (batch 1, float32, eval, ``torch.inference_mode``) with

* ``fast``: the network as shipped (folded eval BatchNorm, per-point edge projections,
  query-chunked length-similarity attention, SDPA), and
* ``reference``: the same layers written plainly (``VSFormer.set_fast(False)``: BatchNorm
  after every norm, the (n, k, 2C) edge tensor, full (B, h, n, n) attention matrices),

and prints the median and minimum wall time per pair, the process CPU time per pair (all
threads), the peak RSS, the model's GFLOP per pair (matrix products and convolutions, counted
with ``torch.utils.flop_counter`` with attention in its matmul form) and the GFLOP/s achieved
per second of wall time (the JSON also has them per CPU-second).  The
official code, patched only to run on a CPU, takes about 8 s per pair at N = 2000 on this
2-core machine (``../shared/design.md``); that figure is quoted, not re-measured (no official
code is vendored here).  The last line is one JSON object with every figure.

Environment (set before torch loads, and reported):
* allocator: ``mallopt`` (default) raises glibc's mmap/trim thresholds in-process
  (``vsmatch.runtime.torch_backend.tune_malloc``, what TorchPruner does); ``tcmalloc``
  re-executes the worker with ``LD_PRELOAD`` of Debian's libtcmalloc_minimal.so.4
  (``apt-get install libtcmalloc-minimal4``); ``system`` leaves glibc alone.
* OpenMP wait policy: ``passive`` (default).  On this shared machine two spinning OpenMP
  threads competing with other processes were measured 25x slower than one thread; passive
  waiting removes that without costing anything measurable when the machine is idle.
Allocator and scheduler effects are large and erratic here: read medians, and compare
figures only within one run.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TCMALLOC = "/usr/lib/x86_64-linux-gnu/libtcmalloc_minimal.so.4"
OFFICIAL_MS_N2000 = 8000.0  # design.md: official code patched for CPU, N = 2000, batch 1


def _worker(args: argparse.Namespace) -> None:
    """One (N, path) configuration; prints one JSON line."""
    import resource

    import torch

    if args.allocator == "mallopt":
        from vsmatch.runtime.torch_backend import tune_malloc

        tune_malloc()
    if args.threads:
        torch.set_num_threads(args.threads)
    from vsmatch.model import VSFormer, VSFormerConfig

    torch.manual_seed(0)
    net = VSFormer(VSFormerConfig(variant=args.variant)).eval().set_fast(args.path == "fast")
    N = args.n
    g = torch.Generator().manual_seed(N)
    x = torch.rand(1, 1, N, 4, generator=g) - 0.5
    img1 = (torch.rand(1, 3, 120, 160, generator=g) * 255).round()
    img2 = (torch.rand(1, 3, 120, 160, generator=g) * 255).round()
    wall, cpu = [], []
    with torch.inference_mode():
        net(x, img1, img2)  # warm-up: allocator, oneDNN primitives
        for _ in range(args.repeats):
            t0, c0 = time.perf_counter(), time.process_time()
            net(x, img1, img2)
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    gflop = None
    if args.path == "fast":
        from torch.nn.attention import SDPBackend, sdpa_kernel
        from torch.utils.flop_counter import FlopCounterMode

        counter = FlopCounterMode(display=False)
        with torch.inference_mode(), sdpa_kernel(SDPBackend.MATH), counter:
            net(x, img1, img2)
        gflop = counter.get_total_flops() / 1e9
    print(json.dumps({
        "N": N, "path": args.path, "threads": torch.get_num_threads(),
        "ms_median": 1e3 * statistics.median(wall), "ms_min": 1e3 * min(wall),
        "cpu_ms_median": 1e3 * statistics.median(cpu), "peak_rss_mb": rss_mb, "gflop": gflop,
    }))


def _run_worker(args: argparse.Namespace, n: int, path: str) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env["OMP_WAIT_POLICY"] = args.omp_wait.upper()
    if args.allocator == "tcmalloc":
        env["LD_PRELOAD"] = TCMALLOC
    repeats = args.repeats if path == "fast" or n <= 2000 else max(2, args.repeats // 2)
    cmd = [
        sys.executable, __file__, "--worker", "--n", str(n), "--path", path, "--variant", args.variant,
        "--repeats", str(repeats), "--allocator", args.allocator, "--threads", str(args.threads or 0),
    ]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"worker N={n} {path} failed:\n{r.stderr}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", default="500,1000,2000,4000")
    p.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch default)")
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--variant", choices=["default", "light"], default="default")
    p.add_argument("--allocator", choices=["mallopt", "tcmalloc", "system"], default="mallopt")
    p.add_argument("--omp-wait", choices=["passive", "active"], default="passive")
    p.add_argument("--no-reference", action="store_true", help="skip the plain reference path")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--n", type=int, help=argparse.SUPPRESS)
    p.add_argument("--path", choices=["fast", "reference"], help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker:
        _worker(args)
        return
    if args.allocator == "tcmalloc" and not Path(TCMALLOC).is_file():
        raise SystemExit(f"{TCMALLOC} not found: apt-get install libtcmalloc-minimal4, or use --allocator mallopt")

    sizes = [int(s) for s in args.sizes.split(",")]
    load = os.getloadavg()[0]
    cores = os.cpu_count() or 1
    print(f"VSFormer ({args.variant}) inference, batch 1, float32, eval; allocator {args.allocator}, "
          f"OMP_WAIT_POLICY={args.omp_wait}; {cores} CPUs, load average {load:.1f} at start")
    if load > cores:
        print(f"note: the machine is busy (load {load:.1f} > {cores} CPUs): wall times include waiting; "
              "the CPU-time column is the steadier figure")
    header = (f"{'N':>5} {'fast ms (median/min)':>21} {'CPU ms':>7} {'RSS MB':>7} {'GFLOP':>6} {'GFLOP/s':>8}"
              + ("" if args.no_reference else f" {'reference ms':>13} {'CPU ms':>7} {'RSS MB':>7} {'speed-up':>8} {'(CPU)':>8}"))
    print(header)
    rows = []
    for n in sizes:
        fast = _run_worker(args, n, "fast")
        row = {
            "N": n, "threads": fast["threads"], "ms_per_pair": round(fast["ms_median"], 1),
            "ms_min": round(fast["ms_min"], 1), "cpu_ms_per_pair": round(fast["cpu_ms_median"], 1),
            "peak_rss_mb": round(fast["peak_rss_mb"], 1), "gflop": round(fast["gflop"], 2),
            "gflop_per_s": round(fast["gflop"] / (fast["ms_median"] / 1e3), 1),
            "gflop_per_cpu_s": round(fast["gflop"] / (fast["cpu_ms_median"] / 1e3), 1),
        }
        line = (f"{n:>5} {fast['ms_median']:>10.1f} /{fast['ms_min']:>8.1f} {fast['cpu_ms_median']:>8.1f} "
                f"{fast['peak_rss_mb']:>7.0f} {fast['gflop']:>6.2f} {row['gflop_per_s']:>8.1f}")
        if not args.no_reference:
            ref = _run_worker(args, n, "reference")
            row.update(reference_ms_per_pair=round(ref["ms_median"], 1), reference_cpu_ms_per_pair=round(ref["cpu_ms_median"], 1),
                       reference_peak_rss_mb=round(ref["peak_rss_mb"], 1),
                       speedup_vs_reference=round(ref["ms_median"] / fast["ms_median"], 2),
                       cpu_speedup_vs_reference=round(ref["cpu_ms_median"] / fast["cpu_ms_median"], 2))
            line += (f" {ref['ms_median']:>13.1f} {ref['cpu_ms_median']:>7.1f} {ref['peak_rss_mb']:>7.0f}"
                     f" {row['speedup_vs_reference']:>7.2f}x {row['cpu_speedup_vs_reference']:>7.2f}x")
        print(line, flush=True)
        rows.append(row)
    summary = {
        "bench": "model_speed", "variant": args.variant, "allocator": args.allocator,
        "omp_wait_policy": args.omp_wait, "cpus": cores, "load_average_start": round(load, 2),
        "official_ms_per_pair_n2000": OFFICIAL_MS_N2000, "results": rows,
    }
    at2000 = [r for r in rows if r["N"] == 2000]
    if at2000:
        summary["speedup_vs_official_n2000"] = round(OFFICIAL_MS_N2000 / at2000[0]["ms_per_pair"], 1)
        print(f"N = 2000: {at2000[0]['ms_per_pair']:.0f} ms per pair against about {OFFICIAL_MS_N2000:.0f} ms for the "
              f"official code on this machine: {summary['speedup_vs_official_n2000']:.1f}x")
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
