"""Soak test of ``vsmatch batch``: thousands of pairs, memory and file descriptors sampled.

    nice -n 5 python bench/soak_batch.py [--copies 8] [--window 5] [--workers 2]
                                         [--method ratio+poselib] [--max-size 0] [--keep DIR]

The KITTI frames of ../shared/data (seq01, 51 frames) are linked ``--copies`` times into one
folder (``c0_000.png`` ... ``c7_050.png``; the copies are the same pictures under other names,
so every image is described and every pair estimated anew) and paired ``sequential:W``: with 8
copies and W = 5 that is 2,025 pairs (the pairs across a copy boundary join unrelated frames and
may fail: a failure record is a result too). ``vsmatch batch`` runs in a subprocess (its own
process group, stopped by its pid in a finally) with ``--workers`` local workers. Every 0.5 s
the resident memory (RSS) and open file descriptors of the driver and each of its child
processes are sampled, with the number of pairs finished so far (result files on disk).

Checks (``pass`` in the JSON line):

* memory flat after warm-up: the total RSS of the driver and its workers grows by less than
  ``--max-growth-mb`` (50) from the sample at pair 200 to the largest sample after it;
* no file descriptor leaked: each process has at most 3 more open descriptors at its last
  sample than at pair 200;
* every pair's result readable: every ``*_matches.npz`` loads (R, t, matches) and every
  ``*_failed.json`` parses, one per pair, as summary.json counts them.

Ends with one JSON line. Not part of the test suite (minutes of CPU).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import psutil

REPO = Path(__file__).resolve().parents[1]
KITTI = REPO.parent / "shared" / "data" / "kitti" / "seq01_frames000-050"
KITTI_K = "718.856 0 607.1928\n0 718.856 185.2157\n0 0 1\n"
WARM_UP_PAIRS = 200


def make_folder(dest: Path, copies: int) -> tuple[Path, Path]:
    """``copies`` x the KITTI frames as symlinks in dest/images, and their K file."""
    frames = sorted((KITTI / "image_l").glob("*.png"))
    if not frames:
        raise SystemExit(f"no KITTI frames in {KITTI / 'image_l'}")
    images = dest / "images"
    images.mkdir(parents=True)
    for c in range(copies):
        for i, f in enumerate(frames):
            (images / f"c{c}_{i:03d}.png").symlink_to(f)
    K = dest / "K.txt"
    K.write_text(KITTI_K)
    return images, K


def sample(proc: psutil.Process) -> dict[int, tuple[int, int]]:
    """{pid: (RSS bytes, open fds)} of ``proc`` and its children (gone ones left out)."""
    out = {}
    for p in [proc, *proc.children(recursive=True)]:
        try:
            out[p.pid] = (p.memory_info().rss, p.num_fds())
        except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
            continue
    return out


def count_results(pairs: Path) -> int:
    try:
        return sum(1 for e in os.scandir(pairs) if not e.name.startswith(".")
                   and e.name.endswith(("_matches.npz", "_failed.json")))
    except FileNotFoundError:
        return 0


def check_results(out: Path) -> tuple[int, int, int]:
    """(readable results, ok, failed); raises on a result that does not load."""
    ok = failed = 0
    for f in (out / "pairs").iterdir():
        if f.name.endswith("_matches.npz"):
            with np.load(f) as z:
                assert z["R"].shape == (3, 3) and z["t"].shape[-1] in (1, 3) and z["matches"].ndim == 1, f
            ok += 1
        elif f.name.endswith("_failed.json"):
            assert json.loads(f.read_text())["reason"], f
            failed += 1
        else:
            raise AssertionError(f"unexpected file in pairs/: {f.name}")
    return ok + failed, ok, failed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--copies", type=int, default=8)
    ap.add_argument("--window", type=int, default=5)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--method", default="ratio+poselib")
    ap.add_argument("--max-size", type=int, default=2048)
    ap.add_argument("--max-growth-mb", type=float, default=50.0)
    ap.add_argument("--keep", type=Path, default=None, help="work folder to keep (default: a temporary one)")
    args = ap.parse_args()

    work = args.keep or Path(tempfile.mkdtemp(prefix="vsmatch-soak-"))
    if work.exists():
        shutil.rmtree(work)
    images, K = make_folder(work, args.copies)
    n_images = len(list(images.iterdir()))
    n_pairs = sum(min(args.window, n_images - 1 - i) for i in range(n_images))
    out = work / "out"
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(REPO))
    cmd = [sys.executable, "-m", "vsmatch.cli", "batch", str(images), "--out", str(out),
           "--K", str(K), "--pairing", f"sequential:{args.window}", "--workers", str(args.workers),
           "--method", args.method, "--max-size", str(args.max_size), "-q"]
    print(f"{n_pairs} pairs of {n_images} images, {args.workers} workers, {args.method}", flush=True)
    t0 = time.monotonic()
    driver = subprocess.Popen(cmd, cwd=str(REPO), env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, text=True, start_new_session=True)
    samples: list[tuple[float, int, dict[int, tuple[int, int]]]] = []
    try:
        ps = psutil.Process(driver.pid)
        while driver.poll() is None:
            s = sample(ps)
            if s:
                samples.append((time.monotonic() - t0, count_results(out / "pairs"), s))
            if len(samples) % 60 == 0 and samples:
                t, done, s = samples[-1]
                print(f"  {t:6.0f} s  {done:5d}/{n_pairs} pairs  RSS {sum(v[0] for v in s.values()) / 2**20:7.1f} MB"
                      f"  fds {sum(v[1] for v in s.values())}", flush=True)
            time.sleep(0.5)
        _, err = driver.communicate()
    finally:
        if driver.poll() is None:
            os.killpg(driver.pid, signal.SIGKILL)
            driver.wait()
    seconds = time.monotonic() - t0

    # The workers' samples: while the pair stage ran (every process of the run alive).
    after = [(done, s) for _, done, s in samples if done >= WARM_UP_PAIRS]
    if not after:
        raise SystemExit(f"the run ended before pair {WARM_UP_PAIRS} (rc {driver.returncode}): {err[-2000:]}")
    base_done, base = after[0]
    total = [sum(v[0] for v in s.values()) for _, s in after]
    peak_rss = max(sum(v[0] for v in s.values()) for _, _, s in samples)
    growth = max(total) - total[0]
    last: dict[int, tuple[int, int]] = {}
    for _, s in after:
        last.update(s)  # each process's last sample
    fd_growth = {pid: last[pid][1] - base[pid][1] for pid in base if pid in last}
    readable, ok, failed = check_results(out)
    summary = json.loads((out / "summary.json").read_text())
    res = {
        "bench": "soak_batch", "method": args.method, "workers": args.workers,
        "images": n_images, "pairs": n_pairs, "rc": driver.returncode, "seconds": round(seconds, 1),
        "pairs_per_s": round(n_pairs / seconds, 2), "samples": len(samples),
        "peak_rss_mb": round(peak_rss / 2**20, 1),
        "rss_at_pair_200_mb": round(total[0] / 2**20, 1), "warm_up_sample_pairs": base_done,
        "rss_growth_after_200_mb": round(growth / 2**20, 1),
        "fd_growth_after_200": sorted(fd_growth.values()),
        "readable": readable, "ok": ok, "failed": failed,
        "summary_pairs": summary["num_pairs"],
        "cpu": next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                     if ln.startswith("model name")), "?"),
    }
    res["pass"] = bool(driver.returncode in (0, 4) and growth < args.max_growth_mb * 2**20
                       and all(g <= 3 for g in fd_growth.values())
                       and readable == n_pairs == summary["num_pairs"])
    if args.keep is None:
        shutil.rmtree(work, ignore_errors=True)
    print(json.dumps(res))
    sys.exit(0 if res["pass"] else 1)


if __name__ == "__main__":
    main()
