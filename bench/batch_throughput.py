"""Batch throughput: pairs per second with 1 and 2 workers, and what feature reuse saves.

    python bench/batch_throughput.py [--images 16] [--window 3] [--method magsac]
                                     [--source DIR] [--K FILE] [--keep DIR]

On a sequential folder (default: the first ``--images`` KITTI frames of ../shared/data, full
size, pairing sequential:W):

1. feature reuse, in this process on the same pairs: the estimator with a cache that keeps
   nothing (both images of every pair described again, as separate ``vsmatch pair`` calls do)
   against one that describes each image once (what batch does); the results must agree;
2. ``run_batch`` end to end (features, estimates, result files, summary) into fresh output
   folders with --workers 1 and --workers 2; the summaries must agree.

Prints one line per measurement and ends with one JSON line. Wall times on a shared machine
are noisy: compare figures from the same run only.
"""
from __future__ import annotations

import argparse
import json
import shutil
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--images", type=int, default=16)
    ap.add_argument("--window", type=int, default=3)
    ap.add_argument("--method", default="magsac")
    ap.add_argument("--source", type=Path, default=KITTI, help="folder of a sequence")
    ap.add_argument("--K", dest="k_file", type=Path, default=None,
                    help="intrinsics of --source (default: KITTI's)")
    ap.add_argument("--keep", type=Path, default=None, help="keep the outputs in this folder")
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
        print(json.dumps({
            "bench": "batch_throughput", "images": len(names), "pairs": len(pairs),
            "pairing": pairing, "method": a.method,
            "pairs_per_s": {"1": round(rates[1], 3), "2": round(rates[2], 3)},
            "speedup_2_workers": round(rates[2] / rates[1], 3),
            "feature_reuse": {"per_pair_s": round(t_no, 3), "once_per_image_s": round(t_re, 3),
                              "saved_s": round(saved, 3), "saved_fraction": round(saved / t_no, 3),
                              "descriptions_per_pair": n_no, "descriptions_once": n_re},
            "workers_agree": same,
        }))
    finally:
        if not a.keep:
            shutil.rmtree(work, ignore_errors=True)


def _settings(method: str):
    from vsmatch.batch import BatchSettings

    return BatchSettings(method=method)


if __name__ == "__main__":
    main()
