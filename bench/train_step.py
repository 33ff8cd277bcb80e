"""Milliseconds per training step (forward + loss + backward + Adam) at several N.

    python bench/train_step.py [--batch 4] [--points 2000,1000] [--steps 3] [--cache FILE]
                               [--threads 2] [--device cpu]

Each configuration runs one warm-up step and then ``--steps`` timed steps with the real loss
(essential term on). The batch comes from a training cache when ``--cache`` is given (pairs
subsampled exactly as the trainer does), else from random correspondences with random
images. Prints one line per N, the ratio against the first N, and ends with one JSON line.
Set THP_MEM_ALLOC_ENABLE=1 or LD_PRELOAD=libtcmalloc before running to see the allocator
effect described in ../shared/design.md.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vsmatch.model import VSFormer  # noqa: E402
from vsmatch.training.loss import LossConfig, MatchLoss  # noqa: E402
from vsmatch.training.train import collate  # noqa: E402


def make_batch(batch: int, n: int, cache: str | None, seed: int) -> dict[str, torch.Tensor]:
    rng = np.random.default_rng(seed)
    if cache:
        from vsmatch.training.cache import PairCache

        c = PairCache.open(cache)
        items = [c[int(i)] for i in rng.choice(len(c), batch, replace=len(c) < batch)]
        return collate(items, n, rng)
    x = torch.from_numpy(rng.normal(0, 0.5, (batch, 1, n, 4)).astype(np.float32))
    return {
        "x": x,
        "y": torch.from_numpy(rng.exponential(1e-3, (batch, n)).astype(np.float32)),
        "virt": torch.from_numpy(rng.normal(0, 0.5, (batch, 400, 4)).astype(np.float32)),
        "img0": torch.from_numpy(rng.uniform(0, 255, (batch, 3, 120, 160)).astype(np.float32)),
        "img1": torch.from_numpy(rng.uniform(0, 255, (batch, 3, 120, 160)).astype(np.float32)),
    }


def time_steps(batch: int, n: int, steps: int, cache: str | None, device: str) -> list[float]:
    torch.manual_seed(0)
    net = VSFormer().to(device).train()
    opt = torch.optim.Adam(net.parameters(), lr=1e-4)
    loss_fn = MatchLoss(LossConfig(essential_warmup=0))
    b = {k: v.to(device) for k, v in make_batch(batch, n, cache, 0).items()}
    times = []
    for i in range(steps + 1):
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        out = net(b["x"], b["img0"], b["img1"])
        loss, _ = loss_fn(out, b["y"], b["virt"], step=i)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        if i > 0:  # the first step pays one-off allocation costs
            times.append(1000 * (time.perf_counter() - t0))
    return times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--points", default="2000,1000")
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--cache", default=None)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--device", default="cpu")
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    results = {}
    for n in [int(v) for v in a.points.split(",")]:
        t = time_steps(a.batch, n, a.steps, a.cache, a.device)
        results[n] = {"median_ms": float(np.median(t)), "min_ms": float(np.min(t)), "all_ms": [round(v) for v in t]}
        print(f"batch {a.batch} N {n}: median {np.median(t):.0f} ms/step (min {np.min(t):.0f}; "
              f"{[round(v) for v in t]})", flush=True)
    first = next(iter(results))
    for n, r in results.items():
        print(f"N {n}: {r['median_ms'] / results[first]['median_ms']:.2f}x the time of N {first}; "
              f"{a.batch * n / r['median_ms'] * 1000:.0f} correspondences/s")
    print(json.dumps({"bench": "train_step", "batch": a.batch, "device": a.device,
                      "threads": torch.get_num_threads(),
                      "thp": os.environ.get("THP_MEM_ALLOC_ENABLE", ""),
                      "ld_preload": os.environ.get("LD_PRELOAD", ""),
                      "results": {str(k): v for k, v in results.items()}}))


if __name__ == "__main__":
    main()
