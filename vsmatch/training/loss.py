"""Training loss of VSFormer: classification over the five logit sets + essential loss.

This is the official ``models/loss.py`` (itself CLNet's ``MatchLoss``), reference §4:

* **Classification** (§4.1), summed (not averaged) over the 5 logit sets
  ``[w0_it1 (B,N), w1_it1 (B,N), w0_it2 (B,N1), w1_it2 (B,N1), w2_mask (B,N2)]``.
  For each set, with d the ground-truth symmetric epipolar distance of the correspondences it
  scores: label = d < 1e-4; per-sample class balance ``pos_weight = max(#neg/#pos, 1)`` (counts
  clamped to >= 1); an adaptive temperature ``tau = exp(-|d - 1e-4| / 1e-4)`` for positives and
  1 for negatives that **multiplies the logit** (not the loss); BCE-with-logits, mean over B*n.
* **Essential** (§4.2): the squared symmetric epipolar distance of the 400 virtual
  correspondences (already corrected onto the ground-truth geometry) under the network's
  ``e_hat``, clamped at 0.1, mean over B*400.
* **Total** (§4.3): ``1.0 * L_cls + 0.5 * L_e`` once ``step >= essential_warmup``.

Label threshold in pixels (an option; the official 1e-4 by default)
--------------------------------------------------------------------
1e-4 is a squared distance in *normalised* units, so its size in pixels is f·1e-2: about 7 px on
KITTI (f 719), 14 px on Strecha at 1536 px wide (f 1380) and 33 px on Middlebury dino (f 3310),
where it labels ~577 of 2000 matches correct when ~125 lie within 1 px, and the eight-point on
that labelled set misses the pose by 82° (median; 3.9° within 2 px). ``MatchLoss`` therefore
takes an optional per-sample threshold ``th`` (B,): training with ``--label-px P`` passes
``(P / f)²`` with f the pair's mean focal length (:func:`label_threshold`), the same P pixels on
every source. The temperature keeps its official form with that threshold in place of 1e-4.

Warm-up counted in real iterations
----------------------------------
The official trainer feeds the loss a buggy step counter (reference §4.3): it starts each epoch
at ``(epoch-1) * len(train_dataset)`` (a count of *pairs*) and adds ``step * num_gpus``
*cumulatively*, so the essential term switches on after ~1.1k steps in epoch 0, off again at the
start of epoch 1, and always on afterwards. We deliberately do **not** copy that quirk: ``step``
here is the number of optimiser steps already taken (real iterations), and the essential term is
on for every step ``>= essential_warmup``. This is the documented intent of the official config
(``loss_essential_init_iter`` = 20000 iterations) and is reproducible under resume.

Labels of the pruned stages come from gathering ``y`` with the model's own pruning indices:
``y1 = y[idx_prune1]`` (B,N1) and ``y2 = y[idx_prune2_orig]`` (B,N2), which is exactly what the
official forward computes when it carries ``y`` through the pruning.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from vsmatch.camera import Camera
from vsmatch.geometry import symmetric_epipolar_distance
from vsmatch.robust import mean_focal

__all__ = ["MatchLoss", "LossConfig", "stage_labels", "classification_term", "essential_term",
           "label_threshold"]


@dataclass(frozen=True)
class LossConfig:
    """Loss hyper-parameters; defaults are the official ``config.py`` values (reference §1.3)."""

    obj_geod_th: float = 1e-4  # label threshold on the squared symmetric epipolar distance
    ess_loss_margin: float = 0.1  # clamp of the essential loss
    loss_classif: float = 1.0
    loss_essential: float = 0.5
    essential_warmup: int = 20000  # real optimiser steps before the essential term switches on


def stage_labels(out: dict, y: Tensor) -> list[Tensor]:
    """Ground-truth distances for each of the five logit sets.

    out: the model's output dict (needs ``idx_prune1`` (B,N1) into 0..N-1 and
    ``idx_prune2_orig`` (B,N2) into 0..N-1); y: (B,N) ground-truth epipolar distances.
    Returns ``[y, y, y1 (B,N1), y1, y2 (B,N2)]``.
    """
    y1 = torch.gather(y, 1, out["idx_prune1"].long())
    y2 = torch.gather(y, 1, out["idx_prune2_orig"].long())
    return [y, y, y1, y1, y2]


def label_threshold(K0, K1, pixels: float) -> float:
    """The squared normalised distance that is ``pixels`` px at the pair's mean focal length.

    K0, K1: (3,3) intrinsics; f is ``robust.mean_focal``'s (the factor that turns the robust
    stage's pixel threshold into normalised units); the label is ``d < (pixels / f)**2``.
    Raises IntrinsicsError for an invalid K (e.g. a non-positive focal length).
    """
    return (float(pixels) / mean_focal(Camera(K0), Camera(K1))) ** 2


def classification_term(logit: Tensor, d: Tensor, th: float | Tensor = 1e-4) -> Tensor:
    """One logit set's balanced, temperature-scaled BCE (reference §4.1).

    logit: (B,n) raw logits; d: (B,n) ground-truth squared symmetric epipolar distances;
    th: the label threshold, a float or one per sample (B,1).
    Returns a scalar: mean over B*n of BCE_with_logits(tau * logit, d < th, pos_weight).
    """
    is_pos = (d < th).to(logit.dtype)
    is_neg = (d >= th).to(logit.dtype)
    with torch.no_grad():
        # relu(c - 1) + 1 == max(c, 1): avoids division by zero without changing c >= 1.
        pos_num = F.relu(is_pos.sum(-1, keepdim=True) - 1) + 1
        neg_num = F.relu(is_neg.sum(-1, keepdim=True) - 1) + 1
        pos_weight = torch.clamp(neg_num / pos_num, min=1.0)  # (B,1), broadcast over n
        tau = torch.exp(-torch.abs(d - th) / th) * is_pos + is_neg
    return F.binary_cross_entropy_with_logits(tau * logit, is_pos, pos_weight=pos_weight)


def essential_term(e_hat: Tensor, virtual_points: Tensor, margin: float = 0.1) -> Tensor:
    """Clamped epipolar distance of the virtual correspondences (reference §4.2).

    e_hat: (B,9) the network's essential matrix (row-major, any sign/scale — the distance is
    scale-invariant); virtual_points: (B,400,4) [x1,y1,x2,y2] on the ground-truth geometry.
    Returns mean(min(d, margin)) over B*400.
    """
    vp = virtual_points.to(e_hat.dtype)
    d = symmetric_epipolar_distance(vp[..., :2], vp[..., 2:], e_hat)
    return torch.clamp(d, max=margin).mean()


class MatchLoss:
    """``MatchLoss(cfg)(out, y, virtual_points, step) -> (total, terms)``.

    out: model output dict with ``logits`` (5 tensors), ``idx_prune1``, ``idx_prune2_orig``,
    ``e_hat`` (B,9); y: (B,N) ground-truth distances; virtual_points: (B,400,4); step: number of
    optimiser steps already taken (real iterations, see the module docstring); th: optional
    label thresholds (B,) on y, one per pair (default: ``cfg.obj_geod_th`` for all).
    ``terms`` holds detached scalars: ``cls`` (summed classification), ``cls0``..``cls4`` (per
    set), ``ess`` (the essential term, computed and logged even before it is switched on),
    ``ess_on`` (1.0 / 0.0) and ``total``.
    """

    def __init__(self, cfg: LossConfig | None = None, **overrides: float) -> None:
        base = cfg or LossConfig()
        self.cfg = LossConfig(**{**base.__dict__, **overrides}) if overrides else base

    def __call__(
        self, out: dict, y: Tensor, virtual_points: Tensor, step: int, th: Tensor | None = None
    ) -> tuple[Tensor, dict[str, float]]:
        cfg = self.cfg
        labels = stage_labels(out, y)
        th_b = cfg.obj_geod_th if th is None else th.to(y.dtype).reshape(-1, 1)
        terms: dict[str, float] = {}
        cls = torch.zeros((), dtype=out["logits"][0].dtype, device=y.device)
        for i, (logit, d) in enumerate(zip(out["logits"], labels)):
            t = classification_term(logit, d, th_b)
            terms[f"cls{i}"] = float(t.detach())
            cls = cls + t
        ess = essential_term(out["e_hat"], virtual_points, cfg.ess_loss_margin)
        ess_on = step >= cfg.essential_warmup
        total = cfg.loss_classif * cls
        if ess_on:
            total = total + cfg.loss_essential * ess
        terms.update(
            cls=float(cls.detach()),
            ess=float(ess.detach()),
            ess_on=1.0 if ess_on else 0.0,
            total=float(total.detach()),
        )
        return total, terms
