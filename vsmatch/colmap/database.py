"""The COLMAP database of a batch, written with pycolmap's ``Database`` API: one camera per
distinct intrinsics (PINHOLE, OPENCV or FULL_OPENCV), one trivial rig and frame per image, the
per-image SIFT keypoints, the raw NN matches of every pair, and its two-view geometry (vsmatch's
inlier matches, E and the relative pose as ``cam2_from_cam1``; config CALIBRATED, or F /
UNCALIBRATED when the intrinsics are only estimates). Keypoints and principal points gain 0.5
on the way into COLMAP (its pixel centres are at 0.5). The database is written to a temporary
file in its folder and renamed.
"""
from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vsmatch.camera import Camera
from vsmatch.colmap.batch_output import (BatchExport, left_out_hint, natural_order, read_batch_output,
                                         remove_stale, run_settings)
from vsmatch.colmap.matching import MIN_NUM_INLIERS, SFM_FEATURES, densify
from vsmatch.errors import EstimationError, InputError, IntrinsicsError
from vsmatch.geometry import fundamental_from_essential


def colmap_camera(cam: Camera, width: int, height: int):
    """The pycolmap.Camera of a vsmatch Camera: PINHOLE without distortion, OPENCV
    (k1 k2 p1 p2) or FULL_OPENCV (k1 k2 p1 p2 k3 k4 k5 k6) with it; principal point + 0.5."""
    import pycolmap

    K = cam.K
    if abs(K[0, 1]) > 1e-9:
        raise IntrinsicsError("COLMAP cameras have no skew; K[0, 1] must be 0")
    base = [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5]
    d = np.zeros(14) if cam.dist is None else np.pad(cam.dist, (0, 14 - cam.dist.size))
    if np.any(d[8:] != 0):
        raise IntrinsicsError("thin-prism / tilt distortion (OpenCV coefficients 9-14) has no "
                              "COLMAP camera model")
    if cam.dist is None:
        model, params = "PINHOLE", base
    elif np.all(d[4:8] == 0):
        model, params = "OPENCV", base + list(d[:4])
    else:
        model, params = "FULL_OPENCV", base + list(d[:8])
    c = pycolmap.Camera.create_from_model_name(0, model, float(K[0, 0]), int(width), int(height))
    c.params = np.asarray(params, np.float64)
    return c


@dataclass
class DatabaseStats:
    """What ``write_database`` wrote (counts) and where."""

    path: Path
    num_cameras: int
    num_images: int
    num_pairs: int
    num_verified: int
    num_inlier_matches: int
    calibrated: bool
    # pairs whose two-view geometry was not written: confidence below min_confidence
    num_low_confidence: int = 0


def write_database(export: BatchExport, db_path: str | Path, *, calibrated: bool = True,
                   min_inliers: int = MIN_NUM_INLIERS,
                   min_confidence: float | None = None) -> DatabaseStats:
    """The COLMAP database of ``export`` at ``db_path`` (replaced atomically).

    min_confidence: a pair whose confidence is below it keeps its matches but gets no two-view
    geometry, so the mapper never uses it (counted in ``num_low_confidence``); a pair without
    a confidence is written.

    calibrated=True: the intrinsics are known (``has_prior_focal_length``), two-view
    geometries are CALIBRATED with E and ``cam2_from_cam1``. False (estimated intrinsics):
    UNCALIBRATED with F = K1'^-T E K0'^-1 in COLMAP's pixels.
    """
    import pycolmap

    if len(export.images) < 2 or not export.pairs:
        raise EstimationError("no pair of images has a pose, nothing to export"
                              + left_out_hint(export.left_out))
    db_path = Path(db_path)
    db_path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale(db_path.parent, f".{db_path.name}.tmp")
    fd, tmp_name = tempfile.mkstemp(prefix=f".{db_path.name}.tmp", dir=db_path.parent)
    os.close(fd)
    os.unlink(tmp_name)  # sqlite creates it; an empty file would be taken for a database
    tmp = Path(tmp_name)
    try:
        db = pycolmap.Database.open(str(tmp))
        try:
            stats = _fill_database(db, export, calibrated, min_inliers, pycolmap, min_confidence)
        finally:
            db.close()
        os.replace(tmp, db_path)
    finally:
        tmp.unlink(missing_ok=True)
        for extra in ("-journal", "-wal", "-shm"):
            Path(str(tmp) + extra).unlink(missing_ok=True)
    stats.path = db_path
    return stats


def _fill_database(db, export: BatchExport, calibrated: bool, min_inliers: int,
                   pycolmap, min_confidence: float | None = None) -> DatabaseStats:
    cam_ids: dict[tuple, int] = {}
    image_ids: dict[str, int] = {}
    colmap_K: dict[str, np.ndarray] = {}
    for name in sorted(export.images, key=natural_order):
        im = export.images[name]
        cam = im.camera
        key = (cam.K.tobytes(), None if cam.dist is None else cam.dist.tobytes(), im.size)
        if key not in cam_ids:
            c = colmap_camera(cam, *im.size)
            c.has_prior_focal_length = calibrated
            cid = db.write_camera(c)
            cam_ids[key] = cid
            rig = pycolmap.Rig()
            rig.add_ref_sensor(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, cid))
            db.write_rig(rig, use_rig_id=False)
        cid = cam_ids[key]
        iid = db.write_image(pycolmap.Image(name=name, camera_id=cid))
        rig_id = db.read_rig_with_sensor(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, cid)).rig_id
        frame = pycolmap.Frame()
        frame.rig_id = rig_id
        frame.add_data_id(pycolmap.data_t(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, cid), iid))
        db.write_frame(frame)
        db.write_keypoints(iid, (im.keypoints.astype(np.float64) + 0.5).astype(np.float32))
        image_ids[name] = iid
        Kc = cam.K.copy()
        Kc[:2, 2] += 0.5
        colmap_K[name] = Kc
    verified = inliers_total = low = 0
    for p in export.pairs:
        i0, i1 = image_ids[p.name0], image_ids[p.name1]
        nn = p.nn_matches.astype(np.uint32)
        db.write_matches(i0, i1, nn)
        if min_confidence is not None and p.confidence is not None and p.confidence < min_confidence:
            low += 1
            continue
        tvg = pycolmap.TwoViewGeometry()
        tvg.inlier_matches = nn[p.inliers]
        if calibrated:
            tvg.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
            tvg.E = p.E
            tvg.cam2_from_cam1 = pycolmap.Rigid3d(pycolmap.Rotation3d(p.R), p.t)
        else:
            tvg.config = pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED
            tvg.F = fundamental_from_essential(p.E, colmap_K[p.name0], colmap_K[p.name1])
        db.write_two_view_geometry(i0, i1, tvg)  # pycolmap swaps/inverts when i0 > i1
        verified += p.num_inliers >= min_inliers
        inliers_total += p.num_inliers
    return DatabaseStats(Path(), len(cam_ids), len(image_ids), len(export.pairs), int(verified),
                         int(inliers_total), calibrated, low)


def export_database(batch_dir: str | Path, db_path: str | Path, *,
                    calibrated: bool | None = None, sfm_features: int = SFM_FEATURES,
                    min_inliers: int = MIN_NUM_INLIERS,
                    min_confidence: float | None = None) -> tuple[DatabaseStats, BatchExport]:
    """``vsmatch batch --colmap DB``: the database of a finished batch output folder.
    ``calibrated`` None: calibrated unless the batch estimated its cameras from the photos.
    ``sfm_features`` > 0: the dense keypoints and guided matches of ``densify`` (cached in
    BATCH/sfm_features), else the batch's own keypoints, NN matches and inliers."""
    export = read_batch_output(batch_dir)
    if calibrated is None:
        calibrated = not export.self_calibrated
    if sfm_features < 0:
        raise InputError(f"--sfm-features must be >= 0, got {sfm_features}")
    if sfm_features:
        if export.image_root is None:
            raise InputError(f"{batch_dir}/summary.json does not say where the images are")
        run = run_settings(batch_dir)
        export = densify(export, export.image_root, Path(batch_dir) / "sfm_features",
                         num_features=sfm_features, max_size=run.get("max_size"),
                         threshold=float(run.get("threshold", 1.0)), min_inliers=min_inliers)
    return write_database(export, db_path, calibrated=calibrated, min_inliers=min_inliers,
                          min_confidence=min_confidence), export
