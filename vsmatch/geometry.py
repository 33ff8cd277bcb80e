"""Two-view geometry as small pure functions.

Conventions (as ``cv2.recoverPose``): x_cam2 = R @ x_cam1 + t, E = [t]x R, |t| = 1,
points in normalised camera coordinates unless a name says ``px``. E as a flat 9-vector is
row-major, so x2^T E x1 = e . [x2*x1, x2*y1, x2, y2*x1, y2*y1, y2, x1, y1, 1].

The batched torch functions are what the network and the losses use; the numpy ones are for
single pairs (pose recovery, errors).
"""
from __future__ import annotations

import torch
from torch import Tensor

# ----------------------------------------------------------------------------- torch, batched


def eight_point_design(x: Tensor) -> Tensor:
    """Rows of the eight-point system, in the official column order (reference §2.7).

    x: (B, N, 4) = [x1, y1, x2, y2]  ->  (B, N, 9)
    """
    x1, y1, x2, y2 = x.unbind(-1)
    ones = torch.ones_like(x1)
    return torch.stack([x2 * x1, x2 * y1, x2, y2 * x1, y2 * y1, y2, x1, y1, ones], dim=-1)


def weighted_eight_point(x: Tensor, logits: Tensor) -> Tensor:
    """Weighted eight-point solve of the official VSFormer/OANet (reference §2.7).

    x: (B, N, 4) normalised correspondences; logits: (B, 2, N), channel 0 the inlier logit,
    channel 1 the log-weight.  Weights w = sigmoid(l0) * exp(l1), normalised by sum + 1e-5.
    Returns e_hat (B, 9): the unit eigenvector of the smallest eigenvalue of X^T diag(w) X
    (upper triangle, as torch.symeig's default; sign arbitrary), with no rank-2 projection.
    """
    w = torch.sigmoid(logits[:, 0]) * torch.exp(logits[:, 1])
    w = w / (w.sum(dim=-1, keepdim=True) + 1e-5)
    X = eight_point_design(x)
    XwX = X.transpose(1, 2) @ (w.unsqueeze(-1) * X)
    _, v = torch.linalg.eigh(XwX, UPLO="U")
    e = v[:, :, 0]
    return e / e.norm(dim=1, keepdim=True)


def symmetric_epipolar_distance(x1: Tensor, x2: Tensor, E: Tensor) -> Tensor:
    """Squared symmetric epipolar distance, the official ``batch_episym`` (reference §2.8).

    x1, x2: (B, N, 2) normalised points; E: (B, 9) row-major or (B, 3, 3)  ->  (B, N)
    (x2^T E x1)^2 * (1 / ((E x1)_0^2 + (E x1)_1^2 + 1e-15) + 1 / ((E^T x2)_0^2 + (E^T x2)_1^2 + 1e-15))
    """
    E = E.reshape(-1, 3, 3)
    h1 = torch.cat([x1, torch.ones_like(x1[..., :1])], dim=-1)
    h2 = torch.cat([x2, torch.ones_like(x2[..., :1])], dim=-1)
    Ex1 = h1 @ E.transpose(1, 2)  # (B, N, 3) rows are E @ x1
    Etx2 = h2 @ E  # rows are E^T @ x2
    x2Ex1 = (h2 * Ex1).sum(-1)
    return x2Ex1**2 * (
        1.0 / (Ex1[..., 0] ** 2 + Ex1[..., 1] ** 2 + 1e-15)
        + 1.0 / (Etx2[..., 0] ** 2 + Etx2[..., 1] ** 2 + 1e-15)
    )
