"""The pruner interface every backend implements: its output type, the side columns of its
input, and the input checks both backends share (the same bad input raises the same error)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from vsmatch.errors import InputError, TooFewMatchesError, VsmatchError


@dataclass
class PrunerOutput:
    """What a pruner gives for one pair of N correspondences.

    scores (N,) float32 in [0, 1], the inlier probability of each input correspondence;
    E (3, 3) float64, the network's essential matrix (weighted eight-point, no rank-2
    projection, sign arbitrary); kept (K,) int64 indices into 0..N-1 of the correspondences
    the network keeps after its last pruning, ordered by decreasing score; epi (N,) float64,
    the squared symmetric epipolar distance of every input correspondence under E
    (normalised units², as the official ``y_hat``).
    """

    scores: np.ndarray
    E: np.ndarray
    kept: np.ndarray
    epi: np.ndarray


class Pruner(Protocol):
    side_inputs: tuple[str, ...]

    def __call__(self, xn: np.ndarray, img0: np.ndarray, img1: np.ndarray,
                 side: np.ndarray | None = None) -> PrunerOutput: ...


def with_side(xn: np.ndarray, side: np.ndarray | None, side_inputs: tuple[str, ...]) -> np.ndarray:
    """The network's x rows: (N, 4) coordinates followed by the (N, k) side columns."""
    k = len(side_inputs)
    if k == 0:
        if side is not None and np.asarray(side).size:
            raise VsmatchError("these weights take no side inputs")
        return xn
    side = None if side is None else np.asarray(side, np.float32)
    if side is None or side.shape != (xn.shape[0], k):
        got = None if side is None else side.shape
        raise VsmatchError(f"these weights need side inputs {list(side_inputs)}: side must be "
                           f"({xn.shape[0]}, {k}), got {got}")
    return np.ascontiguousarray(np.concatenate([xn, side], axis=1), dtype=np.float32)


#: The network's image input, (3, H, W) RGB 0-255 (features.model_image).
MODEL_IMAGE_SHAPE = (3, 120, 160)


def checked_input(xn: np.ndarray, img0: np.ndarray, img1: np.ndarray, min_points: int
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The pruner's inputs as float32 arrays, checked the same way for every backend:
    InputError for a bad shape or non-finite coordinates, TooFewMatchesError under
    ``min_points`` correspondences."""
    xn = np.asarray(xn, np.float32)
    if xn.ndim != 2 or xn.shape[1] != 4:
        raise InputError(f"pruner input must be (N, 4) normalised correspondences, got {xn.shape}")
    if xn.shape[0] < min_points:
        raise TooFewMatchesError(f"VSFormer needs at least {min_points} correspondences, got {xn.shape[0]}")
    if not np.isfinite(xn).all():
        raise InputError("pruner input holds NaN or infinite coordinates")
    imgs = []
    for i, img in enumerate((img0, img1)):
        a = np.asarray(img, np.float32)
        if a.shape != MODEL_IMAGE_SHAPE:
            raise InputError(f"model image {i + 1} must be (3, 120, 160) RGB 0-255, got {a.shape}")
        imgs.append(a)
    return xn, imgs[0], imgs[1]
