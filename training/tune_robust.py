"""Tune the robust stage after the pruning on the held-out split (never on test scenes).

    python training/tune_robust.py [--weights W] [--max-size 2048] [--json OUT.json]

Runs the network once per held-out pair (strecha entry-P10, KITTI frames >= 34, dino views
>= 0034: the validation side of vsmatch/training/split.py) and then PoseLib's LO-RANSAC on several
choices of the matches it gets and of the pixel threshold, all on the same network output:

* ``kept``: the N // 4 the network keeps after its last pruning (the default, in input order);
* ``top/8``, ``top/2``: the N // 8 or N // 2 best-scored matches;
* ``p>0.5``: every match with score > 0.5 (at least 16, else the 16 best);
* ``kept+ratio``: the kept ones plus every match passing Lowe's ratio test (0.8);
each at 0.5, 1, 1.5 and 2 px. Prints AUC@5/10/20 per source and the mean AUC@5, one row per
variant, and writes them as JSON.
"""
from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path

import numpy as np

from vsmatch import robust
from vsmatch.camera import Camera, normalize_points
from vsmatch.pairs import read_pairs
from vsmatch.errors import VsmatchError
from vsmatch.evaluate import pose_auc
from vsmatch.features import FeatureCache, match_nn
from vsmatch.geometry import pose_error_deg, pose_from_essential
from vsmatch.pipeline import default_pruner
from vsmatch.side import side_array

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
HELD_OUT = {
    "strecha": r"^entry-P10/",
    "kitti": r"/0000(3[4-9]|[4-9][0-9])\.png \S*/0000(3[4-9]|[4-9][0-9])\.png$",
    "middlebury_dino": r"^dino00(3[4-9]|4[0-9])\.png dino00(3[4-9]|4[0-9])\.png$",
}
THRESHOLDS = (0.5, 1.0, 1.5, 2.0)


def selections(scores: np.ndarray, kept: np.ndarray, ratios: np.ndarray) -> dict[str, np.ndarray]:
    """The match subsets to hand to the estimator, each sorted (input order)."""
    n = len(scores)
    order = np.argsort(-scores, kind="stable")
    p = np.flatnonzero(scores > 0.5)
    return {
        "kept": np.sort(kept),
        "top/8": np.sort(order[: max(16, n // 8)]),
        "top/2": np.sort(order[: n // 2]),
        "p>0.5": np.sort(p if len(p) >= 16 else order[:16]),
        "kept+ratio": np.union1d(kept, np.flatnonzero(ratios < 0.8)),
    }


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--weights", default="default")
    ap.add_argument("--max-size", type=int, default=2048)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    pruner = default_pruner(weights=args.weights)
    cache = FeatureCache("cache/features", max_size=args.max_size)
    errs: dict[str, dict[str, list[float]]] = {}
    t0 = time.time()
    for src, pat in HELD_OUT.items():
        root = DATA / src
        pairs = [p for p in read_pairs(root / "pairs_gt.txt") if re.search(pat, f"{p.name0} {p.name1}")]
        for pr in pairs:
            f0, f1 = cache.get(root / pr.name0), cache.get(root / pr.name1)
            m = match_nn(f0.features, f1.features)
            c0, c1 = Camera(pr.K0), Camera(pr.K1)
            p0 = f0.features.keypoints[m.matches[:, 0]].astype(np.float64)
            p1 = f1.features.keypoints[m.matches[:, 1]].astype(np.float64)
            x0, x1 = normalize_points(p0, c0), normalize_points(p1, c1)
            xn = np.concatenate([x0, x1], 1).astype(np.float32)
            side = side_array(pruner.side_inputs, m.ratios, m.mutual, len(xn))
            out = pruner(xn, f0.model_image, f1.model_image, side=side) if side is not None else \
                pruner(xn, f0.model_image, f1.model_image)
            for name, idx in selections(out.scores, out.kept, m.ratios).items():
                for th in THRESHOLDS:
                    key = f"{name} @{th:g}px"
                    try:
                        E, inl = robust.estimate_essential(p0[idx], p1[idx], c0, c1, "poselib", threshold=th)
                        if E is None:
                            raise VsmatchError("no E")
                        R, t, _ = pose_from_essential(E, x0[idx], x1[idx], inl)
                        e = pose_error_deg(R, t, pr.R, pr.t)
                    except (VsmatchError, np.linalg.LinAlgError):
                        e = float("inf")
                    errs.setdefault(key, {}).setdefault(src, []).append(e if np.isfinite(e) else float("inf"))
        print(f"{src}: {len(pairs)} pairs ({time.time() - t0:.0f} s)", file=sys.stderr, flush=True)
    rows = {}
    for key, per in errs.items():
        aucs = {s: pose_auc(e) for s, e in per.items()}
        rows[key] = {"per_source": aucs, "mean_auc5": float(np.mean([a[0] for a in aucs.values()]))}
    print(f"{'variant':22s} " + " ".join(f"{s:>22s}" for s in HELD_OUT) + "  mean AUC@5")
    for key, r in sorted(rows.items(), key=lambda kv: -kv[1]["mean_auc5"]):
        cells = " ".join("{:>22s}".format(" / ".join(f"{100 * v:.1f}" for v in r["per_source"][s])) for s in HELD_OUT)
        print(f"{key:22s} {cells}  {100 * r['mean_auc5']:.1f}")
    if args.json:
        Path(args.json).write_text(json.dumps({"weights": args.weights, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
