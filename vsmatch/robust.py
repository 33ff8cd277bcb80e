"""Classic robust estimators of E behind one signature.

``estimate_essential(pts0_px, pts1_px, cam0, cam1, method, threshold, prob, max_iters)``
with ``method`` one of:

* ``ransac``   — ``cv2.findEssentialMat(method=cv2.RANSAC)``: 5-point RANSAC. OpenCV does no
  final refinement for plain RANSAC (the best minimal model is returned), so it stays about
  0.5–2° off even on clean data; the USAC methods refine.
* ``magsac``   — ``cv2.USAC_MAGSAC`` (MAGSAC++ scoring, threshold = maximum sigma).
* ``accurate`` — ``cv2.USAC_ACCURATE`` (GC-RANSAC local optimisation).
* ``poselib``  — ``poselib.estimate_relative_pose`` with PoseLib's default options except
  ``max_epipolar_error`` = threshold (``prob`` and ``max_iters`` are not passed to PoseLib).

Thresholds are in pixels as OpenCV means them: OpenCV normalises the points by K and
divides the threshold by the mean focal length (fx + fy) / 2. When both images share one K
without distortion, the points and K go to OpenCV unchanged. Otherwise (two different K, or
distortion) OpenCV's K overload cannot be used as is (it takes one K), so the points are
normalised here (undistorted when there are coefficients), K = I is passed and the
threshold is divided by the mean focal length of both cameras, ((fx0 + fy0)/2 + (fx1 + fy1)/2)/2
— which is exactly what OpenCV does internally for a single K.
"""
from __future__ import annotations

import importlib.util

import cv2
import numpy as np

from vsmatch.camera import Camera, denormalize_points, normalize_points
from vsmatch.errors import DegenerateGeometryError, TooFewMatchesError, VsmatchError
from vsmatch.geometry import essential_from_pose, sampson_distance

METHODS = ("ransac", "magsac", "accurate", "poselib")
_CV_METHODS = {"ransac": cv2.RANSAC, "magsac": cv2.USAC_MAGSAC, "accurate": cv2.USAC_ACCURATE}
MIN_POINTS = 5


def poselib_available() -> bool:
    """True when ``poselib`` (a dependency, so normally always) can be imported."""
    return importlib.util.find_spec("poselib") is not None


def available_methods() -> tuple[str, ...]:
    """The classic methods usable in this environment."""
    return tuple(m for m in METHODS if m != "poselib" or poselib_available())


def mean_focal(cam0: Camera, cam1: Camera) -> float:
    """Mean focal length of both cameras: the pixel -> normalised threshold factor."""
    return 0.5 * (cam0.mean_focal + cam1.mean_focal)


def estimate_essential(
    pts0_px: np.ndarray,
    pts1_px: np.ndarray,
    cam0: Camera,
    cam1: Camera,
    method: str = "magsac",
    threshold: float = 1.0,
    prob: float = 0.999,
    max_iters: int = 10000,
) -> tuple[np.ndarray | None, np.ndarray]:
    """Robust E from pixel correspondences.

    pts0_px, pts1_px: (N, 2) pixels in the order the points should be tried (methods with
    ordered sampling may use it). Returns E (3, 3) float64 or None when the method found
    nothing, and the (N,) bool inlier mask.
    """
    if method not in METHODS:
        raise VsmatchError(f"unknown robust method {method!r}; choose from {', '.join(METHODS)}")
    p0 = np.ascontiguousarray(np.asarray(pts0_px, dtype=np.float64).reshape(-1, 2))
    p1 = np.ascontiguousarray(np.asarray(pts1_px, dtype=np.float64).reshape(-1, 2))
    if len(p0) != len(p1):
        raise VsmatchError(f"point arrays differ in length: {len(p0)} vs {len(p1)}")
    n = len(p0)
    if n < MIN_POINTS:
        raise TooFewMatchesError(f"{n} correspondences; {method} needs at least {MIN_POINTS}")
    if not threshold > 0:
        raise VsmatchError(f"threshold must be positive, got {threshold}")
    if method == "poselib":
        return _poselib(p0, p1, cam0, cam1, threshold)
    return _opencv(p0, p1, cam0, cam1, method, threshold, prob, max_iters)


def _opencv(p0, p1, cam0, cam1, method, threshold, prob, max_iters):
    n = len(p0)
    x0n = normalize_points(p0, cam0)
    x1n = normalize_points(p1, cam1)
    if cam0.same_as(cam1) and cam0.dist is None:
        a, b, K, thr = p0, p1, cam0.K, float(threshold)
    else:
        a, b, K, thr = x0n, x1n, np.eye(3), float(threshold) / mean_focal(cam0, cam1)
    try:
        E, mask = cv2.findEssentialMat(a, b, cameraMatrix=K, method=_CV_METHODS[method],
                                       prob=float(prob), threshold=thr, maxIters=int(max_iters))
    except cv2.error as exc:
        msg = str(exc).strip().splitlines()[-1] if str(exc).strip() else "error"
        raise DegenerateGeometryError(f"OpenCV {method} failed: {msg}") from None
    if E is None or E.size == 0 or mask is None:
        return None, np.zeros(n, bool)
    mask = mask.reshape(-1).astype(bool)
    E = np.asarray(E, np.float64)
    if E.shape[0] > 3:
        # Minimal samples can give several solutions stacked as 3k×3: keep the one that
        # explains the most points at the threshold (Sampson, normalised units).
        thr_n = float(threshold) / mean_focal(cam0, cam1)
        blocks = [E[i:i + 3] for i in range(0, E.shape[0] - 2, 3)]
        counts = [int((sampson_distance(x0n, x1n, B) < thr_n**2).sum()) for B in blocks]
        E = blocks[int(np.argmax(counts))]
        mask = sampson_distance(x0n, x1n, E) < thr_n**2
    if not np.all(np.isfinite(E)):
        return None, np.zeros(n, bool)
    return E.reshape(3, 3), mask


def _poselib(p0, p1, cam0, cam1, threshold):
    if not poselib_available():
        raise VsmatchError("method poselib needs the poselib package (a vsmatch dependency): pip install poselib")
    import poselib

    x0n = normalize_points(p0, cam0)
    x1n = normalize_points(p1, cam1)
    if cam0.K[0, 1] == 0 and cam1.K[0, 1] == 0:
        # Undistorted pixels with PINHOLE cameras keep PoseLib's threshold in real pixels.
        q0 = p0 if cam0.dist is None else denormalize_points(x0n, cam0)
        q1 = p1 if cam1.dist is None else denormalize_points(x1n, cam1)
        c0, c1 = _poselib_camera(cam0), _poselib_camera(cam1)
        thr = float(threshold)
    else:  # PoseLib's PINHOLE has no skew: fall back to normalised points.
        q0, q1 = x0n, x1n
        ident = {"model": "PINHOLE", "width": 0, "height": 0, "params": [1.0, 1.0, 0.0, 0.0]}
        c0 = c1 = ident
        thr = float(threshold) / mean_focal(cam0, cam1)
    pose, info = poselib.estimate_relative_pose(q0, q1, c0, c1, {"max_epipolar_error": thr}, {})
    inl = np.asarray(info.get("inliers", []), dtype=bool).reshape(-1)
    R, t = np.asarray(pose.R, np.float64), np.asarray(pose.t, np.float64).reshape(3)
    if inl.size != len(p0) or not inl.any() or not np.linalg.norm(t) > 0:
        return None, np.zeros(len(p0), bool)
    return essential_from_pose(R, t), inl


def _poselib_camera(cam: Camera) -> dict:
    K = cam.K
    return {"model": "PINHOLE", "width": int(cam.width or 0), "height": int(cam.height or 0),
            "params": [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])]}
