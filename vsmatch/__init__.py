"""vsmatch: relative pose (R, t) of two photos (SIFT -> VSFormer -> E -> R, t).

OpenCV-shaped API::

    import vsmatch
    E, mask = vsmatch.findEssentialMat(points1, points2, K, image1=img1, image2=img2,
                                       method=vsmatch.VSFORMER_RANSAC, prob=0.999, threshold=1.0)
    retval, R, t, mask = vsmatch.recoverPose(E, points1, points2, K, mask=mask)
    result = vsmatch.estimate_pose(img1, img2, K1=None, K2=None)   # the whole flow (no K: EXIF / estimated)
    est = vsmatch.TwoViewEstimator(weights="default", backend="auto", device="cpu")

Points are (N, 2) float pixels, masks (N, 1) uint8 0/1, t is (3, 1), as in OpenCV; images
are file paths or (H, W, 3) uint8 RGB arrays (convert ``cv2.imread`` output with
``cv2.cvtColor(img, cv2.COLOR_BGR2RGB)``). ``import vsmatch`` does not import torch.
"""
from __future__ import annotations

import os

# OpenMP threads that spin while waiting starve every other process on a small shared machine:
# a pair ran several times slower beside two spinning threads (docs/experiments.md).
# Only effective before torch is first imported, hence here, before anything else.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from typing import Any  # noqa: E402

import cv2
import numpy as np

from vsmatch.camera import Camera, as_camera, load_cameras, normalize_points
from vsmatch.errors import VsmatchError
from vsmatch.geometry import recover_pose
from vsmatch.pipeline import (
    DEFAULT_METHOD,
    METHODS,
    PoseResult,
    TwoViewEstimator,
    estimate_from_matches,
    estimate_pose,
)

__version__ = "0.1.0"

# Method constants (strings; OpenCV's integer codes cv2.RANSAC, cv2.USAC_MAGSAC and
# cv2.USAC_ACCURATE are accepted too).
RANSAC = "ransac"
MAGSAC = "magsac"
ACCURATE = "accurate"
POSELIB = "poselib"
RATIO_MAGSAC = "ratio+magsac"
RATIO_POSELIB = "ratio+poselib"
VSFORMER = "vsformer"
VSFORMER_RANSAC = "vsformer+ransac"
VSFORMER_MAGSAC = "vsformer+magsac"
VSFORMER_ACCURATE = "vsformer+accurate"
VSFORMER_POSELIB = "vsformer+poselib"

_CV_CODES = {cv2.RANSAC: RANSAC, cv2.USAC_MAGSAC: MAGSAC, cv2.USAC_ACCURATE: ACCURATE}


def _method_name(method: Any) -> str:
    if isinstance(method, (int, np.integer)) and not isinstance(method, bool):
        if int(method) not in _CV_CODES:
            raise VsmatchError(f"OpenCV method code {int(method)} is not supported")
        return _CV_CODES[int(method)]
    return str(method)


def findEssentialMat(  # noqa: N802 - OpenCV's name
    points1: np.ndarray,
    points2: np.ndarray,
    cameraMatrix: np.ndarray,  # noqa: N803
    image1: Any = None,
    image2: Any = None,
    method: Any = DEFAULT_METHOD,
    prob: float = 0.999,
    threshold: float = 1.0,
    maxIters: int = 10000,  # noqa: N803
    *,
    cameraMatrix2: np.ndarray | None = None,  # noqa: N803
    distCoeffs1: np.ndarray | None = None,  # noqa: N803
    distCoeffs2: np.ndarray | None = None,  # noqa: N803
    weights: str = "default",
    backend: str = "auto",
    device: str = "cpu",
    ratios: np.ndarray | None = None,
    mutual: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """E (3, 3) float64 and mask (N, 1) uint8 from (N, 2) pixel correspondences.

    Like ``cv2.findEssentialMat`` (threshold in pixels); ``cameraMatrix2`` and distortion
    vectors are optional extras. Classic methods (RANSAC, MAGSAC, ACCURATE, POSELIB) need the
    points alone; ``ratio+X`` also ``ratios`` (N,), Lowe's d1/d2 of each match; vsformer methods,
    the default included, ``image1`` and ``image2`` and, for the shipped weights, ``ratios`` and
    ``mutual`` (N,) bool (the match is also the nearest neighbour from image 2 to image 1).
    A missing one raises an InputError saying what to pass (docs/api.md).
    """
    cam0 = Camera(np.asarray(cameraMatrix, np.float64), distCoeffs1)
    if cameraMatrix2 is None:  # one camera for both images, as in OpenCV
        cam1 = Camera(cam0.K, distCoeffs2 if distCoeffs2 is not None else distCoeffs1)
    else:
        cam1 = Camera(np.asarray(cameraMatrix2, np.float64), distCoeffs2)
    est = TwoViewEstimator(method=_method_name(method), weights=weights, backend=backend,
                           device=device, threshold=threshold, prob=prob, max_iters=maxIters)
    res = est.estimate_points(points1, points2, cam0, cam1, image1, image2, ratios=ratios,
                              mutual=mutual)
    return res.E, res.inliers.astype(np.uint8).reshape(-1, 1)


def recoverPose(  # noqa: N802 - OpenCV's name
    E: np.ndarray,
    points1: np.ndarray,
    points2: np.ndarray,
    cameraMatrix: np.ndarray,  # noqa: N803
    mask: np.ndarray | None = None,
    *,
    cameraMatrix2: np.ndarray | None = None,  # noqa: N803
    distCoeffs1: np.ndarray | None = None,  # noqa: N803
    distCoeffs2: np.ndarray | None = None,  # noqa: N803
    distanceThresh: float = 50.0,  # noqa: N803
) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """(retval, R (3, 3), t (3, 1), mask (N, 1) uint8) like ``cv2.recoverPose``.

    Tries all four decompositions of E and keeps the one with the most (masked) points in
    front of both cameras closer than ``distanceThresh``; retval is that count and the
    output mask marks those points (x2 = R x1 + t, |t| = 1).
    """
    cam0 = Camera(np.asarray(cameraMatrix, np.float64), distCoeffs1)
    if cameraMatrix2 is None:
        cam1 = Camera(cam0.K, distCoeffs2 if distCoeffs2 is not None else distCoeffs1)
    else:
        cam1 = Camera(np.asarray(cameraMatrix2, np.float64), distCoeffs2)
    x0 = normalize_points(np.asarray(points1, np.float64).reshape(-1, 2), cam0)
    x1 = normalize_points(np.asarray(points2, np.float64).reshape(-1, 2), cam1)
    m = None if mask is None else np.asarray(mask).reshape(-1) != 0
    R, t, ok, count = recover_pose(np.asarray(E, np.float64)[:3], x0, x1, m, distanceThresh)
    return count, R, t.reshape(3, 1), ok.astype(np.uint8).reshape(-1, 1)


__all__ = [
    "ACCURATE", "Camera", "DEFAULT_METHOD", "MAGSAC", "METHODS", "POSELIB", "PoseResult",
    "RANSAC", "RATIO_MAGSAC", "RATIO_POSELIB", "TwoViewEstimator", "VSFORMER", "VSFORMER_ACCURATE",
    "VSFORMER_MAGSAC", "VSFORMER_POSELIB", "VSFORMER_RANSAC", "VsmatchError", "as_camera",
    "estimate_from_matches", "estimate_pose", "findEssentialMat", "load_cameras", "recoverPose",
]
