"""Guided matching for the COLMAP database: many more SIFT keypoints per image than the
network's 2000, matched under each pair's pose (``densify``)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from vsmatch.camera import Camera, normalize_points
from vsmatch.colmap.batch_output import BatchExport, ExportImage, ExportPair
from vsmatch.errors import InputError
from vsmatch.features import DEFAULT_MAX_SIZE, FeatureCache, match_nn
from vsmatch.geometry import sampson_sq
from vsmatch.pipeline import LOWE_RATIO
from vsmatch.progress import LabelCallback

# Pairs with fewer inliers stay out of the mapper's view graph (its min_num_matches; COLMAP's
# default is 15). vsmatch gives a confident pose even to pairs that see different but alike
# walls, and at 15 such pairs put images of a symmetric scene on a mirror solution
# (docs/colmap.md, ``--min-inliers``).
MIN_NUM_INLIERS = 100
# Keypoints per image in the database (``--sfm-features``; 0: the batch's own). The network
# prunes the 2000 matches it was trained on and gives each pair its pose; bundle adjustment
# gains from many more points, so the database gets this many SIFT keypoints per image and,
# for every pair with a pose, their mutual nearest neighbours that pass Lowe's ratio test and
# lie within the threshold of that pose's epipolar geometry: the pose is vsmatch's, the
# matches only refine the model (docs/colmap.md, "Guided matching").
SFM_FEATURES = 8000


def guided_inliers(matches, kpts0: np.ndarray, kpts1: np.ndarray, cam0: Camera, cam1: Camera,
                   E: np.ndarray, threshold_px: float, ratio: float | None = None) -> np.ndarray:
    """(M,) bool: which NN ``matches`` (features.Matches) are mutual, pass Lowe's ratio test
    and have a Sampson error under E below ``threshold_px`` (pixels at the mean focal length
    of both cameras; distortion undone through the cameras)."""
    m = np.asarray(matches.matches, np.int64).reshape(-1, 2)
    if len(m) == 0:
        return np.zeros(0, bool)
    x0 = normalize_points(np.asarray(kpts0, np.float64)[m[:, 0]], cam0)
    x1 = normalize_points(np.asarray(kpts1, np.float64)[m[:, 1]], cam1)
    f = (cam0.mean_focal + cam1.mean_focal) / 2.0
    d2 = sampson_sq(E, x0, x1) * f * f
    r = LOWE_RATIO if ratio is None else ratio
    return np.asarray(matches.mutual, bool) & (np.asarray(matches.ratios) < r) & (d2 < threshold_px ** 2)


def _own_inliers_in(p: ExportPair, index0: np.ndarray, index1: np.ndarray) -> np.ndarray:
    """A pair's own inlier matches as (M, 2) indices of the dense keypoints, one to one."""
    own = p.nn_matches[p.inliers]
    m = np.stack([index0[own[:, 0]], index1[own[:, 1]]], axis=1)
    m = m[(m >= 0).all(axis=1)]
    for col in (1, 0):  # NN matches can share a keypoint of image 1: keep its first match
        _, first = np.unique(m[:, col], return_index=True)
        m = m[np.sort(first)]
    return m.reshape(-1, 2)


def densify(export: BatchExport, image_root: str | Path, cache_dir: str | Path, *,
            num_features: int = SFM_FEATURES, max_size: int | None = None,
            threshold: float = 1.0, min_inliers: int = MIN_NUM_INLIERS,
            progress: LabelCallback | None = None) -> BatchExport:
    """``export`` with ``num_features`` SIFT keypoints per image (cached in ``cache_dir``) and,
    for every pair with ``min_inliers``+ inliers, the guided matches of those keypoints
    under the pair's E as its inliers (its pose unchanged). Where the ratio test leaves fewer
    guided matches than the pair's own inliers (weak texture), the pair keeps its own inliers
    instead, in the dense keypoints' indices (OpenCV's 2000 strongest SIFT keypoints are
    among its 8000; a keypoint not found there drops its match), one to one (a second match of
    a keypoint is dropped too): such a pair reaches the mapper with its own verified inliers
    less those drops, never with the fewer guided ones. Pairs with fewer inliers keep their
    pose but get no matches (the mapper would not use them; matching them would cost as much
    as the others). ``progress(label, done, total)`` is called per image ("SIFT-N") and per
    pair ("guided matching")."""
    root = Path(image_root)
    tell = progress or (lambda label, i, n: None)
    cache = FeatureCache(cache_dir, num_features=num_features, max_items=64,
                         max_size=DEFAULT_MAX_SIZE if max_size is None else max_size)
    feats = {}
    images: dict[str, ExportImage] = {}
    dense_index: dict[str, np.ndarray] = {}  # batch keypoint -> dense keypoint (-1: none)
    tell(f"SIFT-{num_features}", 0, len(export.images))
    for k, (name, im) in enumerate(export.images.items()):
        f = cache.get(root / name)
        if tuple(f.image_size) != tuple(im.size):
            raise InputError(f"{root / name} is {f.image_size[0]}x{f.image_size[1]} now, the "
                             f"batch saw {im.size[0]}x{im.size[1]}: rerun the batch")
        feats[name] = f.features
        images[name] = ExportImage(name, f.features.keypoints.astype(np.float32), im.size, im.camera)
        where = {xy: i for i, xy in enumerate(map(tuple, f.features.keypoints.tolist()))}
        dense_index[name] = np.array([where.get(xy, -1) for xy in map(tuple, im.keypoints.tolist())],
                                     np.int64).reshape(-1)
        tell(f"SIFT-{num_features}", k + 1, len(export.images))
    pairs = []
    for k, p in enumerate(export.pairs):
        tell("guided matching", k, len(export.pairs))
        if p.num_inliers < min_inliers:
            pairs.append(ExportPair(p.name0, p.name1, np.zeros((0, 2), np.int64),
                                    np.zeros(0, bool), p.E, p.R, p.t, p.confidence))
            continue
        f0, f1 = feats[p.name0], feats[p.name1]
        nn = match_nn(f0, f1)
        inl = guided_inliers(nn, f0.keypoints, f1.keypoints, images[p.name0].camera,
                             images[p.name1].camera, p.E, threshold)
        m = nn.matches.astype(np.int64)
        if inl.sum() < p.num_inliers:
            m = _own_inliers_in(p, dense_index[p.name0], dense_index[p.name1])
            inl = np.ones(len(m), bool)
        pairs.append(ExportPair(p.name0, p.name1, m, inl, p.E, p.R, p.t, p.confidence))
    tell("guided matching", len(export.pairs), len(export.pairs))
    return BatchExport(images, pairs, dict(export.left_out), export.image_root,
                       self_calibrated=export.self_calibrated)
