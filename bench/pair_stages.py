"""Time each stage of `vsmatch pair` on a real Strecha pair (CPU and wall time); compare NN matchers.

    python bench/pair_stages.py [--data ../shared/data] [--pair 0] [--repeat 5]
                                [--method vsformer+poselib] [--threads 2] [--precision auto]
                                [--backend auto|torch]

Stages, each the median of --repeat runs in this process, in process CPU time (all threads;
the steadier figure on a loaded machine) and wall time: load (the pruner of ``--backend`` as
``vsmatch pair`` gets it, ``vsmatch.runtime.get_pruner``: for torch ``import torch`` and
``TorchPruner``, for auto onnxruntime and the cached graph; once, measured first), read, SIFT, model-image resize, NN matching, normalisation, the network at the
pair's N, the robust stage on the kept matches and pose recovery.  ``features`` is read + SIFT +
resize of both images through ``TwoViewEstimator.features_pair``, one after the other
(--threads OpenCV threads) and side by side (one OpenCV thread per image); the two must give
identical features, and the bench says which was faster beside the schedule
``features.sift_schedule`` picks for this CPU.  ``whole pair`` is
``TwoViewEstimator.estimate`` end to end (fresh feature cache, the model already loaded), which
is what ``vsmatch pair`` spends after loading.  ``first pair`` is what a fresh process spends
from ``import vsmatch`` to the pose of its first pair (subprocesses, alternating, --repeat
each): loading the network after SIFT (the old order) against beside it (``estimate``).  For the NN matching our exact matcher
(``features.match_nn``: float32 BLAS distance matrix, argmin, second minimum, mutual check) is
compared with ``cv2.BFMatcher(NORM_L2).knnMatch(k=2)`` + a reverse NN pass for the mutual flag,
on the same descriptors; the two must agree on every nearest neighbour.
Ends by printing one JSON line.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as vsmatch/__init__.py, before torch loads
import cv2
import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from vsmatch import features as F  # noqa: E402
from vsmatch import robust  # noqa: E402
from vsmatch.camera import Camera, normalize_points  # noqa: E402
from vsmatch.geometry import pose_error_deg, pose_from_essential  # noqa: E402


def timed(fn, repeat: int):
    """fn's last result, median wall seconds and median CPU seconds over ``repeat`` calls."""
    out, wall, cpu = None, [], []
    for _ in range(repeat):
        c0, t0 = time.process_time(), time.perf_counter()
        out = fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return out, statistics.median(wall), statistics.median(cpu)


def bf_match(d0: np.ndarray, d1: np.ndarray):
    bf = cv2.BFMatcher(cv2.NORM_L2)
    knn = bf.knnMatch(d0, d1, k=2)
    back = bf.match(d1, d0)
    nn = np.array([k[0].trainIdx for k in knn])
    ratio = np.array([k[0].distance / max(k[1].distance, 1e-12) for k in knn])
    rev = np.array([m.trainIdx for m in back])
    return nn, ratio, rev[nn] == np.arange(len(d0))


FIRST_PAIR = """
import sys, time
t0 = time.perf_counter()
sys.path.insert(0, {repo!r})
import cv2, numpy as np
from vsmatch.pipeline import TwoViewEstimator
cv2.setNumThreads({threads})
est = TwoViewEstimator(method={method!r}, backend={backend!r})
p0, p1, K0, K1 = {p0!r}, {p1!r}, np.array({K0!r}), np.array({K1!r})
if {after!r}:
    est.features_pair(p0, p1)  # features, then the network's load, then the rest
    est.pruner
est.estimate(p0, p1, K0, K1)
print(time.perf_counter() - t0)
"""


def first_pair_seconds(after: bool, p0: Path, p1: Path, K0, K1, method: str, threads: int,
                       backend: str) -> float:
    """Seconds from import to the first pose in a fresh process (see the module docstring)."""
    import subprocess

    code = FIRST_PAIR.format(repo=str(REPO), threads=threads, method=method, p0=str(p0), p1=str(p1),
                             K0=K0.tolist(), K1=K1.tolist(), after=after, backend=backend)
    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(REPO.parent / "shared" / "data"))
    ap.add_argument("--pair", type=int, default=0, help="line of strecha/pairs_gt.txt (0-based)")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--method", default="vsformer+poselib")
    ap.add_argument("--threads", type=int, default=2, help="torch and OpenCV threads")
    ap.add_argument("--precision", default="auto", choices=["auto", "fp32", "bf16"])
    ap.add_argument("--backend", default="auto", choices=["auto", "torch"],
                    help="the network's backend, as vsmatch pair's --backend (default: its default)")
    args = ap.parse_args()

    # Load first, before anything imports torch: what every `vsmatch pair` call pays.
    load = {}
    if args.backend == "torch":
        c0, t0 = time.process_time(), time.perf_counter()
        import torch

        load["import_torch"] = (time.perf_counter() - t0, time.process_time() - c0)
    from vsmatch.pipeline import TwoViewEstimator, parse_method
    from vsmatch.runtime import get_pruner
    from vsmatch.side import side_array

    c0, t0 = time.process_time(), time.perf_counter()
    pruner = get_pruner(args.backend, precision=args.precision)
    load["pruner"] = (time.perf_counter() - t0, time.process_time() - c0)
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    rob = parse_method(args.method)[1] if "+" in args.method else None

    folder = Path(args.data) / "strecha"
    lines = [ln for ln in (folder / "pairs_gt.txt").read_text().splitlines()
             if ln.strip() and not ln.startswith("#")]
    tok = lines[args.pair].split()
    v = np.array([float(x) for x in tok[4:]])
    cam0, cam1 = Camera(v[0:9].reshape(3, 3)), Camera(v[9:18].reshape(3, 3))
    T = v[18:34].reshape(4, 4)
    p0, p1 = folder / tok[0], folder / tok[1]

    wall: dict[str, float] = {}
    cpu: dict[str, float] = {}

    def stage(name, fn):
        out, wall[name], cpu[name] = timed(fn, args.repeat)
        return out

    img0 = stage("read", lambda: F.load_image(p0))
    img1 = F.load_image(p1)
    f0 = stage("sift", lambda: F.detect(img0))
    f1 = F.detect(img1)
    # Both images' features, as `pair` computes them (fresh cache each time): one after the
    # other with --threads OpenCV threads, and side by side with one OpenCV thread each.
    def one_after_other():
        return TwoViewEstimator(pruner=pruner, sift_side_by_side=False).features_pair(str(p0), str(p1))

    def side_by_side():
        return TwoViewEstimator(pruner=pruner, sift_side_by_side=True).features_pair(str(p0), str(p1))

    seq = stage("features, one after the other", one_after_other)
    par = stage("features, side by side", side_by_side)
    same_features = all(np.array_equal(a_.features.descriptors, b_.features.descriptors)
                        and np.array_equal(a_.features.keypoints, b_.features.keypoints)
                        for a_, b_ in zip(seq, par))
    mi0 = stage("resize", lambda: F.model_image(img0))
    mi1 = F.model_image(img1)
    m = stage("match", lambda: F.match_nn(f0, f1))
    (nn_bf, ratio_bf, mutual_bf), t_bf, c_bf = timed(lambda: bf_match(f0.descriptors, f1.descriptors),
                                                     args.repeat)
    a = f0.keypoints[m.matches[:, 0]].astype(np.float64)
    b = f1.keypoints[m.matches[:, 1]].astype(np.float64)
    x0, x1 = stage("normalize", lambda: (normalize_points(a, cam0), normalize_points(b, cam1)))
    xn = np.concatenate([x0, x1], axis=1).astype(np.float32)
    side = side_array(pruner.side_inputs, m.ratios, m.mutual, len(xn))
    pruner(xn, mi0, mi1, side=side)  # warm-up
    out = stage("network", lambda: pruner(xn, mi0, mi1, side=side))
    idx = np.sort(out.kept)
    if rob is not None:
        E, mask_k = stage("robust", lambda: robust.estimate_essential(a[idx], b[idx], cam0, cam1, rob))
        mask = np.zeros(len(a), bool)
        mask[idx[mask_k]] = True
    else:
        E, mask = out.E, out.epi < (1.0 / robust.mean_focal(cam0, cam1)) ** 2
    (R, tt, _) = stage("pose", lambda: pose_from_essential(E, x0, x1, mask=mask))

    def whole():
        est = TwoViewEstimator(method=args.method, pruner=pruner)  # fresh feature cache
        return est.estimate(str(p0), str(p1), cam0.K, cam1.K)

    res = stage("whole pair", whole)
    # SIFT, read and resize run once per image: report per pair.
    per_pair = {k: (2 if k in ("read", "sift", "resize") else 1) for k in wall}
    rows = {k: {"wall_s": round(per_pair[k] * wall[k], 4), "cpu_s": round(per_pair[k] * cpu[k], 4)}
            for k in wall}
    rows["load"] = {"wall_s": round(sum(w for w, _ in load.values()), 3),
                    "cpu_s": round(sum(c for _, c in load.values()), 3),
                    **{f"{k}_cpu_s": round(c, 3) for k, (_, c) in load.items()}}
    parts = [k for k in rows if k not in ("whole pair", "load")]
    network_cpu = rows["network"]["cpu_s"]
    rest_cpu = sum(rows[k]["cpu_s"] for k in parts
                   if k not in ("network", "read", "sift", "match") and not k.startswith("features"))
    print(f"{'stage':>30} {'CPU s':>8} {'wall s':>8}   (per pair; {args.threads} threads; load average "
          f"{os.getloadavg()[0]:.1f})")
    for k, r in rows.items():
        print(f"{k:>30} {r['cpu_s']:>8.4f} {r['wall_s']:>8.4f}")
    first = {"after": [], "beside": []}
    for _ in range(args.repeat):
        for mode in first:
            first[mode].append(first_pair_seconds(mode == "after", p0, p1, cam0.K, cam1.K,
                                                  args.method, args.threads, args.backend))
    first_s = {k: statistics.median(v) for k, v in first.items()}
    print(f"first pair in a fresh process: network loaded after SIFT {first_s['after']:.3f} s, "
          f"beside SIFT {first_s['beside']:.3f} s ({first_s['after'] / first_s['beside']:.2f}x)")
    chosen, reason = F.sift_schedule()
    faster = wall["features, side by side"] < wall["features, one after the other"]
    print(f"SIFT schedule for this CPU: {reason}; measured faster here: "
          f"{'side by side' if faster else 'one after the other'}"
          f"{'' if faster == chosen else ' (the table disagrees: see features.SIFT_SIDE_BY_SIDE)'}")
    result = {
        "bench": "pair_stages",
        "pair": f"{tok[0]} {tok[1]}",
        "image_size": [int(img0.shape[1]), int(img0.shape[0])],
        "num_keypoints": [len(f0), len(f1)],
        "method": args.method,
        "backend": pruner.backend, "backend_reason": pruner.backend_reason,
        "precision": pruner.precision, "precision_reason": pruner.precision_reason,
        "num_inliers": int(res.num_inliers),
        "pose_error_deg": round(pose_error_deg(res.R, res.t, T[:3, :3], T[:3, 3]), 4),
        "stages": rows,
        "resize_normalize_robust_pose_cpu_s": round(rest_cpu, 4),
        "network_cpu_s": network_cpu,
        "features_side_by_side_speedup": round(wall["features, one after the other"]
                                               / wall["features, side by side"], 2),
        "features_side_by_side_identical": bool(same_features),
        "first_pair_s": {"load_after_sift": round(first_s["after"], 3),
                         "load_beside_sift": round(first_s["beside"], 3)},
        "sift_schedule": {"side_by_side": chosen, "reason": reason, "measured_side_by_side_faster": faster},
        "nn_ours_s": round(wall["match"], 5),
        "nn_bfmatcher_s": round(t_bf, 5),
        "nn_speedup_vs_bfmatcher": round(t_bf / wall["match"], 2),
        "nn_identical": bool(np.array_equal(nn_bf, m.matches[:, 1])),
        "mutual_identical": bool(np.array_equal(mutual_bf, m.mutual)),
        "ratio_max_abs_diff": float(np.abs(ratio_bf - m.ratios).max()),
        "repeat": args.repeat, "threads": args.threads,
        "load_average": round(os.getloadavg()[0], 2),
        "cv2": cv2.__version__,
        "torch": sys.modules["torch"].__version__ if "torch" in sys.modules else None,
    }
    from vsmatch.runtime.precision import cpu_description

    result["cpu"] = cpu_description()
    print(json.dumps(result))


if __name__ == "__main__":
    main()
