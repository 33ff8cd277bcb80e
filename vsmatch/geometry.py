"""Two-view geometry as small pure functions.

Conventions (as ``cv2.recoverPose``): x_cam2 = R @ x_cam1 + t, E = [t]x R, |t| = 1,
points in normalised camera coordinates unless a name says ``px``. E as a flat 9-vector is
row-major, so x2^T E x1 = e . [x2*x1, x2*y1, x2, y2*x1, y2*y1, y2, x1, y1, 1].

The batched torch functions are what the network and the losses use; the numpy ones are for
single pairs (pose recovery, errors).
"""
from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

import numpy as np

from vsmatch.errors import DegenerateGeometryError

if TYPE_CHECKING:
    from torch import Tensor


class _LazyTorch:
    """``torch``, imported on first use: ``import vsmatch`` (and the ONNX backend, which
    uses the numpy functions below) must work without importing torch."""

    def __getattr__(self, name: str):
        return getattr(importlib.import_module("torch"), name)


torch = _LazyTorch()

# ----------------------------------------------------------------------------- torch, batched


def eight_point_design(x: Tensor) -> Tensor:
    """Rows of the eight-point system, in the official column order (reference §2.7).

    x: (B, N, 4) = [x1, y1, x2, y2]  ->  (B, N, 9)
    """
    x1, y1, x2, y2 = x.unbind(-1)
    ones = torch.ones_like(x1)
    return torch.stack([x2 * x1, x2 * y1, x2, y2 * x1, y2 * y1, y2, x1, y1, ones], dim=-1)


def weighted_eight_point(x: Tensor, logits: Tensor, solver: str = "eigh") -> Tensor:
    """Weighted eight-point solve of the official VSFormer/OANet (reference §2.7).

    x: (B, N, 4) normalised correspondences; logits: (B, 2, N), channel 0 the inlier logit,
    channel 1 the log-weight.  Weights w = sigmoid(l0) * exp(l1), normalised by sum + 1e-5.
    Returns e_hat (B, 9): the unit eigenvector of the smallest eigenvalue of X^T diag(w) X
    (upper triangle, as torch.symeig's default; sign arbitrary), with no rank-2 projection.
    solver: "eigh" (LAPACK, the inference path) or "jacobi" (:func:`smallest_eigenvector_jacobi`,
    plain tensor ops: ``torch.linalg.eigh`` has no ONNX operator, so exported graphs use it).

    The weights, the 9 x 9 system and its solve are float64 whatever the input precision
    (e_hat is returned in x's dtype).  The two smallest eigenvalues can be ~1e-6 of the largest
    (a weakly separated inlier set, seen on a real pair with early-training weights); float32
    rounding of X^T W X alone then moved e_hat by 3e-3 and the pose by 0.2 degrees, while
    float64 costs nothing at this size (N2 x 9).
    """
    if solver not in ("eigh", "jacobi"):
        raise ValueError(f"unknown eigen solver {solver!r} (expected 'eigh' or 'jacobi')")
    lg = logits.to(torch.float64)
    w = torch.sigmoid(lg[:, 0]) * torch.exp(lg[:, 1])
    w = w / (w.sum(dim=-1, keepdim=True) + 1e-5)
    X = eight_point_design(x.to(torch.float64))
    XwX = X.transpose(1, 2) @ (w.unsqueeze(-1) * X)
    if solver == "jacobi":
        e = smallest_eigenvector_jacobi(XwX)
    else:
        _, v = torch.linalg.eigh(XwX, UPLO="U")
        e = v[:, :, 0]
    return (e / e.norm(dim=1, keepdim=True)).to(x.dtype)


JACOBI_SWEEPS = 10


def _jacobi_rounds(n: int) -> list[list[tuple[int, int]]]:
    """Round-robin (chess tournament) schedule: n - 1 (n even) or n (n odd) rounds of disjoint
    index pairs that together visit every pair (p < q) once -- one cyclic Jacobi sweep whose
    rotations within a round commute, so each round is one matrix product."""
    m = n + n % 2  # odd n: a dummy index m - 1 sits out one pair per round
    order = list(range(m))
    rounds = []
    for _ in range(m - 1):
        pairs = [(order[i], order[m - 1 - i]) for i in range(m // 2)]
        rounds.append([(min(a, b), max(a, b)) for a, b in pairs if a < n and b < n])
        order = [order[0], order[-1], *order[1:-1]]
    return rounds


def smallest_eigenvector_jacobi(A: Tensor, sweeps: int = JACOBI_SWEEPS) -> Tensor:
    """Eigenvector of the smallest eigenvalue of symmetric (B, n, n) matrices -> (B, n).

    Fixed-count cyclic Jacobi in float64, written with matmul / gather / elementwise ops only,
    so it exports to ONNX without custom operators and with a static graph.  The matrix is
    read from its upper triangle (as ``eigh(UPLO="U")``: a float32 X^T W X is not exactly
    symmetric).  Each round applies the plane rotations of disjoint pairs at once as
    A <- J^T A J, V <- V J.  On 9 x 9 eight-point systems, 5 sweeps already agree with float64
    ``eigh`` to ~1e-13 (quadratic convergence); ``sweeps`` = 10 leaves a wide margin.
    Returned in A's dtype, unit norm, sign arbitrary.
    """
    dtype = A.dtype
    B, n, _ = A.shape
    a = A.to(torch.float64)
    upper = torch.ones(n, n, dtype=torch.float64, device=A.device).triu()
    strict = torch.ones(n, n, dtype=torch.float64, device=A.device).triu(1)
    a = a * upper + (a * strict).transpose(1, 2)
    v = torch.eye(n, dtype=torch.float64, device=A.device).expand(B, n, n)
    consts = []
    for pairs in _jacobi_rounds(n):
        k = len(pairs)
        p = [i for i, _ in pairs]
        q = [j for _, j in pairs]
        base = torch.eye(n, dtype=torch.float64)
        cmask = torch.zeros(k, n, n, dtype=torch.float64)
        smask = torch.zeros(k, n, n, dtype=torch.float64)
        for r, (i, j) in enumerate(pairs):
            base[i, i] = base[j, j] = 0.0
            cmask[r, i, i] = cmask[r, j, j] = 1.0
            smask[r, i, j], smask[r, j, i] = 1.0, -1.0
        flat = lambda rows, cols: torch.tensor([r * n + c for r, c in zip(rows, cols)], device=A.device)
        consts.append((flat(p, p), flat(q, q), flat(p, q), base.to(A.device),
                       cmask.reshape(k, n * n).to(A.device), smask.reshape(k, n * n).to(A.device)))
    for _ in range(sweeps):
        for ipp, iqq, ipq, base, cmask, smask in consts:
            af = a.reshape(B, n * n)
            app, aqq, apq = af[:, ipp], af[:, iqq], af[:, ipq]  # (B, k) each
            d = aqq - app
            # tan(theta) that zeroes a_pq, t = sgn(d) 2 a_pq / (|d| + sqrt(d^2 + 4 a_pq^2)),
            # the small root (|theta| <= pi/4) written without dividing by a_pq.
            sgn = torch.where(d < 0, -1.0, 1.0).to(torch.float64)
            den = d.abs() + torch.sqrt(d * d + 4.0 * apq * apq)
            safe = torch.where(den > 0, den, torch.ones_like(den))
            t = torch.where(den > 0, 2.0 * sgn * apq / safe, torch.zeros_like(den))
            c = torch.rsqrt(1.0 + t * t)
            s = t * c
            J = base + (c @ cmask + s @ smask).reshape(B, n, n)
            a = J.transpose(1, 2) @ a @ J
            v = v @ J
    lam = torch.diagonal(a, dim1=1, dim2=2)  # (B, n)
    i = lam.argmin(dim=1)  # (B,)
    e = torch.gather(v, 2, i.view(B, 1, 1).expand(B, n, 1)).squeeze(2)
    return e.to(dtype)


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


# ----------------------------------------------------------------------------- numpy, one pair


def skew(v: np.ndarray) -> np.ndarray:
    """(3,) -> (3, 3) cross-product matrix: skew(a) @ b == np.cross(a, b)."""
    x, y, z = np.asarray(v, dtype=np.float64).reshape(3)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def essential_from_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """E = [t̂]× R with t̂ = t / |t| (so |E|_F = √2): (3, 3), (3,) -> (3, 3) float64."""
    t = np.asarray(t, dtype=np.float64).reshape(3)
    n = np.linalg.norm(t)
    if not n > 0:
        raise DegenerateGeometryError("translation is zero: the essential matrix is undefined")
    return skew(t / n) @ np.asarray(R, dtype=np.float64).reshape(3, 3)


def epipolar_distance(x1n: np.ndarray, x2n: np.ndarray, E: np.ndarray) -> np.ndarray:
    """Squared symmetric epipolar distance, the numpy twin of ``symmetric_epipolar_distance``.

    x1n, x2n: (N, 2) normalised; E: (3, 3) or (9,)  ->  (N,) float64 (normalised units²).
    """
    E = np.asarray(E, dtype=np.float64).reshape(3, 3)
    h1 = np.concatenate([np.asarray(x1n, np.float64), np.ones((len(x1n), 1))], axis=1)
    h2 = np.concatenate([np.asarray(x2n, np.float64), np.ones((len(x2n), 1))], axis=1)
    Ex1 = h1 @ E.T
    Etx2 = h2 @ E
    x2Ex1 = (h2 * Ex1).sum(1)
    return x2Ex1**2 * (1.0 / (Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + 1e-15)
                       + 1.0 / (Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2 + 1e-15))


def sampson_distance(x1n: np.ndarray, x2n: np.ndarray, E: np.ndarray) -> np.ndarray:
    """Squared Sampson distance (N,) of normalised correspondences under E (3, 3)."""
    E = np.asarray(E, dtype=np.float64).reshape(3, 3)
    h1 = np.concatenate([np.asarray(x1n, np.float64), np.ones((len(x1n), 1))], axis=1)
    h2 = np.concatenate([np.asarray(x2n, np.float64), np.ones((len(x2n), 1))], axis=1)
    Ex1 = h1 @ E.T
    Etx2 = h2 @ E
    num = (h2 * Ex1).sum(1) ** 2
    return num / (Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2 + 1e-15)


def pose_candidates(E: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """The four (R, t) of E = [t]× R (as cv2.decomposeEssentialMat): R1,t / R1,-t / R2,t / R2,-t.

    E need not be exactly essential (the network's E has no rank-2 projection): only its
    singular vectors are used. t is unit length.
    """
    E = np.asarray(E, dtype=np.float64).reshape(3, 3)
    U, _, Vt = np.linalg.svd(E)
    if np.linalg.det(U) < 0:
        U = -U
    if np.linalg.det(Vt) < 0:
        Vt = -Vt
    W = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    R1 = U @ W @ Vt
    R2 = U @ W.T @ Vt
    t = U[:, 2] / np.linalg.norm(U[:, 2])
    return [(R1, t), (R1, -t), (R2, t), (R2, -t)]


def _depths(R: np.ndarray, t: np.ndarray, h1: np.ndarray, h2: np.ndarray):
    """Least-squares depths (z1, z2) of each correspondence under x2 ~ R x1 + t."""
    Rx1 = h1 @ R.T  # (N, 3)
    a = np.cross(h2, Rx1)  # z1 * (x2 × R x1) = -(x2 × t)
    b = np.cross(h2, t[None, :])
    den = (a * a).sum(1)
    with np.errstate(divide="ignore", invalid="ignore"):
        z1 = -(a * b).sum(1) / den
    z1 = np.where(den > 1e-30, z1, np.nan)  # parallel rays: depth undefined
    z2 = z1 * Rx1[:, 2] + t[2]
    return z1, z2


def recover_pose(
    E: np.ndarray, x1n: np.ndarray, x2n: np.ndarray, mask: np.ndarray | None = None,
    max_depth: float = 50.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Like cv2.recoverPose: the candidate of E with the most points in front of both cameras.

    x1n, x2n: (N, 2) normalised; mask: optional (N,) bool, only these points vote.
    A point passes when both depths are in (0, max_depth) (OpenCV's distanceThresh = 50,
    in units of the unit baseline: farther points decide nothing about the sign of t).
    Returns R (3, 3), t (3,) unit, passing (N,) bool (subset of mask), count.
    """
    x1n = np.asarray(x1n, dtype=np.float64).reshape(-1, 2)
    x2n = np.asarray(x2n, dtype=np.float64).reshape(-1, 2)
    n = len(x1n)
    m = np.ones(n, bool) if mask is None else np.asarray(mask).reshape(-1).astype(bool)
    h1 = np.concatenate([x1n, np.ones((n, 1))], axis=1)
    h2 = np.concatenate([x2n, np.ones((n, 1))], axis=1)
    best = None
    for R, t in pose_candidates(E):
        z1, z2 = _depths(R, t, h1, h2)
        with np.errstate(invalid="ignore"):
            ok = m & (z1 > 0) & (z2 > 0) & (z1 < max_depth) & (z2 < max_depth)
        c = int(ok.sum())
        if best is None or c > best[3]:
            best = (R, t, ok, c)
    assert best is not None
    return best


def pose_from_essential(
    E: np.ndarray, x1n: np.ndarray, x2n: np.ndarray, mask: np.ndarray | None = None,
    max_depth: float = 50.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(R, t) from E with the cheirality check over all four candidates.

    x1n, x2n: (N, 2) normalised; mask: optional (N,) bool of the points allowed to vote.
    Returns R (3, 3), t (3,) with |t| = 1 and x2 = R x1 + t, and the (N,) bool mask of the
    points that pass cheirality (see ``recover_pose``). Raises DegenerateGeometryError when
    no point passes.
    """
    R, t, ok, count = recover_pose(E, x1n, x2n, mask, max_depth)
    if count == 0:
        raise DegenerateGeometryError("no pose candidate puts any point in front of both cameras")
    return R, t, ok


def fundamental_from_essential(E: np.ndarray, K0: np.ndarray, K1: np.ndarray) -> np.ndarray:
    """F = K1⁻ᵀ E K0⁻¹ (x1ᵀ F x0 = 0 in pixels), scaled to unit Frobenius norm; a zero (or
    non-finite) F is returned as it is instead of dividing by its norm."""
    F = np.linalg.inv(K1).T @ np.asarray(E, np.float64).reshape(3, 3) @ np.linalg.inv(K0)
    n = np.linalg.norm(F)
    return F / n if n > 0 and np.isfinite(n) else F


def sampson_sq(F: np.ndarray, p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
    """Squared Sampson distances of (N, 2) matches p0 -> p1 under F (x1ᵀ F x0 = 0): pixels²
    for pixel points and a fundamental matrix, normalised units² for normalised points and E."""
    x0 = np.c_[p0, np.ones(len(p0))]
    x1 = np.c_[p1, np.ones(len(p1))]
    Fx0 = x0 @ np.asarray(F, np.float64).T
    Ftx1 = x1 @ np.asarray(F, np.float64)
    num = np.sum(x1 * Fx0, axis=1) ** 2
    den = Fx0[:, 0] ** 2 + Fx0[:, 1] ** 2 + Ftx1[:, 0] ** 2 + Ftx1[:, 1] ** 2
    return num / np.maximum(den, 1e-300)


def rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """Angle of R_estᵀ R_gt in degrees, in [0, 180].

    Computed as 2·asin(|R_est − R_gt|_F / √8), which equals acos((tr − 1)/2) but keeps
    full precision for small angles.
    """
    d = np.linalg.norm(np.asarray(R_est, np.float64) - np.asarray(R_gt, np.float64))
    return float(np.degrees(2.0 * np.arcsin(np.clip(d / np.sqrt(8.0), 0.0, 1.0))))


def translation_error_deg(t_est: np.ndarray, t_gt: np.ndarray) -> float:
    """Sign-agnostic angle between translation directions in degrees, in [0, 90].

    min(a, 180 − a) with a the angle between t_est and t_gt (E fixes t only up to sign).
    NaN when either vector is zero (the direction is undefined).
    """
    a = np.asarray(t_est, np.float64).reshape(3)
    b = np.asarray(t_gt, np.float64).reshape(3)
    if not (np.linalg.norm(a) > 0 and np.linalg.norm(b) > 0):
        return float("nan")
    ang = float(np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b)), float(a @ b))))
    return min(ang, 180.0 - ang)


def pose_error_deg(R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray) -> float:
    """max(rotation error, translation-direction error) in degrees (the AUC/mAP error);
    NaN when the translation error is undefined."""
    er = rotation_error_deg(R_est, R_gt)
    et = translation_error_deg(t_est, t_gt)
    return float("nan") if np.isnan(et) else max(er, et)
