"""VSFormer forward speed at N correspondences: the official code, ours in every precision, ONNX.

    python bench/model_speed.py [--official DIR] [--onnx FILE] [--sizes 2000] [--repeats 7]
                                [--threads 1] [--weights FILE.pth] [--no-reference] [--no-bf16] [--floor]

Everything runs in one process, on the same synthetic pair (``vsmatch.export.sample_input``),
with the same weights, alternating between the candidates on every repeat, so that the load of
this shared machine hits them alike:

* ``official``: the official ``VSFormer`` from ``--official DIR`` (a copy of
  github.com/sugar-fly/VSFormer holding ``models/`` and ``config.py``, patched only for CPU as
  ``../shared/fixtures/official/FIXTURES.md`` says: ``torch.symeig`` -> ``torch.linalg.eigh``,
  no ``.cuda()``; needs ``einops``).  It is not in this repository.  Without it, no ratio
  against the official code is printed: this bench prints ratios only against baselines it ran.
* ``reference``: our network on the plain eager path (``VSFormer.set_fast(False)``).
* ``fp32``, ``bf16``: ``TorchPruner`` with that precision (``vsmatch.runtime.precision``); the
  bf16 row also reports how much of the float32 kept set it keeps (the accuracy check's first
  half; the held-out AUC half is ``bench/precision_check.py``).
* ``onnx``: ``OnnxPruner(--onnx FILE)`` when a graph is given (its own weights; speed only);
  ``--onnx shipped`` is what ``--backend auto`` runs for the default weights: the shipped
  weightless graph filled with the shipped weights (the same architecture as the fixture's,
  with the two side-input columns).

``--floor`` adds what bounds any float32 implementation of this network on this CPU: one
float32 forward is profiled (``torch.profiler``, shapes recorded), every matrix product in it
(``mm``, ``bmm``, ``addmm``, the fused attention) is run again alone at its own shapes, and
their medians are summed with the profiled time of the image convolutions: the forward's GEMM
time with every other operation (norms, activations, top-k, gathers) costing nothing (the
convolutions are replayed alone too; the sums are kept in wall and in CPU time, and on a loaded
machine the CPU-time ratio ``fp32_cpu_over_floor_cpu`` is the one to read).
``official / floor`` is then the most that fusing or removing everything but the products
could gain over the official code in the same precision.  The products are small (2000 x 128
by 128 x 128 and the like) and run below the CPU's best rate, so the bench also times one
2048^3 product (``peak_gflops_per_s``) and gives ``floor_at_peak_ms``: the same FLOPs at that
rate, the bound even a perfect kernel for these shapes could not beat.

The weights: ``--weights`` (an official-format ``.pth``; default the random official-format
fixture) go into both the official model and ours.  Times: median CPU time of the process
(``time.process_time``, all threads; the steadier figure on a loaded machine) and median wall
time per forward.  The last line is one JSON object with every figure, the CPU and its load.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads (vsmatch/__init__.py)

import torch  # noqa: E402

from vsmatch.export import sample_input  # noqa: E402
from vsmatch.model.official import load_official  # noqa: E402
from vsmatch.runtime.precision import cpu_description, kept_agreement  # noqa: E402
from vsmatch.runtime.torch_backend import TorchPruner, tune_malloc  # noqa: E402

FIXTURE = REPO.parent / "shared" / "fixtures" / "official" / "official_format_random.pth"


def official_model(folder: Path, weights: Path):
    """The official VSFormer from a patched checkout, with ``weights`` loaded, in eval mode."""
    sys.path.insert(0, str(folder))
    try:
        from config import Config  # type: ignore[import-not-found]
        from models.vsformer import VSFormer as OfficialVSFormer  # type: ignore[import-not-found]
    finally:
        sys.path.remove(str(folder))
    net = OfficialVSFormer(Config()).eval()
    ck = torch.load(weights, map_location="cpu", weights_only=True)
    sd = ck.get("state_dict", ck)
    net.load_state_dict({k.removeprefix("module."): v for k, v in sd.items()})
    return net


_GEMMS = ("aten::mm", "aten::bmm", "aten::addmm", "aten::_scaled_dot_product_flash_attention_for_cpu")
_CONVS = ("aten::mkldnn_convolution",)


def _replay(name: str, shapes: list, args: list | None = None) -> object:
    """A closure running op ``name`` alone on fresh random float32 tensors of ``shapes``
    (a convolution also takes its padding, stride, dilation and groups from ``args``)."""
    t = [torch.randn(*s) if s else None for s in shapes]
    if name == "aten::mkldnn_convolution":
        padding, stride, dilation, groups = args[3:7]
        return lambda: torch.nn.functional.conv2d(t[0], t[1], t[2], stride, padding, dilation, groups)
    if name == "aten::mm":
        return lambda: torch.mm(t[0], t[1])
    if name == "aten::bmm":
        return lambda: torch.bmm(t[0], t[1])
    if name == "aten::addmm":
        return lambda: torch.addmm(t[0], t[1], t[2])
    return lambda: torch.nn.functional.scaled_dot_product_attention(t[0], t[1], t[2])


def gemm_floor_ms(forward, repeats: int) -> dict:
    """The float32 GEMM floor of ``forward()`` (see the module docstring): ms per forward.

    Returns {"floor_ms", "floor_cpu_ms", "gemm_ms", "conv_ms", "gemm_gflop", "ops",
    "gemm_gflops_per_s", "peak_gflops_per_s", "floor_at_peak_ms"}; gemm_ms is the sum of the
    replayed products' median wall times, conv_ms the same for the replayed image convolutions,
    floor_cpu_ms both in CPU time, peak the rate of one 2048^3 product and floor_at_peak_ms the
    products' FLOPs at that rate plus conv_ms.
    """
    from torch.profiler import ProfilerActivity, profile

    with torch.inference_mode():
        forward()
        with profile(activities=[ProfilerActivity.CPU], record_shapes=True, with_flops=True) as prof:
            forward()
    events = [e for e in prof.events() if e.name in _GEMMS + _CONVS]
    gflop = sum((e.flops or 0) for e in events if e.name in _GEMMS) / 1e9
    # wall / CPU ms of the replayed products and of the replayed convolutions
    sums = {"gemm": [0.0, 0.0], "conv": [0.0, 0.0]}
    count = 0
    with torch.inference_mode():
        cache: dict = {}
        for e in events:
            conv = e.name in _CONVS
            key = (e.name, str(e.input_shapes), str(getattr(e, "concrete_inputs", "")))
            if key not in cache:
                fn = _replay(e.name, [list(s) for s in e.input_shapes[:3]],
                             list(getattr(e, "concrete_inputs", []) or []))
                fn()
                times = [_timed(fn) for _ in range(repeats)]
                cache[key] = (statistics.median(w for _, w in times), statistics.median(c for c, _ in times))
            part = sums["conv" if conv else "gemm"]
            part[0] += 1e3 * cache[key][0]
            part[1] += 1e3 * cache[key][1]
            count += 0 if conv else 1
    (gemm_ms, gemm_cpu_ms), (conv_ms, conv_cpu_ms) = sums["gemm"], sums["conv"]
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    torch.mm(a, b)
    peak = 2 * 2048**3 / 1e9 / statistics.median(_timed(lambda: torch.mm(a, b))[1] for _ in range(repeats))
    # floor_cpu_ms: the same sums in CPU time, the figure to hold against the forward's CPU
    # time on a loaded machine (wall time there counts the other processes' turns too)
    return {"floor_ms": gemm_ms + conv_ms, "floor_cpu_ms": gemm_cpu_ms + conv_cpu_ms,
            "gemm_ms": gemm_ms, "conv_ms": conv_ms,
            "gemm_gflop": gflop, "ops": count,
            "gemm_gflops_per_s": gflop / (gemm_ms / 1e3) if gemm_ms else None,
            "peak_gflops_per_s": peak, "floor_at_peak_ms": 1e3 * gflop / peak + conv_ms}


def _timed(fn) -> tuple[float, float]:
    c, w = time.process_time(), time.perf_counter()
    fn()
    return time.process_time() - c, time.perf_counter() - w


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--official", type=Path, default=None, help="patched official checkout (models/, config.py)")
    ap.add_argument("--weights", type=Path, default=FIXTURE, help="official-format .pth for both models")
    ap.add_argument("--onnx", default=None,
                    help="an exported graph (vsmatch export-onnx), or 'shipped': what --backend auto runs")
    ap.add_argument("--sizes", default="2000")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--no-reference", action="store_true", help="skip our plain eager path")
    ap.add_argument("--floor", action="store_true", help="also measure the float32 GEMM floor")
    ap.add_argument("--no-bf16", action="store_true",
                    help="skip the bf16 row (emulated, so slow, on a CPU without AMX/AVX512_BF16)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    tune_malloc()

    ours = load_official(args.weights).eval()
    runners: dict[str, object] = {}
    fp32 = TorchPruner(ours, precision="fp32")
    bf16 = TorchPruner(ours, precision="bf16")
    auto = TorchPruner(ours)  # no weights file to look up: auto is fp32 for a ready network
    official = official_model(args.official, args.weights) if args.official else None
    if args.onnx is not None:
        from vsmatch.runtime.onnx_backend import OnnxPruner

        if args.onnx == "shipped":
            from vsmatch.runtime import DEFAULT_WEIGHTS_FILE, WEIGHTLESS_GRAPH

            runners["onnx"] = OnnxPruner(WEIGHTLESS_GRAPH, weights=DEFAULT_WEIGHTS_FILE, threads=args.threads)
        else:
            runners["onnx"] = OnnxPruner(args.onnx, threads=args.threads)
    import copy

    plain = None if args.no_reference else copy.deepcopy(ours).set_fast(False)

    load = os.getloadavg()[0]
    print(f"CPU: {cpu_description()}; torch {torch.__version__}, {args.threads} thread(s); "
          f"load average {load:.1f} at start")
    rows = []
    for n in (int(s) for s in args.sizes.split(",")):
        x, i0, i1 = sample_input(n)
        xt, t0, t1 = torch.from_numpy(x)[:, None], torch.from_numpy(i0), torch.from_numpy(i1)
        cands = {}
        if official is not None:
            y = torch.zeros(1, n)
            cands["official"] = lambda: official(xt, y, t0[:, None], t1[:, None])
        if plain is not None:
            cands["reference"] = lambda: plain(xt, t0, t1)
        cands["fp32"] = lambda: fp32(x[0], i0[0], i1[0])
        if not args.no_bf16:
            cands["bf16"] = lambda: bf16(x[0], i0[0], i1[0])
        if "onnx" in runners:
            onnx = runners["onnx"]
            xo = sample_input(n, side_inputs=onnx.side_inputs)[0][0]  # same rows + its side columns
            cands["onnx"] = lambda: onnx(xo[:, :4], i0[0], i1[0], side=xo[:, 4:] if onnx.side_inputs else None)
        cpu: dict[str, list[float]] = {k: [] for k in cands}
        wall: dict[str, list[float]] = {k: [] for k in cands}
        with torch.inference_mode():
            for fn in cands.values():
                fn()  # warm-up: allocator, oneDNN primitives
            for _ in range(args.repeats):
                for name, fn in cands.items():
                    c, w = _timed(fn)
                    cpu[name].append(c)
                    wall[name].append(w)
        agree = None if args.no_bf16 else kept_agreement(fp32(x[0], i0[0], i1[0]).kept,
                                                          bf16(x[0], i0[0], i1[0]).kept)
        row = {"N": n, "cpu_ms": {k: round(1e3 * statistics.median(v), 1) for k, v in cpu.items()},
               "wall_ms": {k: round(1e3 * statistics.median(v), 1) for k, v in wall.items()},
               "bf16_kept_agreement": None if agree is None else round(agree, 4)}
        base = row["cpu_ms"].get("official")
        if base:
            row["cpu_speedup_vs_official"] = {k: round(base / v, 2) for k, v in row["cpu_ms"].items()
                                              if k != "official"}
            row["wall_speedup_vs_official"] = {k: round(row["wall_ms"]["official"] / v, 2)
                                               for k, v in row["wall_ms"].items() if k != "official"}
        row["cpu_ratio_vs_fp32"] = {k: round(v / row["cpu_ms"]["fp32"], 2) for k, v in row["cpu_ms"].items()}
        if args.floor:
            fl = gemm_floor_ms(lambda: fp32.net(xt[:, 0], t0, t1), args.repeats)
            row["floor"] = {k: v if isinstance(v, int) or v is None else round(v, 2) for k, v in fl.items()}
            # ours against the floor of our own products, both from this run (the target)
            row["floor"]["fp32_over_floor"] = round(row["wall_ms"]["fp32"] / fl["floor_ms"], 2)
            row["floor"]["fp32_cpu_over_floor_cpu"] = round(row["cpu_ms"]["fp32"] / fl["floor_cpu_ms"], 2)
            for k in ("bf16", "onnx"):
                if k in row["wall_ms"]:
                    row["floor"][f"{k}_over_floor"] = round(row["wall_ms"][k] / fl["floor_ms"], 2)
                    row["floor"][f"{k}_cpu_over_floor_cpu"] = round(row["cpu_ms"][k] / fl["floor_cpu_ms"], 2)
            if "official" in row["wall_ms"]:
                for k in ("floor_ms", "floor_at_peak_ms"):
                    row["floor"][f"official_over_{k[:-3]}"] = round(row["wall_ms"]["official"] / fl[k], 2)
        rows.append(row)
        print(f"N = {n}: median CPU ms (wall ms) per forward")
        for k in cands:
            line = f"  {k:>9}: {row['cpu_ms'][k]:8.1f} ({row['wall_ms'][k]:8.1f})"
            if base and k != "official":
                line += f"  {row['cpu_speedup_vs_official'][k]:5.2f}x faster than official (CPU time)"
            print(line)
        if agree is not None:
            print(f"  bf16 keeps {100 * agree:.1f} % of the float32 kept set")
        if args.floor:
            fl = row["floor"]
            print(f"  float32 GEMM floor: {fl['floor_ms']:.1f} ms ({fl['ops']} products, "
                  f"{fl['gemm_gflop']:.2f} GFLOP at {fl['gemm_gflops_per_s']:.0f} GFLOP/s alone, "
                  f"+ {fl['conv_ms']:.1f} ms of convolutions); at the {fl['peak_gflops_per_s']:.0f} "
                  f"GFLOP/s of a 2048^3 product: {fl['floor_at_peak_ms']:.1f} ms")
            for k in ("fp32", "bf16", "onnx"):
                if f"{k}_over_floor" in fl:
                    print(f"  {k} / floor: {fl[f'{k}_over_floor']:.2f}x in wall time, "
                          f"{fl[f'{k}_cpu_over_floor_cpu']:.2f}x in CPU time ({fl['floor_cpu_ms']:.1f} ms)")
            if "official_over_floor" in fl:
                print(f"  official / floor: {fl['official_over_floor']:.2f}x (at peak "
                      f"{fl['official_over_floor_at_peak']:.2f}x): the most any float32 implementation "
                      f"of this arithmetic could gain over the official code here (wall)")
    print(json.dumps({
        "bench": "model_speed", "cpu": cpu_description(), "threads": args.threads,
        "load_average_start": round(load, 2), "load_average_end": round(os.getloadavg()[0], 2),
        "torch": torch.__version__, "weights": str(args.weights), "official": str(args.official or ""),
        "onnx": str(args.onnx or ""), "auto_precision_for_a_ready_network": auto.precision,
        "repeats": args.repeats, "rows": rows,
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())
