"""``PoseResult``: the pose of one pair and what led to it, with its documented JSON keys and
.npz arrays (docs/formats.md)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vsmatch import confidence
from vsmatch.geometry import fundamental_from_essential

__all__ = ["PoseResult"]


@dataclass
class PoseResult:
    """The pose of one pair and what led to it.

    R (3, 3), t (3,) unit (x2 = R x1 + t), E (3, 3); inliers (M,) bool and scores (M,) float32
    per input match; keypoints1 (N1, 2), keypoints2 (N2, 2) float32 pixels of image 1 and image
    2; matches (M, 2) int64 [index in keypoints1, index in keypoints2]; timings: seconds per
    stage. Images are numbered 1 and 2 as in OpenCV's points1, points2 (and the API's img1, img2,
    K1, K2).
    """

    R: np.ndarray
    t: np.ndarray
    E: np.ndarray
    inliers: np.ndarray
    scores: np.ndarray
    keypoints1: np.ndarray
    keypoints2: np.ndarray
    matches: np.ndarray
    method: str
    threshold: float
    timings: dict[str, float] = field(default_factory=dict)
    ratios: np.ndarray | None = None
    mutual: np.ndarray | None = None
    image_size1: tuple[int, int] | None = None
    image_size2: tuple[int, int] | None = None
    # The intrinsics used (see vsmatch/camera/): K (3, 3) of each image, where each came
    # from ('file', 'exif', 'estimated', 'prior'), the warnings of the focal-length estimation,
    # and the matches the robust stage saw (M,) bool (the network's kept set, the ratio test's
    # survivors, or all matches), from which a focal length is estimated.
    K1: np.ndarray | None = None
    K2: np.ndarray | None = None
    K1_source: str = "file"
    K2_source: str = "file"
    warnings: list[str] = field(default_factory=list)
    candidates: np.ndarray | None = None
    # The probability that max(rotation error, translation-direction error) < 5 degrees
    # (vsmatch/confidence.py; None without its coefficients), the statistics it came from, the
    # relative spread of a focal length estimated from the pair (None when none was) and the
    # digest of the network's weights (None for classic methods).
    confidence: float | None = None
    confidence_stats: dict[str, float] | None = None
    focal_spread: float | None = None
    weights_sha256: str | None = None

    @property
    def F(self) -> np.ndarray | None:
        """Fundamental matrix (3, 3), F = K2⁻ᵀ E K1⁻¹ (x2ᵀ F x1 = 0 in undistorted pixels),
        unit Frobenius norm; None when the K are unknown."""
        if self.K1 is None or self.K2 is None:
            return None
        return fundamental_from_essential(self.E, self.K1, self.K2)

    @property
    def num_matches(self) -> int:
        return int(self.matches.shape[0])

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())

    @property
    def T_0to1(self) -> np.ndarray:
        """(4, 4) [R | t] (translation of unit length)."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R, self.t
        return T

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict with the documented keys (see README "Formats")."""
        d: dict[str, Any] = {
            "method": self.method,
            "R": self.R.tolist(),
            "t": self.t.reshape(3).tolist(),
            "E": self.E.tolist(),
            "threshold": float(self.threshold),
            "num_matches": self.num_matches,
            "num_inliers": self.num_inliers,
            "timings": {k: float(v) for k, v in self.timings.items()},
            "image_size1": list(self.image_size1) if self.image_size1 else None,
            "image_size2": list(self.image_size2) if self.image_size2 else None,
            "K1": None if self.K1 is None else np.asarray(self.K1).tolist(),
            "K2": None if self.K2 is None else np.asarray(self.K2).tolist(),
            "K1_source": self.K1_source,
            "K2_source": self.K2_source,
            "F": None if self.F is None else self.F.tolist(),
            "warnings": list(self.warnings),
            "confidence": None if self.confidence is None else float(self.confidence),
            "keypoints1": np.round(self.keypoints1.astype(np.float64), 3).tolist(),
            "keypoints2": np.round(self.keypoints2.astype(np.float64), 3).tolist(),
            "matches": self.matches.tolist(),
            "scores": [float(s) for s in self.scores],
            "inliers": [bool(b) for b in self.inliers],
        }
        return d

    def arrays(self) -> dict[str, np.ndarray]:
        """The same content as numpy arrays (for .npz)."""
        return {
            "R": self.R, "t": self.t.reshape(3), "E": self.E,
            "keypoints1": self.keypoints1, "keypoints2": self.keypoints2,
            "matches": self.matches, "scores": self.scores.astype(np.float32),
            "inliers": self.inliers.astype(bool),
            "ratios": (self.ratios if self.ratios is not None
                       else np.full(self.num_matches, np.nan, np.float32)),
            "mutual": (self.mutual if self.mutual is not None
                       else np.zeros(self.num_matches, bool)),
            "method": np.array(self.method), "threshold": np.array(float(self.threshold)),
            "num_matches": np.array(self.num_matches), "num_inliers": np.array(self.num_inliers),
            **({} if self.K1 is None or self.K2 is None else {
                "K1": np.asarray(self.K1, np.float64), "K2": np.asarray(self.K2, np.float64),
                "F": self.F}),
            "K1_source": np.array(self.K1_source), "K2_source": np.array(self.K2_source),
            "confidence": np.array(np.nan if self.confidence is None else float(self.confidence)),
        }

    def update_confidence(self) -> None:
        """Recompute ``confidence`` from ``confidence_stats`` with the current K sources and
        focal spread (the self-calibration path sets those after the pose)."""
        if self.confidence_stats is None:
            return
        self.confidence_stats.update(confidence.intrinsics_statistics(
            (self.K1_source, self.K2_source), self.focal_spread))
        family = "vsformer" if self.confidence_stats.get("family_vsformer") else ""
        self.confidence = confidence.predict(self.confidence_stats, family, self.weights_sha256)
