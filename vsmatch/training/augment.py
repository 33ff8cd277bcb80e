"""Exact geometric augmentation of a training pair: mirror the scene, turn a camera by 180°.

The real training scenes are few (two Strecha buildings, some KITTI drives, one dino, one fox)
and the network's weights fit them more than they carry over (docs/experiments.md, "The
network's own E"). These transforms make new pairs whose ground truth stays exact, because in
normalised coordinates each is a sign flip per view, ``x_k' = A_k x_k`` with
``A_k = diag(sx_k, sy_k, 1)``:

* ``mirror``: both views mirrored left-right (``A_1 = A_2 = diag(-1, 1, 1)``), the picture of
  the mirrored world: upright photos stay upright.
* ``rot180``: each view independently, with probability 1/2, turned 180° about its optical
  axis (``diag(-1, -1, 1)``): a camera held upside down, relative rolls of 180° (issue 10's
  "strong rotations").

Then ``X_2' = A_2 R A_1^T X_1' + A_2 t``: ``R' = A_2 R A_1^T``, ``t' = A_2 t`` and
``E' = det(A_2) A_2 E A_1^T`` (``[A t]x = det(A) A [t]x A^T``), which keeps ``E' = [t']x R'``.
``det(A_1) = det(A_2)`` always (a mirror is applied to both views), so ``R'`` is a rotation.
The symmetric epipolar distance is unchanged (the first two components of an epipolar line
only change sign), so the labels ``ys`` stay; the Lowe ratio and the mutual flag are
properties of the match, not of its position, and stay too. The 120x160 thumbnails are
flipped the same way (about their centre: the principal point up to a few pixels, which the
visual branch's 4x4-pixel cells do not see). K0, K1 are left as they are: training reads only
their focal lengths (``--label-px``), which the flips keep.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from vsmatch.errors import InputError

__all__ = ["AUGMENTATIONS", "augment_pair", "check_augmentations", "flip_signs"]

AUGMENTATIONS = ("mirror", "rot180")


def check_augmentations(names: Sequence[str]) -> list[str]:
    """The augmentation names, checked (an unknown one is an InputError)."""
    out = [str(n) for n in names if str(n)]
    bad = [n for n in out if n not in AUGMENTATIONS]
    if bad:
        raise InputError(f"unknown augmentation {bad[0]!r} (choose from {', '.join(AUGMENTATIONS)})")
    return out


def flip_signs(names: Sequence[str], rng: np.random.Generator) -> np.ndarray:
    """Draw one pair's flips: (2, 2) of +-1, row k = (sx, sy) of view k. Every named
    augmentation is drawn with probability 1/2 (``rot180`` once per view), in a fixed order,
    so the draw depends only on the names and the generator."""
    names = check_augmentations(names)
    s = np.ones((2, 2))
    if "mirror" in names and rng.random() < 0.5:
        s[:, 0] *= -1.0
    if "rot180" in names:
        for k in range(2):
            if rng.random() < 0.5:
                s[k] *= -1.0
    return s


def _flip_image(img: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """(3, H, W): mirror the columns where sx < 0, the rows where sy < 0."""
    if sx < 0:
        img = img[:, :, ::-1]
    if sy < 0:
        img = img[:, ::-1, :]
    return np.ascontiguousarray(img)


def augment_pair(item: dict, signs: np.ndarray) -> dict:
    """A copy of a cache item (:meth:`vsmatch.training.cache.PairCache.__getitem__`) under the
    per-view sign flips ``signs`` (2, 2) from :func:`flip_signs`: xs (N,4), virt (400,4),
    R, t, E and the thumbnails transformed; ys, ratios, mutual, K0, K1, names kept."""
    s = np.asarray(signs, np.float64).reshape(2, 2)
    if not np.all(np.abs(s) == 1.0) or np.prod(s[0]) != np.prod(s[1]):
        raise ValueError(f"flip signs must be +-1 with det(A1) = det(A2), got {s.tolist()}")
    if np.all(s == 1.0):
        return item
    a1, a2 = np.diag([*s[0], 1.0]), np.diag([*s[1], 1.0])
    col = np.concatenate([s[0], s[1]])  # per column of [x1, y1, x2, y2]
    out = dict(item)
    out["xs"] = (np.asarray(item["xs"]) * col).astype(np.asarray(item["xs"]).dtype)
    out["virt"] = (np.asarray(item["virt"]) * col).astype(np.asarray(item["virt"]).dtype)
    R, t, E = (np.asarray(item[k]) for k in ("R", "t", "E"))
    out["R"] = (a2 @ R.astype(np.float64) @ a1.T).astype(R.dtype)
    out["t"] = (a2 @ t.astype(np.float64).reshape(3)).reshape(t.shape).astype(t.dtype)
    out["E"] = (np.prod(s[1]) * (a2 @ E.astype(np.float64) @ a1.T)).astype(E.dtype)
    out["img0"] = _flip_image(np.asarray(item["img0"]), *s[0])
    out["img1"] = _flip_image(np.asarray(item["img1"]), *s[1])
    return out
