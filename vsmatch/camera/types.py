"""The camera type: a pinhole ``Camera`` with optional OpenCV distortion, and the normalisation
of pixel coordinates with it (x̂ = K⁻¹ x, undistorted when the camera has distortion).
Pixel coordinates follow OpenCV (the centre of the top-left pixel is (0, 0))."""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vsmatch.errors import IntrinsicsError

# OpenCV accepts exactly these lengths of distortion vectors.
_DIST_LENGTHS = (4, 5, 8, 12, 14)


@dataclass
class Camera:
    """A pinhole camera with optional OpenCV distortion.

    K: (3, 3) float64 in pixels (OpenCV's pixel-centre convention); dist: None or (D,) float64
    with D in {4, 5, 8, 12, 14}; width/height: the image size the intrinsics belong to when
    the file says so (COLMAP), else None.
    """

    K: np.ndarray
    dist: np.ndarray | None = None
    width: int | None = None
    height: int | None = None

    def __post_init__(self) -> None:
        self.K = _validate_K(np.asarray(self.K, dtype=np.float64))
        if self.dist is not None:
            d = np.asarray(self.dist, dtype=np.float64).reshape(-1)
            if d.size not in _DIST_LENGTHS:
                raise IntrinsicsError(
                    f"distortion needs 4, 5, 8, 12 or 14 coefficients, got {d.size}"
                )
            if not np.all(np.isfinite(d)):
                raise IntrinsicsError("distortion coefficients must be finite numbers")
            # All-zero coefficients are no distortion; dropping them keeps the fast path.
            self.dist = d if np.any(d != 0) else None

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def mean_focal(self) -> float:
        """(fx + fy) / 2, the factor OpenCV uses to turn a pixel threshold into normalised units."""
        return 0.5 * (self.fx + self.fy)

    def same_as(self, other: "Camera") -> bool:
        """True when both cameras have identical K and distortion."""
        if not np.array_equal(self.K, other.K):
            return False
        if (self.dist is None) != (other.dist is None):
            return False
        return self.dist is None or np.array_equal(self.dist, other.dist)


def _validate_K(K: np.ndarray) -> np.ndarray:
    if K.shape != (3, 3):
        raise IntrinsicsError(f"camera matrix must be 3x3, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise IntrinsicsError("camera matrix has non-finite entries")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise IntrinsicsError(
            f"focal length must be positive, got fx={K[0, 0]:g}, fy={K[1, 1]:g}"
        )
    if not np.allclose(K[2], [0.0, 0.0, 1.0], atol=1e-9) or abs(K[1, 0]) > 1e-9:
        raise IntrinsicsError(
            "camera matrix must have the form [[fx, s, cx], [0, fy, cy], [0, 0, 1]]"
        )
    return K.copy()


def make_K(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """(3, 3) float64 camera matrix from its four parameters."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


# ----------------------------------------------------------------------------- normalisation


def normalize_points(pts_px: np.ndarray, cam: Camera) -> np.ndarray:
    """Pixel points -> normalised camera coordinates.

    pts_px: (N, 2) pixels  ->  (N, 2) float64, x̂ = K⁻¹ [u, v, 1] (first two entries), or the
    undistorted equivalent (``cv2.undistortPointsIter``, converged tightly) when ``cam.dist``.
    """
    pts = np.asarray(pts_px, dtype=np.float64).reshape(-1, 2)
    if len(pts) == 0:
        return np.zeros((0, 2), np.float64)
    if cam.dist is None:
        K = cam.K
        y = (pts[:, 1] - K[1, 2]) / K[1, 1]
        x = (pts[:, 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
        return np.stack([x, y], axis=1)
    # The default undistortPoints runs 5 fixed iterations, which leaves ~0.1 px of error for
    # strong distortion at the corners; iterate to convergence instead.
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    out = cv2.undistortPointsIter(pts.reshape(-1, 1, 2), cam.K, cam.dist, None, None, crit)
    return out.reshape(-1, 2).astype(np.float64)


def denormalize_points(xn: np.ndarray, cam: Camera) -> np.ndarray:
    """Normalised (N, 2) -> (N, 2) pixels of an ideal (undistorted) camera with ``cam.K``."""
    x = np.asarray(xn, dtype=np.float64).reshape(-1, 2)
    K = cam.K
    u = K[0, 0] * x[:, 0] + K[0, 1] * x[:, 1] + K[0, 2]
    v = K[1, 1] * x[:, 1] + K[1, 2]
    return np.stack([u, v], axis=1)
