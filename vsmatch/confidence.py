"""A calibrated verdict on a pose: the probability that it is right.

``PoseResult.confidence`` is the probability that max(rotation error, translation-direction
error) < 5° (``THRESHOLD_DEG``), from a logistic model on what is known at inference
(:func:`statistics`, the names in ``FEATURES``): the inlier count and share, the network's scores
of the inliers, the Lowe ratios and mutual flags of the inliers, how far a second, independent
hypothesis (:func:`alternative_pose`) disagrees with the pose, how much of the images the inliers
cover, whether one homography explains the inliers (a plane or a rotation), the parallax of the
inliers, their residuals, the uncertainty of the pose that the inliers leave
(:func:`pose_uncertainty`), where the intrinsics came from and, without K, the spread of the
focal length estimate. Numpy (and OpenCV) only.

Two models ship in ``vsmatch/weights/confidence.json``, beside the weights they were fitted with
(its ``weights_sha256``; docs/confidence.md has the fit and the calibration tables):

* ``network``: every feature, for vsformer methods run with those weights;
* ``agnostic``: every feature but the network's scores, for the classic methods (no network ran)
  and for vsformer methods with any other weights (an adapted or an official file: its scores
  mean something else, so they are not used; the rest of the evidence still is).

The file is read once per process. A ``confidence.json`` that is missing or unreadable gives
``confidence`` None (and a method that cannot be scored is never given a made-up number).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vsmatch import robust
from vsmatch.camera import Camera
from vsmatch.errors import VsmatchError
from vsmatch.geometry import pose_from_essential, sampson_distance

THRESHOLD_DEG = 5.0
COEFFICIENTS_FILE = Path(__file__).resolve().parent / "weights" / "confidence.json"
COEFFICIENTS_VERSION = 1
# Below this a `vsmatch pair` prints a warning (docs/confidence.md).
WARN_BELOW = 0.5
_GRID = 8  # inlier coverage: cells of an 8 x 8 grid over the keypoints' bounding box
_NO_ALT_DEG = 90.0  # disagreement recorded when there is no second hypothesis
_LOWE = 0.8

# The features, in the order of the coefficients. The first group needs the network's scores.
NETWORK_FEATURES = ("score_inliers", "score_sum")
FEATURES = NETWORK_FEATURES + (
    "log_inliers", "inlier_share", "inlier_share_all", "ratio_inliers", "mutual_inliers",
    "alt_disagreement", "alt_support", "no_alt", "coverage", "homography_share",
    "log_parallax", "residual", "log_sd_rotation", "log_sd_translation", "k_estimated", "k_prior", "k_exif", "focal_spread",
    "family_vsformer", "family_ratio", "robust_ransac", "robust_none",
)
AGNOSTIC_FEATURES = tuple(f for f in FEATURES if f not in NETWORK_FEATURES)


def _angle_deg(R: np.ndarray) -> float:
    c = (np.trace(R) - 1.0) / 2.0
    return math.degrees(math.acos(float(np.clip(c, -1.0, 1.0))))


def pose_disagreement(R0: np.ndarray, t0: np.ndarray, R1: np.ndarray, t1: np.ndarray) -> float:
    """max(rotation angle between the two, angle between the translation directions, sign-agnostic)
    in degrees: the pose error of one pose measured against the other."""
    a = np.asarray(t0, np.float64).reshape(3)
    b = np.asarray(t1, np.float64).reshape(3)
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    ct = abs(float(a @ b)) / (na * nb) if na > 0 and nb > 0 else 0.0
    et = math.degrees(math.acos(min(1.0, ct)))
    return max(_angle_deg(np.asarray(R0) @ np.asarray(R1).T), et)


@dataclass
class Alternative:
    """A second pose of the pair from another set of matches (PoseLib): R, t, and the indices
    of its inliers among the M input matches."""

    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray


def alternative_pose(p0: np.ndarray, p1: np.ndarray, x0n: np.ndarray, x1n: np.ndarray,
                     ratios: np.ndarray | None, mutual: np.ndarray | None, cam0: Camera,
                     cam1: Camera, prefix: str, threshold: float) -> Alternative | None:
    """The independent hypothesis a pose is compared with: PoseLib on the ratio test's survivors
    (for the network's kept set and for all matches), or on the mutual nearest neighbours (for
    the ratio test's survivors). None when that set is too small or gives no pose."""
    M = len(p0)
    r = np.full(M, np.nan) if ratios is None else np.asarray(ratios, np.float64).reshape(M)
    if prefix == "ratio":
        sel = np.zeros(M, bool) if mutual is None else np.asarray(mutual, bool).reshape(M)
    else:
        sel = r < _LOWE
    idx = np.flatnonzero(sel)
    if len(idx) < 2 * robust.MIN_POINTS:
        return None
    idx = idx[np.argsort(np.where(np.isfinite(r[idx]), r[idx], 1.0), kind="stable")]
    rob = "poselib" if robust.poselib_available() else "magsac"
    try:
        E, m = robust.estimate_essential(p0[idx], p1[idx], cam0, cam1, rob, threshold=threshold)
        if E is None or m.sum() < robust.MIN_POINTS:
            return None
        R, t, _ = pose_from_essential(E, x0n[idx], x1n[idx], mask=m)
    except Exception:  # noqa: BLE001 - no second hypothesis is evidence too (no_alt), never fatal
        return None
    return Alternative(R, t, idx[m])


def _coverage(pts: np.ndarray, all_pts: np.ndarray) -> float:
    """Share of the grid cells holding any keypoint that hold an inlier."""
    if len(pts) == 0 or len(all_pts) == 0:
        return 0.0
    lo, hi = all_pts.min(axis=0), all_pts.max(axis=0)
    span = np.maximum(hi - lo, 1e-9)

    def cells(p: np.ndarray) -> set:
        c = np.clip(((p - lo) / span * _GRID).astype(int), 0, _GRID - 1)
        return set(map(tuple, c))

    return len(cells(pts)) / max(len(cells(all_pts)), 1)


_MAX_SD_POINTS = 400  # inliers the uncertainty is computed on (an even subsample beyond)


def _sampson_signed(x0: np.ndarray, x1: np.ndarray, E: np.ndarray) -> np.ndarray:
    """x1ᵀ E x0 over its first-order standard deviation (normalised units), per match."""
    a = np.c_[x0, np.ones(len(x0))]
    b = np.c_[x1, np.ones(len(x1))]
    Ea, Eb = a @ E.T, b @ E
    den = np.sqrt(Ea[:, 0] ** 2 + Ea[:, 1] ** 2 + Eb[:, 0] ** 2 + Eb[:, 1] ** 2)
    return np.sum(b * Ea, axis=1) / np.maximum(den, 1e-12)


def pose_uncertainty(x0: np.ndarray, x1: np.ndarray, R: np.ndarray, t: np.ndarray,
                     sigma_floor: float) -> tuple[float, float]:
    """(rotation, translation direction) standard deviations in degrees that the inliers leave
    the pose: the Gauss-Newton covariance sigma² (JᵀJ)⁻¹ of the Sampson residuals over the
    pose's 5 degrees of freedom (rotation vector; translation on its tangent plane), sigma² the
    residuals' own variance (at least ``sigma_floor``², normalised units). A small baseline or
    inliers bunched in one place leave the translation direction loose: what this measures."""
    n = len(x0)
    if n < 8:
        return 180.0, 180.0
    if n > _MAX_SD_POINTS:
        idx = np.linspace(0, n - 1, _MAX_SD_POINTS).astype(int)
        x0, x1, n = x0[idx], x1[idx], _MAX_SD_POINTS
    R = np.asarray(R, np.float64)
    t = np.asarray(t, np.float64).reshape(3) / max(np.linalg.norm(t), 1e-12)
    B = np.linalg.svd(t.reshape(1, 3))[2][1:]  # two unit vectors orthogonal to t

    def residuals(theta: np.ndarray) -> np.ndarray:
        Rw = cv2.Rodrigues(theta[:3].reshape(3, 1))[0] @ R
        tw = t + B.T @ theta[3:]
        tw = tw / np.linalg.norm(tw)
        tx = np.array([[0, -tw[2], tw[1]], [tw[2], 0, -tw[0]], [-tw[1], tw[0], 0]])
        return _sampson_signed(x0, x1, tx @ Rw)

    r0 = residuals(np.zeros(5))
    h = 1e-6
    J = np.empty((n, 5))
    for k in range(5):
        d = np.zeros(5)
        d[k] = h
        J[:, k] = (residuals(d) - residuals(-d)) / (2 * h)
    sigma2 = max(float(r0 @ r0) / max(n - 5, 1), sigma_floor**2)
    try:
        C = sigma2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        return 180.0, 180.0
    sd = [math.degrees(math.sqrt(max(float(np.trace(C[a:b, a:b])), 0.0))) for a, b in ((0, 3), (3, 5))]
    return min(sd[0], 180.0), min(sd[1], 180.0)


def _homography_share(q0: np.ndarray, q1: np.ndarray, threshold: float) -> float:
    """Share of the inliers that one homography explains within 2 x the threshold (RANSAC)."""
    if len(q0) < 8:
        return 1.0
    H, mask = cv2.findHomography(q0.astype(np.float64), q1.astype(np.float64), cv2.RANSAC,
                                 2.0 * float(threshold), maxIters=2000, confidence=0.999)
    if H is None or mask is None:
        return 0.0
    return float(np.asarray(mask).mean())


def statistics(p0: np.ndarray, p1: np.ndarray, x0n: np.ndarray, x1n: np.ndarray,
               R: np.ndarray, t: np.ndarray, E: np.ndarray, inliers: np.ndarray,
               candidates: np.ndarray, scores: np.ndarray | None, ratios: np.ndarray | None,
               mutual: np.ndarray | None, focal: float, threshold: float, prefix: str,
               rob: str | None, alt: Alternative | None) -> dict[str, float]:
    """The geometric features of one pose (every name of ``FEATURES`` but the intrinsics' ones,
    which :func:`intrinsics_statistics` adds). p0, p1 (M, 2) pixels and x0n, x1n (M, 2)
    normalised points of all M matches; inliers, candidates (M,) bool; scores (M,) the network's
    (None for classic methods); focal: the mean focal length (pixels per normalised unit)."""
    M = len(p0)
    inl = np.asarray(inliers, bool).reshape(M)
    n, nc = int(inl.sum()), int(np.asarray(candidates, bool).sum())
    r = np.full(M, np.nan) if ratios is None else np.asarray(ratios, np.float64).reshape(M)
    r = np.where(np.isfinite(r), r, 1.0)
    mu = np.zeros(M, bool) if mutual is None else np.asarray(mutual, bool).reshape(M)
    s: dict[str, float] = {
        "log_inliers": math.log1p(n),
        "inlier_share": n / max(nc, 1),
        "inlier_share_all": n / max(M, 1),
        "ratio_inliers": float(np.median(r[inl])) if n else 1.0,
        "mutual_inliers": float(mu[inl].mean()) if n else 0.0,
        "family_vsformer": float(prefix == "vsformer"),
        "family_ratio": float(prefix == "ratio"),
        "robust_ransac": float(rob == "ransac"),
        "robust_none": float(rob is None),
        "log_candidates": math.log1p(nc),
    }
    if scores is not None and prefix == "vsformer":
        sc = np.asarray(scores, np.float64).reshape(M)
        s["score_inliers"] = float(sc[inl].mean()) if n else 0.0
        s["score_sum"] = math.log1p(float(sc.sum()))
        cand = np.asarray(candidates, bool).reshape(M)
        s["score_candidates"] = float(sc[cand].mean()) if cand.any() else 0.0
    if alt is None:
        s["alt_disagreement"], s["alt_support"], s["no_alt"] = math.log1p(_NO_ALT_DEG), 0.0, 1.0
    else:
        s["alt_disagreement"] = math.log1p(pose_disagreement(R, t, alt.R, alt.t))
        thr_n = float(threshold) / focal
        d = sampson_distance(x0n[alt.inliers], x1n[alt.inliers], np.asarray(E, np.float64))
        s["alt_support"] = float((d < thr_n**2).mean()) if len(d) else 0.0
        s["no_alt"] = 0.0
        s["alt_inlier_ratio"] = len(alt.inliers) / max(n, 1)
    s["coverage"] = min(_coverage(p0[inl], p0), _coverage(p1[inl], p1))
    s["homography_share"] = _homography_share(p0[inl], p1[inl], threshold)
    if n:
        a = np.c_[x0n[inl], np.ones(n)] @ np.asarray(R, np.float64).T
        b = np.c_[x1n[inl], np.ones(n)]
        cos = np.sum(a * b, 1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
        s["log_parallax"] = math.log1p(float(np.median(np.degrees(np.arccos(np.clip(cos, -1, 1))))))
        d = sampson_distance(x0n[inl], x1n[inl], np.asarray(E, np.float64))
        s["residual"] = float(np.median(np.sqrt(np.maximum(d, 0.0)))) * focal / float(threshold)
        # (a tenth of a pixel: no real match is more precise, and a perfect fit has no spread)
        sd_r, sd_t = pose_uncertainty(x0n[inl], x1n[inl], R, t, 0.1 / focal)
        s["log_sd_rotation"], s["log_sd_translation"] = math.log1p(sd_r), math.log1p(sd_t)
    else:
        s["log_parallax"], s["residual"] = 0.0, 1.0
        s["log_sd_rotation"] = s["log_sd_translation"] = math.log1p(180.0)
    return s


def intrinsics_statistics(sources: tuple[str, str], spread: float | None) -> dict[str, float]:
    """The features of where the K came from: 'file', 'exif', 'estimated' or 'prior' per image,
    and the focal estimate's relative spread (0 when no focal length was estimated; 1 when one
    was estimated without a measured spread)."""
    est = any(s == "estimated" for s in sources)
    return {
        "k_estimated": float(est),
        "k_prior": float(any(s == "prior" for s in sources)),
        "k_exif": float(any(s == "exif" for s in sources)),
        "focal_spread": (min(float(spread), 1.0) if spread is not None else 1.0) if est else 0.0,
    }


# ----------------------------------------------------------------------------- the model


@dataclass
class Logistic:
    """p = sigmoid(bias + sum_i coef_i (x_i - mean_i) / scale_i) over ``features``."""

    features: tuple[str, ...]
    mean: np.ndarray
    scale: np.ndarray
    coef: np.ndarray
    bias: float

    def logit(self, X: np.ndarray) -> np.ndarray:
        Z = (np.asarray(X, np.float64) - self.mean) / self.scale
        return Z @ self.coef + self.bias

    def predict(self, X: np.ndarray) -> np.ndarray:
        """Probabilities for the rows of X (n, len(features))."""
        return 1.0 / (1.0 + np.exp(-np.clip(self.logit(X), -50, 50)))

    def to_dict(self) -> dict[str, Any]:
        return {"features": list(self.features), "mean": self.mean.tolist(),
                "scale": self.scale.tolist(), "coef": self.coef.tolist(), "bias": float(self.bias)}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> "Logistic":
        feats = tuple(str(f) for f in d["features"])
        unknown = [f for f in feats if f not in FEATURES]
        if unknown:
            raise ValueError(f"unknown confidence features {unknown}")
        arrs = [np.asarray(d[k], np.float64).reshape(-1) for k in ("mean", "scale", "coef")]
        if any(len(a) != len(feats) for a in arrs) or not np.all(arrs[1] > 0):
            raise ValueError("confidence model: mean, scale, coef must match the features")
        return Logistic(feats, arrs[0], arrs[1], arrs[2], float(d["bias"]))


def feature_matrix(rows: list[dict[str, float]], features: tuple[str, ...]) -> np.ndarray:
    """(n, len(features)) float64 from per-pair statistics dicts (KeyError names a missing one)."""
    return np.array([[float(r[f]) for f in features] for r in rows], np.float64).reshape(len(rows), len(features))


@dataclass
class ConfidenceModel:
    """The shipped pair of models and the weights the network one belongs to."""

    network: Logistic
    agnostic: Logistic
    weights_sha256: str
    meta: dict[str, Any]

    def choose(self, prefix: str, weights_sha256: str | None) -> tuple[Logistic, str]:
        """(model, its name) for a method family and the network's weights digest."""
        if prefix == "vsformer" and weights_sha256 == self.weights_sha256:
            return self.network, "network"
        return self.agnostic, "agnostic"

    def to_dict(self) -> dict[str, Any]:
        return {"version": COEFFICIENTS_VERSION, "threshold_deg": THRESHOLD_DEG,
                "weights_sha256": self.weights_sha256, **self.meta,
                "network": self.network.to_dict(), "agnostic": self.agnostic.to_dict()}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> "ConfidenceModel":
        if d.get("version") != COEFFICIENTS_VERSION or d.get("threshold_deg") != THRESHOLD_DEG:
            raise ValueError(f"not a version-{COEFFICIENTS_VERSION} confidence file for {THRESHOLD_DEG} degrees")
        meta = {k: v for k, v in d.items()
                if k not in ("version", "threshold_deg", "weights_sha256", "network", "agnostic")}
        return ConfidenceModel(Logistic.from_dict(d["network"]), Logistic.from_dict(d["agnostic"]),
                               str(d["weights_sha256"]), meta)


_LOADED: dict[str, ConfidenceModel | None] = {}


def load_model(path: str | Path | None = None) -> ConfidenceModel | None:
    """The coefficients (default: the shipped file), read once per path; None when the file is
    missing or not a valid confidence file (then no pose gets a confidence)."""
    p = str(COEFFICIENTS_FILE if path is None else path)
    if p not in _LOADED:
        try:
            _LOADED[p] = ConfidenceModel.from_dict(json.loads(Path(p).read_text(encoding="utf-8")))
        except (OSError, ValueError, KeyError, TypeError):
            _LOADED[p] = None
    return _LOADED[p]


def predict(stats: dict[str, float] | None, prefix: str, weights_sha256: str | None,
            model: ConfidenceModel | None = None) -> float | None:
    """The confidence of one pose from its statistics; None without statistics or coefficients."""
    model = load_model() if model is None else model
    if stats is None or model is None:
        return None
    lr, _ = model.choose(prefix, weights_sha256)
    try:
        x = feature_matrix([stats], lr.features)
    except KeyError:
        return None
    return float(lr.predict(x)[0])


def referee(method: str, hypotheses: tuple[str, ...], run: Any) -> Any:
    """A referee method (``methods.REFEREES``): ``run(m)`` for each of its ``hypotheses``, the
    PoseResult with the higher confidence (the first one when none has a confidence), named
    ``method``. A hypothesis that fails leaves the others; all failing raises the first error."""
    results, errors = [], []
    for m in hypotheses:
        try:
            results.append(run(m))
        except VsmatchError as exc:
            errors.append(exc)
    if not results:
        raise errors[0]
    best = results[0]
    for r in results[1:]:
        if r.confidence is not None and (best.confidence is None or r.confidence > best.confidence):
            best = r
    best.method = method
    return best


def low_confidence_reason(stats: dict[str, float], sources: tuple[str, str]) -> str:
    """Why a pose is probably wrong, in words, from its strongest evidence."""
    if "estimated" in sources or "prior" in sources:
        return ("the focal length was estimated from the pair and is uncertain; pass --K"
                if "estimated" in sources else
                "the focal length could not be estimated from the pair (a prior was used); pass --K")
    if stats.get("homography_share", 0.0) > 0.9:
        return "one homography explains the inliers (a plane or a pure rotation)"
    sd_t = math.expm1(stats.get("log_sd_translation", 0.0))
    if sd_t > 0.5 * THRESHOLD_DEG:
        return (f"the inliers leave the translation direction uncertain (about {sd_t:.0f}° "
                "standard deviation: a short baseline, or inliers in one part of the image)")
    if stats.get("alt_disagreement", 0.0) > math.log1p(THRESHOLD_DEG):
        return (f"a second estimate from other matches disagrees by "
                f"{math.expm1(stats['alt_disagreement']):.0f} degrees")
    if stats.get("log_inliers", 0.0) < math.log1p(30):
        return f"only {round(math.expm1(stats['log_inliers']))} inliers"
    return "weak evidence (few or poorly spread inliers)"
