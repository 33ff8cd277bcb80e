"""Validation during training: the network's own E (the official criterion) and PoseLib on the
matches it keeps (what the default method does), as SuperGlue's pose AUC per source."""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from vsmatch import robust
from vsmatch.camera import Camera, denormalize_points
from vsmatch.errors import DegenerateGeometryError, VsmatchError
from vsmatch.evaluate import pose_auc
from vsmatch.geometry import pose_error_deg, pose_from_essential
from vsmatch.runtime.torch_backend import scores_from_output
from vsmatch.training.batches import collate
from vsmatch.training.cache import PairCache

VAL_INLIER_TH = 3e-5  # official AUC-path inlier mask on y_hat (config.thr)


def _even_subset(n: int, k: int) -> list[int]:
    if k <= 0 or k >= n:
        return list(range(n))
    return sorted({int(round(v)) for v in np.linspace(0, n - 1, k)})


def pose_from_kept(it: dict, kept: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """PoseLib at 1 px on the kept correspondences of a cache item (the default method's
    robust stage): pixels are K x of the normalised (undistorted) points."""
    x = it["xs"].astype(np.float64)
    idx = np.sort(kept)
    cam0, cam1 = Camera(it["K0"]), Camera(it["K1"])
    p0, p1 = denormalize_points(x[idx, :2], cam0), denormalize_points(x[idx, 2:], cam1)
    E, inl = robust.estimate_essential(p0, p1, cam0, cam1, "poselib", threshold=1.0)
    if E is None:
        raise np.linalg.LinAlgError("no E")
    R, t, _ = pose_from_essential(E, x[idx, :2], x[idx, 2:], inl)
    return R, t


def solved_pose_error(solve, it: dict) -> float:
    """Pose error (degrees) of ``solve()``'s (R, t) against the cache item's truth; inf when the
    solve fails (no E, no cheirality, a singular system), so a failure counts in the AUC."""
    try:
        R, t = solve()
    except (DegenerateGeometryError, VsmatchError, np.linalg.LinAlgError):
        return float("inf")
    e = pose_error_deg(R, t, it["R"], it["t"])
    return e if np.isfinite(e) else float("inf")


@torch.no_grad()
def validation_errors(net: torch.nn.Module, caches: Sequence[PairCache], max_pairs: int = 40,
                      device: str = "cpu") -> dict[str, dict[str, list[float]]]:
    """Per-pair pose errors (degrees, inf for a failure) on each validation cache:
    {name: {"e_hat": [...], "kept_poselib": [...]}}, in the pairs' order (see :func:`validate`)."""
    was_training = net.training
    net.eval()
    side_inputs = net.config.side_inputs
    res: dict[str, dict[str, list[float]]] = {}
    try:
        for cache in caches:
            errs, kp_errs = [], []
            for i in _even_subset(len(cache), max_pairs):
                it = cache[i]
                b = collate([it], None, np.random.default_rng(0), side_inputs)
                out = net(b["x"].to(device), b["img0"].to(device), b["img1"].to(device))
                E = out["e_hat"][0].double().cpu().numpy().reshape(3, 3)
                yh = out["y_hat"][0].double().cpu().numpy()
                x = it["xs"].astype(np.float64)
                mask = yh < VAL_INLIER_TH
                if mask.sum() < 5:
                    k = max(5, len(yh) // 10)
                    mask = np.zeros(len(yh), bool)
                    mask[np.argsort(yh, kind="stable")[:k]] = True
                errs.append(solved_pose_error(lambda: pose_from_essential(E, x[:, :2], x[:, 2:], mask)[:2], it))
                kp_errs.append(solved_pose_error(lambda: pose_from_kept(it, scores_from_output(out, len(x))[1]), it))
            res[Path(cache.path).stem] = {"e_hat": errs, "kept_poselib": kp_errs}
    finally:
        net.train(was_training)
    return res


def validate(net: torch.nn.Module, caches: Sequence[PairCache], max_pairs: int = 40,
             device: str = "cpu") -> dict[str, dict[str, float]]:
    """AUC@5/10/20 (fractions) per validation cache, of the network's own E and of PoseLib on
    the matches the network keeps (``kp_auc5`` ..., the default method's robust stage).

    Each pair at its full N, batch 1, eval mode. Network E: cheirality over the four candidates
    of e_hat with the points y_hat < 3e-5 voting (the official AUC path); when fewer than 5
    pass, the 10 % lowest-y_hat points vote instead (an untrained network rarely reaches 3e-5,
    and a pair with no vote would otherwise only say "failure"). Returns {name: {auc5, auc10,
    auc20, kp_auc5, kp_auc10, kp_auc20, pairs, median_err}} plus "mean" over the sources.
    """
    res: dict[str, dict[str, float]] = {}
    for name, e in validation_errors(net, caches, max_pairs, device).items():
        errs, kp_errs = e["e_hat"], e["kept_poselib"]
        a5, a10, a20 = pose_auc(errs)
        k5, k10, k20 = pose_auc(kp_errs)
        res[name] = {"auc5": a5, "auc10": a10, "auc20": a20,
                     "kp_auc5": k5, "kp_auc10": k10, "kp_auc20": k20, "pairs": float(len(errs)),
                     "median_err": float(np.median(errs)) if errs else float("inf")}
    if res:
        keys = ("auc5", "auc10", "auc20", "kp_auc5", "kp_auc10", "kp_auc20")
        res["mean"] = {k: float(np.mean([v[k] for v in res.values()])) for k in keys}
    return res
