"""Batch throughput: pairs per second with 1 and 2 workers, on Dask, and what feature reuse saves.

    python bench/batch_throughput.py [--images 16] [--window 3] [--method magsac]
                                     [--source DIR] [--K FILE] [--keep DIR] [--no-dask]
                                     [--rounds 3] [--backends torch,auto]

On a sequential folder (default: the first ``--images`` KITTI frames of ../shared/data, full
size, pairing sequential:W):

1. feature reuse, in this process on the same pairs: the estimator with a cache that keeps
   nothing (both images of every pair described again, as separate ``vsmatch pair`` calls do)
   against one that describes each image once (what batch does); the results must agree;
2. ``run_batch`` end to end (features, estimates, result files, summary) into fresh output
   folders with --workers 1 and --workers 2; the summaries must agree;
3. the same on a Dask cluster on this machine with as many processes (a scheduler and 2
   one-thread workers started with Dask's own commands on 127.0.0.1, stopped by process group),
   alternated ``--rounds`` times with --workers 2 (each a fresh output folder, each Dask run on
   freshly started workers, as the local pool starts its own): the ratio of
   their pairs/s is the scheduling overhead; the overhead per task is measured
   on tasks that do nothing (the round trip driver -> scheduler -> worker -> driver, 2 in
   flight per worker as the batch keeps them). The summaries must agree with the local run's.

4. with ``--backends B1,B2`` and a vsformer ``--method``: ``run_batch --workers 1`` with each
   network backend, alternated ``--rounds`` times, B1 the baseline (pairs/s and their ratio).

Prints one line per measurement and ends with one JSON line. Wall times on a shared machine
are noisy: compare figures from the same run only.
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

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from vsmatch.batch import list_images, make_pairs, run_batch  # noqa: E402
from vsmatch.camera import load_camera  # noqa: E402
from vsmatch.features import FeatureCache  # noqa: E402
from vsmatch.parallel import threads_per_worker  # noqa: E402
from vsmatch.pipeline import TwoViewEstimator  # noqa: E402

KITTI = REPO.parent / "shared" / "data" / "kitti" / "seq01_frames000-050" / "image_l"
KITTI_K = "718.856 0 607.1928\n0 718.856 185.2157\n0 0 1\n"


def loop(folder: Path, pairs: list[tuple[str, str]], K, method: str, keep: int
         ) -> tuple[float, int, list[np.ndarray]]:
    """Seconds for all pairs through TwoViewEstimator, images described, rotations."""
    cache = FeatureCache(max_items=keep)
    est = TwoViewEstimator(method=method, cache=cache)
    rots = []
    t0 = time.perf_counter()
    for a, b in pairs:
        rots.append(est.estimate(folder / a, folder / b, K).R)
    return time.perf_counter() - t0, cache.misses, rots


def start_cluster(folder: Path, workers: int) -> tuple[list[subprocess.Popen], Path]:
    """A Dask scheduler and ``workers`` one-thread workers on 127.0.0.1, each in its own
    process group; returns the processes and the scheduler file."""
    folder.mkdir(parents=True, exist_ok=True)
    sched_file = folder / "scheduler.json"
    env = dict(os.environ, OMP_NUM_THREADS="1",
               PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))

    def start(*args: str) -> subprocess.Popen:
        # A process group of its own (stopped by os.killpg) but this process's session: Linux
        # shares the CPU fairly between sessions (autogroup), so workers in sessions of their
        # own would get more of a busy machine than the local pool's processes, which live in
        # this session, and the comparison would not be fair.
        group = {"process_group": 0} if sys.version_info >= (3, 11) else {"preexec_fn": os.setpgrp}
        return subprocess.Popen([sys.executable, "-m", "dask", *args], env=env, cwd=str(folder),
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, **group)

    procs = [start("scheduler", "--host", "127.0.0.1", "--port", "0", "--scheduler-file",
                   str(sched_file), "--no-dashboard")]
    while not sched_file.is_file():
        time.sleep(0.05)
    procs += [start("worker", "--scheduler-file", str(sched_file), "--host", "127.0.0.1",
                    "--nthreads", "1", "--nworkers", "1", "--no-dashboard")
              for _ in range(workers)]
    from distributed import Client

    with Client(scheduler_file=str(sched_file), set_as_default=False) as c:
        c.wait_for_workers(workers, timeout=120)
    return procs, sched_file


def stop_cluster(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        try:
            os.killpg(p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        p.wait()


def task_overhead_ms(sched_file: Path, tasks: int = 200) -> float:
    """Wall ms per task of tasks that do nothing, through the batch's own DaskPool."""
    from vsmatch.parallel import DaskPool, DaskTarget

    with DaskPool(DaskTarget(scheduler_file=str(sched_file))) as pool:
        list(pool.imap_unordered(abs, range(20)))  # warm-up: connections, imports
        t0 = time.perf_counter()
        n = sum(1 for _ in pool.imap_unordered(abs, range(tasks)))
        return 1000 * (time.perf_counter() - t0) / n


def _exit_on_sigterm(signum, frame) -> None:
    raise SystemExit(128 + signum)  # so that the finally blocks stop the cluster


def main() -> None:
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--images", type=int, default=16)
    ap.add_argument("--window", type=int, default=3)
    ap.add_argument("--method", default="magsac")
    ap.add_argument("--backends", default="",
                    help="with a vsformer --method: compare these network backends (e.g. "
                         "torch,auto) in --rounds alternated --workers 1 runs")
    ap.add_argument("--source", type=Path, default=KITTI, help="folder of a sequence")
    ap.add_argument("--K", dest="k_file", type=Path, default=None,
                    help="intrinsics of --source (default: KITTI's)")
    ap.add_argument("--keep", type=Path, default=None, help="keep the outputs in this folder")
    ap.add_argument("--no-dask", action="store_true", help="skip the Dask cluster")
    ap.add_argument("--rounds", type=int, default=3,
                    help="alternated (--workers 2, --dask) runs for the Dask overhead")
    a = ap.parse_args()

    work = Path(a.keep) if a.keep else Path(tempfile.mkdtemp(prefix="vsmatch-batch-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        folder = work / "images"
        folder.mkdir(exist_ok=True)
        names = list_images(a.source)[: a.images]
        if len(names) < 2:
            raise SystemExit(f"need at least 2 images in {a.source}")
        for n in names:
            shutil.copy2(a.source / n, folder / n)
        k_file = a.k_file or work / "K.txt"
        if a.k_file is None:
            k_file.write_text(KITTI_K)
        K = load_camera(k_file)
        pairing = f"sequential:{a.window}"
        pairs = make_pairs(names, pairing)
        print(f"{len(names)} images of {a.source}, {pairing}: {len(pairs)} pairs, method {a.method}",
              flush=True)

        loop(folder, pairs[:1], K, a.method, keep=2)  # warm-up: imports, page cache
        t_no, n_no, r_no = loop(folder, pairs, K, a.method, keep=0)
        t_re, n_re, r_re = loop(folder, pairs, K, a.method, keep=256)
        assert all(np.array_equal(x, y) for x, y in zip(r_no, r_re)), "reuse changed a result"
        saved = t_no - t_re
        print(f"features per pair: {n_no} descriptions, {t_no:.2f} s; "
              f"each image once: {n_re} descriptions, {t_re:.2f} s; "
              f"saved {saved:.2f} s ({100 * saved / t_no:.0f}%)", flush=True)

        rates, summaries = {}, {}
        for w in (1, 2):
            out = work / f"out_w{w}"
            shutil.rmtree(out, ignore_errors=True)
            rep = run_batch(folder, out, k_file=k_file, pairing=pairing, workers=w,
                            settings=None if a.method == "magsac" else _settings(a.method))
            rates[w] = len(rep.records) / rep.elapsed
            summaries[w] = [(r["status"], r["num_inliers"], r["reason"]) for r in rep.records]
            print(f"batch --workers {w} ({threads_per_worker(w)} thread(s) each): "
                  f"{len(rep.records)} pairs in {rep.elapsed:.2f} s = {rates[w]:.2f} pairs/s, "
                  f"{rep.num_failed} failed", flush=True)
        same = summaries[1] == summaries[2]
        print(f"--workers 2 / --workers 1: {rates[2] / rates[1]:.2f}x; summaries "
              f"{'identical' if same else 'DIFFER'}", flush=True)
        backends = bench_backends(work, folder, k_file, pairing, a.method,
                                  [b for b in a.backends.split(",") if b], a.rounds)
        dask = None if a.no_dask else bench_dask(work, folder, k_file, pairing, a.method,
                                                 summaries[2], a.rounds)
        print(json.dumps({
            "bench": "batch_throughput", "images": len(names), "pairs": len(pairs),
            "pairing": pairing, "method": a.method,
            "pairs_per_s": {"1": round(rates[1], 3), "2": round(rates[2], 3)},
            "speedup_2_workers": round(rates[2] / rates[1], 3),
            "feature_reuse": {"per_pair_s": round(t_no, 3), "once_per_image_s": round(t_re, 3),
                              "saved_s": round(saved, 3), "saved_fraction": round(saved / t_no, 3),
                              "descriptions_per_pair": n_no, "descriptions_once": n_re},
            "workers_agree": same,
            "backends": backends,
            "dask": dask,
        }))
    finally:
        if not a.keep:
            shutil.rmtree(work, ignore_errors=True)


def bench_dask(work: Path, folder: Path, k_file: Path, pairing: str, method: str,
               local_summary: list, rounds: int) -> dict:
    """The batch on a 2-worker Dask cluster of this machine against --workers 2, alternated
    ``rounds`` times (a shared machine's load drifts: each round's two runs are neighbours)."""
    settings = None if method == "magsac" else _settings(method)

    def one(kind: str, r: int, **kw) -> tuple[float, list]:
        out = work / f"out_{kind}_{r}"
        shutil.rmtree(out, ignore_errors=True)
        rep = run_batch(folder, out, k_file=k_file, pairing=pairing, settings=settings, **kw)
        shutil.rmtree(out, ignore_errors=True)
        return rep.elapsed, [(x["status"], x["num_inliers"], x["reason"]) for x in rep.records]

    t_local, t_dask, same = [], [], True
    for r in range(rounds):
        tl, sl = one("local", r, workers=2)
        # A fresh cluster per round: the local pool starts its processes (and imports vsmatch,
        # OpenCV, torch in them) inside its time; fresh workers import vsmatch on their first
        # task, inside the Dask time. Warm workers of an earlier round would skip that.
        procs, sched_file = start_cluster(work / f"dask{r}", workers=2)
        try:
            td, sd = one("dask", r, dask_scheduler_file=sched_file)
            if r == rounds - 1:
                per_task = task_overhead_ms(sched_file)
        finally:
            stop_cluster(procs)
        t_local.append(tl)
        t_dask.append(td)
        same = same and sl == sd == local_summary
        print(f"round {r + 1}: --workers 2 {tl:.2f} s, --dask (2 fresh one-thread workers) "
              f"{td:.2f} s: Dask / local pairs/s {tl / td:.3f}x", flush=True)
    ratio = sum(t_local) / sum(t_dask)  # pairs/s of Dask over the local pool's, all rounds
    print(f"Dask / --workers 2 over {rounds} rounds: {ratio:.3f}x (overhead {100 * (1 - ratio):.1f}%); "
          f"summaries {'identical' if same else 'DIFFER'}; {per_task:.2f} ms per empty task",
          flush=True)
    n = len(local_summary)
    return {"workers": 2, "threads_per_worker": 1, "rounds": rounds,
            "local_2_workers_s": [round(t, 2) for t in t_local],
            "dask_s": [round(t, 2) for t in t_dask],
            "pairs_per_s": {"local_2_workers": round(n * rounds / sum(t_local), 3),
                            "dask": round(n * rounds / sum(t_dask), 3)},
            "ratio_dask_to_local": round(ratio, 3), "overhead_fraction": round(1 - ratio, 3),
            "task_overhead_ms": round(per_task, 3), "agrees_with_local": same}


def bench_backends(work: Path, folder: Path, k_file: Path, pairing: str, method: str,
                   backends: list[str], rounds: int) -> dict | None:
    """``run_batch --workers 1`` with each network backend, alternated ``rounds`` times on the
    same pairs (the first backend is the baseline): pairs/s, their ratio, and on how many
    pairs the inlier counts agree (float32 rounding differs between the backends)."""
    if len(backends) < 2:
        return None
    times: dict[str, list[float]] = {b: [] for b in backends}
    inliers: dict[str, list] = {}
    for r in range(rounds):
        for b in backends:
            out = work / f"out_backend_{b}"
            shutil.rmtree(out, ignore_errors=True)
            rep = run_batch(folder, out, k_file=k_file, pairing=pairing, workers=1,
                            settings=_settings(method, backend=b))
            shutil.rmtree(out, ignore_errors=True)
            times[b].append(rep.elapsed)
            inliers[b] = [x["num_inliers"] for x in rep.records]
        print(f"round {r + 1}: " + ", ".join(f"--backend {b} {times[b][-1]:.2f} s" for b in backends),
              flush=True)
    base = backends[0]
    n = len(inliers[base])
    res = {"method": method, "rounds": rounds, "seconds": {b: [round(t, 2) for t in v] for b, v in times.items()},
           "pairs_per_s": {b: round(n * rounds / sum(v), 3) for b, v in times.items()},
           "speedup_over_" + base: {b: round(sum(times[base]) / sum(v), 3) for b, v in times.items()},
           "same_inliers": {b: sum(x == y for x, y in zip(inliers[b], inliers[base])) for b in backends}}
    for b in backends[1:]:
        print(f"--backend {b} / --backend {base}: {res['speedup_over_' + base][b]:.2f}x the pairs/s; "
              f"the same inlier count on {res['same_inliers'][b]} of {n} pairs", flush=True)
    return res


def _settings(method: str, **kw):
    from vsmatch.batch import BatchSettings

    return BatchSettings(method=method, **kw)


if __name__ == "__main__":
    main()
