"""Time each stage of the pair flow on a real Strecha pair; compare NN matchers.

    python bench/pair_stages.py [--data ../shared/data] [--pair 0] [--repeat 5] [--method magsac]

Stages: read, SIFT, model-image resize, NN matching, normalisation, robust estimation and
pose recovery (median of --repeat runs each, same process). For the NN matching our exact
matcher (``features.match_nn``: float32 BLAS distance matrix, argmin, second minimum, mutual
check) is compared with ``cv2.BFMatcher(NORM_L2).knnMatch(k=2)`` + a reverse NN pass for the
mutual flag, on the same descriptors; the two must agree on every nearest neighbour.
Ends by printing one JSON line.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from vsmatch import features as F  # noqa: E402
from vsmatch import robust  # noqa: E402
from vsmatch.camera import Camera, normalize_points  # noqa: E402
from vsmatch.geometry import pose_error_deg, pose_from_essential  # noqa: E402


def timed(fn, repeat: int):
    out, times = None, []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return out, statistics.median(times)


def bf_match(d0: np.ndarray, d1: np.ndarray):
    bf = cv2.BFMatcher(cv2.NORM_L2)
    knn = bf.knnMatch(d0, d1, k=2)
    back = bf.match(d1, d0)
    nn = np.array([k[0].trainIdx for k in knn])
    ratio = np.array([k[0].distance / max(k[1].distance, 1e-12) for k in knn])
    rev = np.array([m.trainIdx for m in back])
    return nn, ratio, rev[nn] == np.arange(len(d0))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(REPO.parent / "shared" / "data"))
    ap.add_argument("--pair", type=int, default=0, help="line of strecha/pairs_gt.txt (0-based)")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--method", default="magsac", choices=robust.METHODS)
    args = ap.parse_args()

    folder = Path(args.data) / "strecha"
    lines = [ln for ln in (folder / "pairs_gt.txt").read_text().splitlines()
             if ln.strip() and not ln.startswith("#")]
    tok = lines[args.pair].split()
    v = np.array([float(x) for x in tok[4:]])
    cam0, cam1 = Camera(v[0:9].reshape(3, 3)), Camera(v[9:18].reshape(3, 3))
    T = v[18:34].reshape(4, 4)
    p0, p1 = folder / tok[0], folder / tok[1]

    t: dict[str, float] = {}
    img0, t["read"] = timed(lambda: F.load_image(p0), args.repeat)
    img1 = F.load_image(p1)
    f0, t["sift"] = timed(lambda: F.detect(img0), args.repeat)
    f1 = F.detect(img1)
    _, t["resize"] = timed(lambda: F.model_image(img0), args.repeat)
    m, t["match"] = timed(lambda: F.match_nn(f0, f1), args.repeat)
    (nn_bf, ratio_bf, mutual_bf), t_bf = timed(lambda: bf_match(f0.descriptors, f1.descriptors),
                                               args.repeat)
    _, t_knn = timed(lambda: cv2.BFMatcher(cv2.NORM_L2).knnMatch(f0.descriptors, f1.descriptors,
                                                                 k=2), args.repeat)
    a = f0.keypoints[m.matches[:, 0]].astype(np.float64)
    b = f1.keypoints[m.matches[:, 1]].astype(np.float64)
    (x0, x1), t["normalize"] = timed(lambda: (normalize_points(a, cam0), normalize_points(b, cam1)),
                                     args.repeat)
    (E, mask), t["robust"] = timed(
        lambda: robust.estimate_essential(a, b, cam0, cam1, args.method), args.repeat)
    (R, tt, _), t["pose"] = timed(lambda: pose_from_essential(E, x0, x1, mask=mask), args.repeat)
    # SIFT and the robust step run for both images / once per pair: report per pair.
    per_pair = {"read": 2 * t["read"], "sift": 2 * t["sift"], "resize": 2 * t["resize"],
                "match": t["match"], "normalize": t["normalize"], "robust": t["robust"],
                "pose": t["pose"]}
    per_pair["total"] = sum(per_pair.values())
    result = {
        "bench": "pair_stages",
        "pair": f"{tok[0]} {tok[1]}",
        "image_size": [int(img0.shape[1]), int(img0.shape[0])],
        "num_keypoints": [len(f0), len(f1)],
        "method": args.method,
        "num_inliers": int(mask.sum()),
        "pose_error_deg": round(pose_error_deg(R, tt, T[:3, :3], T[:3, 3]), 4),
        "seconds_per_pair": {k: round(x, 5) for k, x in per_pair.items()},
        "nn_ours_s": round(t["match"], 5),
        "nn_bfmatcher_s": round(t_bf, 5),
        "nn_bfmatcher_knn_only_s": round(t_knn, 5),
        "nn_speedup_vs_bfmatcher": round(t_bf / t["match"], 2),
        "nn_identical": bool(np.array_equal(nn_bf, m.matches[:, 1])),
        "mutual_identical": bool(np.array_equal(mutual_bf, m.mutual)),
        "ratio_max_abs_diff": float(np.abs(ratio_bf - m.ratios).max()),
        "repeat": args.repeat,
        "cv2": cv2.__version__,
        "threads": cv2.getNumThreads(),
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
