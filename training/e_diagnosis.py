"""Where the network's eight-point weight goes, and what the eight-point makes of it (issue 10:
why ``vsformer``, the network's own E, fails on some sources); with ``--kept``, what the
default method's robust stage is given instead.

    python training/e_diagnosis.py WEIGHTS [CACHE.h5 ...] [--px 2] [--kept]

For every pair of each cache (default: the held-out validation caches), at its full N: the
median over pairs of the pose error of the network's E (``e_hat``), the share of the
eight-point weight on matches within ``--px`` pixels of the true geometry (symmetric epipolar
distance at the pair's mean focal length), and the eight-point re-solved on the network's final
matches within ``--px`` with the network's weights and with equal weights; and, for scale, on
every labelled match within ``--px`` (no network). The last line is one JSON object.

``--kept`` reports instead, per cache, the matches the network keeps (the ``vsformer+poselib``
input): median size, correct ones in it (within ``--px``) and their share of all correct ones
(recall), and AUC@5 (%) of PoseLib at 1 px (the default robust stage) on the kept matches, on
the correct kept ones only (a perfect filter of the kept set) and on every correct match (no
network: the ceiling of this estimator on these matches).
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import torch

from vsmatch.training.cache import PairCache
from vsmatch.evaluate import pose_auc
from vsmatch.geometry import pose_from_essential, weighted_eight_point
from vsmatch.model import load
from vsmatch.training.loss import label_threshold
from vsmatch.runtime.torch_backend import scores_from_output
from vsmatch.training.train import collate, pose_from_kept, solved_pose_error

VAL = ("cache/strecha_val.h5", "cache/kitti_val.h5", "cache/middlebury_dino_val.h5")


def _pose_error(E: np.ndarray, x: np.ndarray, vote: np.ndarray, it: dict) -> float:
    """Pose error (degrees) of E with the ``vote`` rows of x deciding cheirality; inf when the
    pose cannot be recovered (no candidate puts a point in front of both cameras)."""
    return solved_pose_error(lambda: pose_from_essential(E, x[:, :2], x[:, 2:], mask=vote)[:2], it)


def _solve(x: np.ndarray, w: np.ndarray, vote: np.ndarray, it: dict) -> float:
    """Pose error (degrees) of the eight-point on rows x (n,4) with weights w (n,)."""
    lg = torch.stack([torch.full((len(w),), 40.0, dtype=torch.float64),  # sigmoid = 1
                      torch.log(torch.from_numpy(w) + 1e-300)])[None]
    E = weighted_eight_point(torch.from_numpy(x)[None], lg).reshape(3, 3).numpy()
    return _pose_error(E, x, vote, it)


def diagnose(net, cache: PairCache, px: float) -> dict[str, float]:
    rows = []
    with torch.inference_mode():
        for i in range(len(cache)):
            it = cache[i]
            b = collate([it], None, np.random.default_rng(0), net.config.side_inputs)
            out = net(b["x"], b["img0"], b["img1"])
            x = it["xs"].astype(np.float64)
            th = label_threshold(it["K0"], it["K1"], px)
            l = out["w2"][0].double()
            w = (torch.sigmoid(l[0]) * torch.exp(l[1])).numpy()
            w = w / w.sum()
            idx = out["idx_prune2_orig"][0].numpy()
            good = it["ys"][idx] < th
            yh = out["y_hat"][0].double().numpy()
            vote = yh < th if (yh < th).sum() >= 5 else np.argsort(yh) < max(5, len(yh) // 10)
            E = out["e_hat"][0].double().numpy().reshape(3, 3)
            all_good = it["ys"] < th
            rows.append([
                _pose_error(E, x, vote, it),
                float(w[good].sum()),
                _solve(x[idx][good], w[good], good[good], it) if good.sum() >= 8 else np.inf,
                _solve(x[idx][good], np.ones(good.sum()), good[good], it) if good.sum() >= 8 else np.inf,
                _solve(x[all_good], np.ones(all_good.sum()), all_good[all_good], it) if all_good.sum() >= 8 else np.inf,
            ])
    med = np.median(np.array(rows), axis=0)
    return {"pairs": len(rows), "e_hat_err": med[0], "weight_within_px": med[1],
            "net_weights_on_good_err": med[2], "equal_weights_on_good_err": med[3],
            "all_labelled_err": med[4]}


def _poselib_error(it: dict, rows: np.ndarray) -> float:
    """Pose error (degrees) of PoseLib at 1 px on the given rows of the item; inf on failure."""
    if len(rows) < 5:
        return float("inf")
    return solved_pose_error(lambda: pose_from_kept(it, rows), it)


def diagnose_kept(net, cache: PairCache, px: float) -> dict[str, float]:
    """The kept set of every pair against the truth (see the module docstring, ``--kept``)."""
    sizes, errs = [], {"kept": [], "kept_correct": [], "all_correct": []}
    with torch.inference_mode():
        for i in range(len(cache)):
            it = cache[i]
            b = collate([it], None, np.random.default_rng(0), net.config.side_inputs)
            _, kept = scores_from_output(net(b["x"], b["img0"], b["img1"]), len(it["xs"]))
            correct = np.flatnonzero(it["ys"] < label_threshold(it["K0"], it["K1"], px))
            kept_correct = np.intersect1d(kept, correct)
            sizes.append([len(kept), len(kept_correct), len(kept_correct) / max(len(correct), 1)])
            for name, rows in (("kept", kept), ("kept_correct", kept_correct), ("all_correct", correct)):
                errs[name].append(_poselib_error(it, rows))
    med = np.median(np.array(sizes), axis=0)
    return {"pairs": len(sizes), "kept": float(med[0]), "correct_in_kept": float(med[1]),
            "recall": float(med[2]), **{f"auc5_{k}": 100.0 * pose_auc(v, [5])[0] for k, v in errs.items()}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("weights")
    ap.add_argument("caches", nargs="*", default=list(VAL))
    ap.add_argument("--px", type=float, default=2.0)
    ap.add_argument("--kept", action="store_true", help="diagnose the kept set (PoseLib's input) instead")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    net = load(args.weights).eval()
    res = {}
    if args.kept:
        for path in args.caches:
            r = res[path] = diagnose_kept(net, PairCache.open(path), args.px)
            print(f"{path}: {r['pairs']} pairs, median {r['kept']:.0f} kept, {r['correct_in_kept']:.0f} of them "
                  f"within {args.px:g} px ({100 * r['recall']:.0f} % of the correct ones); PoseLib AUC@5 on the "
                  f"kept {r['auc5_kept']:.1f}, on the correct kept {r['auc5_kept_correct']:.1f}, on every "
                  f"correct match {r['auc5_all_correct']:.1f}")
        print(json.dumps({"kept_diagnosis": res, "weights": args.weights, "px": args.px}))
        return 0
    for path in args.caches:
        r = diagnose(net, PairCache.open(path), args.px)
        res[path] = r
        print(f"{path}: {r['pairs']} pairs, median: network E {r['e_hat_err']:.1f} deg; "
              f"{100 * r['weight_within_px']:.0f} % of its weight within {args.px:g} px; the eight-point "
              f"on those matches {r['net_weights_on_good_err']:.1f} deg with the network's weights, "
              f"{r['equal_weights_on_good_err']:.1f} deg with equal weights; on every labelled match "
              f"{r['all_labelled_err']:.2f} deg")
    print(json.dumps({"e_diagnosis": res, "weights": args.weights, "px": args.px}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
