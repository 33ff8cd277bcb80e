"""vsmatch as a front end for COLMAP: batch results -> database -> pycolmap mapper -> sparse model.

Three parts, each usable alone:

* **export** (``export_database``): a finished ``vsmatch batch`` output folder (its
  ``summary.json`` and ``pairs/*_matches.npz``) becomes a COLMAP database written with
  pycolmap's ``Database`` API: one camera per distinct intrinsics (PINHOLE, OPENCV or
  FULL_OPENCV), one trivial rig and frame per image, the per-image SIFT keypoints, the raw
  NN matches of every pair, and its two-view geometry (vsmatch's inlier matches, E and the
  relative pose as ``cam2_from_cam1``; config CALIBRATED, or F / UNCALIBRATED when the
  intrinsics are only estimates). Batch describes every image once, so the keypoints of an
  image are the same arrays in every pair it is in; the export checks that and refuses
  otherwise (the keypoint indices of the matches would not agree across pairs).
* **mapping** (``run_mapper``): pycolmap's incremental mapper (or the global one) on that
  database into ``sparse/N/`` (COLMAP's binary model).
* **reading models** (``read_model``, ``read_poses``, ``camera_table_from_model``): a sparse
  model as per-image cameras and world-to-camera poses (ground truth, or ``--cameras``).

``reconstruct`` chains batch, export and mapping for ``vsmatch reconstruct``.

Pixel conventions: vsmatch (OpenCV) puts the centre of the top-left pixel at (0, 0), COLMAP
at (0.5, 0.5); keypoints and principal points gain 0.5 on the way into COLMAP and lose it on
the way out (as ``camera.py`` does for COLMAP's cameras.txt). Poses: COLMAP's
``cam_from_world`` is x_cam = R X + t, vsmatch's relative pose x_cam1 = R x_cam0 + t, so
vsmatch's (R, t) of a pair is COLMAP's ``cam2_from_cam1`` as it is.

Everything written is written atomically: the database to a temporary file in its folder
and renamed, the sparse models to a temporary folder and renamed; leftovers of a killed run
are removed by the next one.
"""
from __future__ import annotations

import json
import math
import os
import re
import shutil
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vsmatch.camera import Camera, load_camera_table
from vsmatch.errors import EstimationError, InputError, IntrinsicsError

SUMMARY_VERSION = 1
MAPPERS = ("incremental", "global")
# Pairs with fewer inliers stay out of the mapper's view graph (its min_num_matches; COLMAP's
# own default is 15). vsmatch returns a confident pose even for pairs that see different but
# alike walls (33-209 inliers on castle-P19's symmetric courtyard, against a median of 259 for
# the true pairs); at 15 they put five castle images on a mirror solution. 100 measured:
# castle-P19 rot. error median/max 2.06/177 -> 0.31/1.55 deg, dino (24) 1.21/169 -> 0.27/0.60,
# every image registered in both (docs/colmap.md).
MIN_NUM_INLIERS = 100
# Keypoints per image in the database (``--sfm-features``; 0: the batch's own). The network
# prunes the 2000 matches it was trained on and gives each pair its pose; bundle adjustment
# gains from many more points, so the database gets this many SIFT keypoints per image and,
# for every pair with a pose, their mutual nearest neighbours that pass Lowe's ratio test and
# lie within the threshold of that pose's epipolar geometry (guided matching: the pose is
# vsmatch's, the matches only refine the model). castle-P19, default method: median
# relative-rotation error 0.31 -> 0.15 deg (docs/colmap.md).
SFM_FEATURES = 8000


# ============================================================================ reading batch output


@dataclass
class ExportImage:
    """One image of the export: its name (relative to the image folder), keypoints
    (N, 2) float32 in OpenCV pixels, size (width, height), and camera."""

    name: str
    keypoints: np.ndarray
    size: tuple[int, int]
    camera: Camera


@dataclass
class ExportPair:
    """One successful pair: raw NN matches (M, 2) int64 into the images' keypoints, the
    inlier mask (M,) bool of vsmatch's estimate, its E (3, 3) and pose x1 = R x0 + t."""

    name0: str
    name1: str
    nn_matches: np.ndarray
    inliers: np.ndarray
    E: np.ndarray
    R: np.ndarray
    t: np.ndarray

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())


@dataclass
class BatchExport:
    """What a batch output folder holds for COLMAP: images with keypoints, pairs with a
    pose, and the images left out with the reason (failed to load, in no successful pair)."""

    images: dict[str, ExportImage]
    pairs: list[ExportPair]
    left_out: dict[str, str]
    image_root: Path | None
    #: some cameras came from the photos (EXIF or estimated: batch without intrinsics), not
    #: from a calibration: the database is then UNCALIBRATED and the mapper refines them
    self_calibrated: bool = False


def _cameras_of_result(z: Any) -> tuple[Camera, Camera]:
    """The cameras a result was computed with: its ``cameras`` key is JSON
    ``[[K(9) dist...], [K(9) dist...]]`` (batch.camera_signature), K0/K1 as a fallback."""
    try:
        sig = json.loads(str(z["cameras"]))
        cams = tuple(Camera(np.array(s[:9]).reshape(3, 3), np.array(s[9:]) if len(s) > 9 else None)
                     for s in sig)
        if len(cams) == 2:
            return cams  # type: ignore[return-value]
    except (ValueError, TypeError, KeyError):
        pass
    return Camera(z["K0"]), Camera(z["K1"])


def _add_image(images: dict[str, ExportImage], name: str, kpts: np.ndarray, size: np.ndarray,
               cam: Camera, where: Path) -> None:
    size_t = (int(size[0]), int(size[1]))
    cam = Camera(cam.K, cam.dist, *size_t)
    old = images.get(name)
    if old is None:
        images[name] = ExportImage(name, np.asarray(kpts, np.float32), size_t, cam)
        return
    if not np.array_equal(old.keypoints, kpts):
        raise InputError(
            f"{where}: the keypoints of {name} differ from those of another pair; the export "
            "needs each image described once (one batch run, one feature cache)")
    if not old.camera.same_as(cam):
        raise InputError(f"{where}: image {name} has different intrinsics in different pairs")


def read_batch_output(batch_dir: str | Path) -> BatchExport:
    """The images, keypoints and successful pairs of a finished ``vsmatch batch`` folder.

    Reads ``summary.json`` (the pair records and failed images) and every ``ok`` pair's
    ``pairs/*_matches.npz`` (keys ``keypoints0/1``, ``nn_matches``, ``inliers``, ``E``, ``R``,
    ``t``, ``image_size0/1``, ``cameras``).
    """
    root = Path(batch_dir)
    summary = root / "summary.json"
    try:
        doc = json.loads(summary.read_text(encoding="utf-8"))
        records = doc["pairs"]
    except FileNotFoundError:
        raise InputError(f"{root} is not a finished batch output folder (no summary.json)") from None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"cannot read {summary}: {exc}") from None
    src = doc.get("source", {})
    image_root = Path(src.get("folder") or src.get("root")) if (src.get("folder") or src.get("root")) else None
    left_out: dict[str, str] = dict(doc.get("failed_images") or {})
    images: dict[str, ExportImage] = {}
    pairs: list[ExportPair] = []
    seen: set[str] = set()
    sources: set[str] = set()
    for rec in records:
        seen.update((rec["image0"], rec["image1"]))
        if rec.get("status") != "ok" or not rec.get("result"):
            continue
        path = root / rec["result"]
        try:
            with np.load(path) as z:
                n0, n1 = str(z["image0"]), str(z["image1"])
                cam0, cam1 = _cameras_of_result(z)
                sources.update(str(z[k]) for k in ("K0_source", "K1_source") if k in z.files)
                _add_image(images, n0, z["keypoints0"], z["image_size0"], cam0, path)
                _add_image(images, n1, z["keypoints1"], z["image_size1"], cam1, path)
                pairs.append(ExportPair(n0, n1, np.asarray(z["nn_matches"], np.int64).reshape(-1, 2),
                                        np.asarray(z["inliers"], bool).reshape(-1),
                                        np.asarray(z["E"], np.float64), np.asarray(z["R"], np.float64),
                                        np.asarray(z["t"], np.float64).reshape(3)))
        except (OSError, ValueError, KeyError) as exc:
            raise InputError(f"cannot read batch result {path}: {exc}") from None
    for name in sorted(seen - set(images) - set(left_out)):
        reasons = sorted({r["reason"] for r in records if name in (r["image0"], r["image1"])
                          and r.get("reason")})
        left_out[name] = "no pair with a pose" + (f" ({reasons[0]})" if reasons else "")
    return BatchExport(images, pairs, left_out, image_root,
                       self_calibrated=bool(sources - {"file"}))


# ============================================================================ guided matches


def guided_inliers(matches, kpts0: np.ndarray, kpts1: np.ndarray, cam0: Camera, cam1: Camera,
                   E: np.ndarray, threshold_px: float, ratio: float | None = None) -> np.ndarray:
    """(M,) bool: which NN ``matches`` (features.Matches) are mutual, pass Lowe's ratio test
    and have a Sampson error under E below ``threshold_px`` (pixels at the mean focal length
    of both cameras; distortion undone through the cameras)."""
    from vsmatch.camera import normalize_points
    from vsmatch.geometry import sampson_sq
    from vsmatch.pipeline import LOWE_RATIO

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
            threshold: float = 1.0, min_inliers: int = MIN_NUM_INLIERS) -> BatchExport:
    """``export`` with ``num_features`` SIFT keypoints per image (cached in ``cache_dir``) and,
    for every pair with ``min_inliers``+ inliers, the guided matches of those keypoints
    under the pair's E as its inliers (its pose unchanged). Where the ratio test leaves fewer
    guided matches than the pair's own inliers (weak texture), the pair keeps its own inliers
    instead, in the dense keypoints' indices (OpenCV's 2000 strongest SIFT keypoints are
    among its 8000; a keypoint not found there drops its match), one to one: a pair the batch
    verified never reaches the mapper with fewer matches. Pairs with fewer inliers keep their
    pose but get no matches (the mapper would not use them; matching them would cost as much
    as the others)."""
    from vsmatch.features import DEFAULT_MAX_SIZE, FeatureCache, match_nn

    root = Path(image_root)
    cache = FeatureCache(cache_dir, num_features=num_features, max_items=64,
                         max_size=DEFAULT_MAX_SIZE if max_size is None else max_size)
    feats = {}
    images: dict[str, ExportImage] = {}
    dense_index: dict[str, np.ndarray] = {}  # batch keypoint -> dense keypoint (-1: none)
    for name, im in export.images.items():
        f = cache.get(root / name)
        if tuple(f.image_size) != tuple(im.size):
            raise InputError(f"{root / name} is {f.image_size[0]}x{f.image_size[1]} now, the "
                             f"batch saw {im.size[0]}x{im.size[1]}: rerun the batch")
        feats[name] = f.features
        images[name] = ExportImage(name, f.features.keypoints.astype(np.float32), im.size, im.camera)
        where = {xy: i for i, xy in enumerate(map(tuple, f.features.keypoints.tolist()))}
        dense_index[name] = np.array([where.get(xy, -1) for xy in map(tuple, im.keypoints.tolist())],
                                     np.int64).reshape(-1)
    pairs = []
    for p in export.pairs:
        if p.num_inliers < min_inliers:
            pairs.append(ExportPair(p.name0, p.name1, np.zeros((0, 2), np.int64),
                                    np.zeros(0, bool), p.E, p.R, p.t))
            continue
        f0, f1 = feats[p.name0], feats[p.name1]
        nn = match_nn(f0, f1)
        inl = guided_inliers(nn, f0.keypoints, f1.keypoints, images[p.name0].camera,
                             images[p.name1].camera, p.E, threshold)
        m = nn.matches.astype(np.int64)
        if inl.sum() < p.num_inliers:
            m = _own_inliers_in(p, dense_index[p.name0], dense_index[p.name1])
            inl = np.ones(len(m), bool)
        pairs.append(ExportPair(p.name0, p.name1, m, inl, p.E, p.R, p.t))
    return BatchExport(images, pairs, dict(export.left_out), export.image_root,
                       self_calibrated=export.self_calibrated)


# ============================================================================ the database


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


def _remove_stale(folder: Path, prefix: str) -> None:
    for p in folder.glob(f"{prefix}*"):
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)


def write_database(export: BatchExport, db_path: str | Path, *, calibrated: bool = True,
                   min_inliers: int = MIN_NUM_INLIERS) -> DatabaseStats:
    """The COLMAP database of ``export`` at ``db_path`` (replaced atomically).

    calibrated=True: the intrinsics are known (``has_prior_focal_length``), two-view
    geometries are CALIBRATED with E and ``cam2_from_cam1``. False (estimated intrinsics):
    UNCALIBRATED with F = K1'^-T E K0'^-1 in COLMAP's pixels.
    """
    import pycolmap

    if len(export.images) < 2 or not export.pairs:
        raise EstimationError("no pair of images has a pose, nothing to export"
                              + _left_out_hint(export.left_out))
    db_path = Path(db_path)
    db_path.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale(db_path.parent, f".{db_path.name}.tmp")
    fd, tmp_name = tempfile.mkstemp(prefix=f".{db_path.name}.tmp", dir=db_path.parent)
    os.close(fd)
    os.unlink(tmp_name)  # sqlite creates it; an empty file would be taken for a database
    tmp = Path(tmp_name)
    try:
        db = pycolmap.Database.open(str(tmp))
        try:
            stats = _fill_database(db, export, calibrated, min_inliers, pycolmap)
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
                   pycolmap) -> DatabaseStats:
    cam_ids: dict[tuple, int] = {}
    image_ids: dict[str, int] = {}
    colmap_K: dict[str, np.ndarray] = {}
    for name in sorted(export.images, key=_natural):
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
    verified = inliers_total = 0
    for p in export.pairs:
        i0, i1 = image_ids[p.name0], image_ids[p.name1]
        nn = p.nn_matches.astype(np.uint32)
        db.write_matches(i0, i1, nn)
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
                         int(inliers_total), calibrated)


def fundamental_from_essential(E: np.ndarray, K0: np.ndarray, K1: np.ndarray) -> np.ndarray:
    """F (3, 3) = K1^-T E K0^-1 with x1^T F x0 = 0 in pixels, scaled to unit Frobenius norm."""
    F = np.linalg.inv(K1).T @ np.asarray(E, np.float64) @ np.linalg.inv(K0)
    return F / np.linalg.norm(F)


def export_database(batch_dir: str | Path, db_path: str | Path, *,
                    calibrated: bool | None = None, sfm_features: int = SFM_FEATURES,
                    min_inliers: int = MIN_NUM_INLIERS) -> tuple[DatabaseStats, BatchExport]:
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
        run = _run_settings(batch_dir)
        export = densify(export, export.image_root, Path(batch_dir) / "sfm_features",
                         num_features=sfm_features, max_size=run.get("max_size"),
                         threshold=float(run.get("threshold", 1.0)), min_inliers=min_inliers)
    return write_database(export, db_path, calibrated=calibrated, min_inliers=min_inliers), export


def _run_settings(batch_dir: str | Path) -> dict[str, Any]:
    """The settings of a batch output folder (its run.json), {} when unreadable."""
    try:
        return json.loads((Path(batch_dir) / "run.json").read_text(encoding="utf-8"))["settings"]
    except (OSError, ValueError, KeyError, TypeError):
        return {}


def _left_out_hint(left_out: dict[str, str]) -> str:
    if not left_out:
        return ""
    name, why = next(iter(sorted(left_out.items())))
    more = f" and {len(left_out) - 1} more" if len(left_out) > 1 else ""
    return f" ({name}: {why}{more})"


def _natural(name: str) -> list[Any]:
    # img2 before img10 (the order batch lists a folder in); ties broken by the plain name.
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)] + [name]


# ============================================================================ mapping


@dataclass
class ModelStats:
    """One sparse model: its folder and COLMAP's statistics of it."""

    index: int
    path: Path
    registered: list[str]
    num_points3D: int
    mean_track_length: float
    mean_reprojection_error_px: float
    mean_observations_per_image: float

    def as_dict(self) -> dict[str, Any]:
        return {"index": self.index, "path": str(self.path), "num_registered": len(self.registered),
                "num_points3D": self.num_points3D, "mean_track_length": self.mean_track_length,
                "mean_reprojection_error_px": self.mean_reprojection_error_px,
                "mean_observations_per_image": self.mean_observations_per_image,
                "registered": self.registered}


def _finite(v: float) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def model_stats(index: int, path: Path, rec) -> ModelStats:
    """Statistics of a pycolmap.Reconstruction (names of the registered images, sorted)."""
    names = sorted((rec.images[i].name for i in rec.reg_image_ids()), key=_natural)
    return ModelStats(index, path, names, int(rec.num_points3D()),
                      _finite(rec.compute_mean_track_length()),
                      _finite(rec.compute_mean_reprojection_error()),
                      _finite(rec.compute_mean_observations_per_reg_image()))


def _quiet_colmap() -> None:
    import pycolmap

    # COLMAP logs every step through glog on stderr (and Ceres warns about every failed
    # LM step, which is routine, and logs "no model" as an error that vsmatch reports itself
    # in one line): keep only fatal messages.
    pycolmap.logging.minloglevel = 3


def run_mapper(db_path: str | Path, image_dir: str | Path, sparse_dir: str | Path, *,
               mapper: str = "incremental", refine_intrinsics: bool = False,
               min_inliers: int = MIN_NUM_INLIERS, num_threads: int = 1, seed: int = 0,
               verbose: bool = False) -> list[ModelStats]:
    """pycolmap's mapper on ``db_path`` -> ``sparse_dir/N/`` (binary), largest model first.

    The models are made in a temporary folder next to ``sparse_dir`` and renamed over it,
    so a killed run leaves the previous models (or none), never half of them.
    refine_intrinsics=False keeps known intrinsics fixed in bundle adjustment. Pairs with
    fewer than ``min_inliers`` inlier matches are left out of the mapper's view graph.
    """
    import pycolmap

    if mapper not in MAPPERS:
        raise InputError(f"bad --mapper {mapper!r}: use one of {', '.join(MAPPERS)}")
    if not verbose:
        _quiet_colmap()
    sparse_dir = Path(sparse_dir)
    parent = sparse_dir.parent
    _remove_stale(parent, f".{sparse_dir.name}.tmp")
    tmp = Path(tempfile.mkdtemp(prefix=f".{sparse_dir.name}.tmp", dir=parent))
    try:
        if mapper == "incremental":
            opts = pycolmap.IncrementalPipelineOptions()
            opts.ba_refine_focal_length = refine_intrinsics
            opts.ba_refine_principal_point = False
            opts.ba_refine_extra_params = refine_intrinsics
            opts.min_num_matches = min_inliers
            opts.num_threads = num_threads
            opts.random_seed = seed
            opts.extract_colors = True
            recs = pycolmap.incremental_mapping(str(db_path), str(image_dir), str(tmp), opts)
        else:
            opts = pycolmap.GlobalPipelineOptions()
            opts.min_num_matches = min_inliers
            opts.num_threads = num_threads
            opts.random_seed = seed
            m = opts.mapper
            # This wheel has no CUDA: asking for the GPU only logs a warning per stage.
            m.global_positioning.use_gpu = False
            m.bundle_adjustment.ceres.use_gpu = False
            m.bundle_adjustment.refine_focal_length = refine_intrinsics
            m.bundle_adjustment.refine_principal_point = False
            m.bundle_adjustment.refine_extra_params = refine_intrinsics
            recs = pycolmap.global_mapping(str(db_path), str(image_dir), str(tmp), opts)
        # Largest model first, renumbered 0.. in that order (COLMAP's own numbering is by
        # creation); each rewritten so the folder holds exactly the returned models.
        ordered = sorted(recs.values(), key=lambda r: -r.num_reg_images())
        final = tmp / "models"
        final.mkdir()
        stats = []
        for k, rec in enumerate(ordered):
            d = final / str(k)
            d.mkdir()
            rec.write_binary(str(d))
            stats.append(model_stats(k, sparse_dir / str(k), rec))
        old = parent / f".{sparse_dir.name}.tmp-old"
        if sparse_dir.exists():
            os.replace(sparse_dir, old)
        os.replace(final, sparse_dir)
        shutil.rmtree(old, ignore_errors=True)
        return stats
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


# ============================================================================ reading models


@dataclass
class ModelView:
    """One registered image of a model: camera and world-to-camera pose x_cam = R X + t."""

    camera: Camera
    R: np.ndarray
    t: np.ndarray


def _load_reconstruction(path: str | Path):
    import pycolmap

    p = Path(path)
    if not p.is_dir() or not any((p / f).is_file() for f in ("cameras.bin", "cameras.txt")):
        raise InputError(f"not a COLMAP sparse model folder (cameras.bin/images.bin): {p}")
    try:
        return pycolmap.Reconstruction(str(p))
    except Exception as exc:  # noqa: BLE001 - pycolmap raises plain RuntimeError/ValueError
        raise InputError(f"cannot read COLMAP model {p}: {' '.join(str(exc).split())}") from None


def _camera_lines(rec) -> tuple[str, str]:
    """cameras.txt and images.txt text (no 2-D points) of a reconstruction's images."""
    cams = ["# CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]"]
    for cid, c in sorted(rec.cameras.items()):
        cams.append(" ".join([str(cid), c.model.name, str(c.width), str(c.height)]
                             + [repr(float(v)) for v in c.params]))
    ims = ["# IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME"]
    for iid, im in sorted(rec.images.items()):
        ims.append(f"{iid} 1 0 0 0 0 0 0 {im.camera_id} {im.name}")
        ims.append("")
    return "\n".join(cams) + "\n", "\n".join(ims) + "\n"


def camera_table_from_model(model_dir: str | Path, dest_dir: str | Path) -> Path:
    """Write the model's intrinsics as COLMAP text (``cameras.txt`` + ``images.txt``) into
    ``dest_dir`` and return the cameras.txt path, which every ``--cameras`` option reads
    (``camera.load_camera_table``). Camera models: those camera.py supports."""
    from vsmatch.files import write_bytes_atomic

    rec = _load_reconstruction(model_dir)
    cams, ims = _camera_lines(rec)
    dest = Path(dest_dir)
    dest.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(dest / "images.txt", ims.encode())
    write_bytes_atomic(dest / "cameras.txt", cams.encode())
    return dest / "cameras.txt"


def read_model(model_dir: str | Path) -> dict[str, ModelView]:
    """Per registered image of a COLMAP sparse model: its Camera (OpenCV pixels) and pose."""
    rec = _load_reconstruction(model_dir)
    with tempfile.TemporaryDirectory() as tmp:
        cams, ims = _camera_lines(rec)
        (Path(tmp) / "cameras.txt").write_text(cams)
        (Path(tmp) / "images.txt").write_text(ims)
        table = load_camera_table(Path(tmp) / "cameras.txt")
        out = {}
        for iid in rec.reg_image_ids():
            im = rec.images[iid]
            pose = im.cam_from_world()
            m = pose.matrix()
            out[im.name] = ModelView(table.get(im.name), np.asarray(m[:, :3], np.float64),
                                     np.asarray(m[:, 3], np.float64))
    return out


def read_poses(path: str | Path) -> dict[str, ModelView]:
    """Ground-truth cameras and poses: a COLMAP sparse model folder, or a ``cameras.txt`` of
    ../shared/data (``name w h fx fy cx cy R_w2c(9) t_w2c(3)`` per line)."""
    p = Path(path)
    if p.is_dir():
        return read_model(p)
    table = load_camera_table(p)
    out = {}
    for line in p.read_text(encoding="utf-8").splitlines():
        toks = line.split("#", 1)[0].split()
        if not toks:
            continue
        if len(toks) < 19:
            raise InputError(f"{p}: no pose on the line of {toks[0]} (needs R_w2c(9) t_w2c(3))")
        vals = np.array([float(v) for v in toks[7:19]])
        out[toks[0]] = ModelView(table.get(toks[0]), vals[:9].reshape(3, 3), vals[9:12])
    return out


def poses_from_pairs(pairs_file: str | Path, prefix: str = "") -> dict[str, ModelView]:
    """World-to-camera poses from a ground-truth pairs file (``T_0to1`` per line) whose
    images have no absolute poses: the pairs' graph is walked breadth-first from its first
    image (the world frame is that camera's; scale is the file's). Names are those after
    ``prefix`` (lines of other names are skipped). Relative poses of any two images are exact
    when the file's are consistent (``pose_cycle_error_deg`` checks that).
    """
    from vsmatch.pairs import read_pairs

    edges: dict[str, list[tuple[str, np.ndarray, Camera]]] = {}
    cams: dict[str, Camera] = {}
    for info in read_pairs(pairs_file):
        if info.T_0to1 is None or not (info.name0.startswith(prefix) and info.name1.startswith(prefix)):
            continue
        a, b = info.name0[len(prefix):], info.name1[len(prefix):]
        T = np.asarray(info.T_0to1, np.float64).reshape(4, 4)
        edges.setdefault(a, []).append((b, T, Camera(info.K1)))
        edges.setdefault(b, []).append((a, np.linalg.inv(T), Camera(info.K0)))
        cams.setdefault(a, Camera(info.K0))
        cams.setdefault(b, Camera(info.K1))
    if not edges:
        raise InputError(f"{pairs_file}: no pairs with T_0to1 under {prefix!r}")
    start = min(edges, key=_natural)
    poses = {start: np.eye(4)}
    queue = [start]
    while queue:
        a = queue.pop(0)
        for b, T, _ in edges[a]:
            if b not in poses:
                poses[b] = T @ poses[a]
                queue.append(b)
    return {n: ModelView(cams[n], P[:3, :3].copy(), P[:3, 3].copy()) for n, P in poses.items()}


def pose_cycle_error_deg(pairs_file: str | Path, poses: dict[str, ModelView],
                         prefix: str = "") -> float:
    """The largest rotation error (degrees) of the file's own pairs under ``poses``."""
    from vsmatch.pairs import read_pairs
    from vsmatch.geometry import rotation_error_deg

    worst = 0.0
    for info in read_pairs(pairs_file):
        if not (info.name0.startswith(prefix) and info.name1.startswith(prefix)):
            continue
        a, b = info.name0[len(prefix):], info.name1[len(prefix):]
        if info.T_0to1 is None or a not in poses or b not in poses:
            continue
        R, _ = _relative(poses[a], poses[b])
        worst = max(worst, float(rotation_error_deg(R, np.asarray(info.T_0to1).reshape(4, 4)[:3, :3])))
    return worst


def relative_pose_errors(est: dict[str, ModelView], gt: dict[str, ModelView],
                         names: Sequence[str] | None = None) -> list[dict[str, Any]]:
    """Rotation and translation-direction errors (degrees) of every pair of images present in
    both ``est`` and ``gt`` (or of ``names``): relative pose R_j R_i^T, t_j - R_rel t_i.

    The direction error is the plain angle between the two directions (a flipped baseline
    counts as 180 degrees: a reconstruction has a sign).
    """
    from vsmatch.geometry import rotation_error_deg

    common = [n for n in (names or sorted(est, key=_natural)) if n in est and n in gt]
    rows = []
    for a_i, a in enumerate(common):
        for b in common[a_i + 1:]:
            Re, te = _relative(est[a], est[b])
            Rg, tg = _relative(gt[a], gt[b])
            cos = float(np.dot(te, tg) / max(np.linalg.norm(te) * np.linalg.norm(tg), 1e-300))
            rows.append({"image0": a, "image1": b, "rot_err_deg": float(rotation_error_deg(Re, Rg)),
                         "dir_err_deg": math.degrees(math.acos(max(-1.0, min(1.0, cos))))})
    return rows


def _relative(v0: ModelView, v1: ModelView) -> tuple[np.ndarray, np.ndarray]:
    R = v1.R @ v0.R.T
    return R, v1.t - R @ v0.t


# ============================================================================ reconstruct


@dataclass
class ReconstructReport:
    """Everything ``vsmatch reconstruct`` did; ``as_dict`` is DIR/summary.json."""

    out: Path
    num_images: int
    batch: Any
    database: DatabaseStats | None
    models: list[ModelStats]
    left_out: dict[str, str]
    timings: dict[str, float]
    mapper: str
    settings: dict[str, Any] = field(default_factory=dict)

    @property
    def registered(self) -> list[str]:
        return self.models[0].registered if self.models else []

    def as_dict(self) -> dict[str, Any]:
        b = self.batch
        return {
            "version": SUMMARY_VERSION,
            "num_images": self.num_images,
            "num_registered": len(self.registered),
            "mapper": self.mapper,
            "settings": self.settings,
            "pairs": {"total": len(b.records), "ok": b.num_ok, "failed": b.num_failed,
                      "computed": b.computed, "resumed": b.resumed,
                      "verified": self.database.num_verified if self.database else 0},
            "database": None if self.database is None else {
                "path": str(self.database.path), "num_cameras": self.database.num_cameras,
                "num_images": self.database.num_images, "num_pairs": self.database.num_pairs,
                "num_inlier_matches": self.database.num_inlier_matches,
                "calibrated": self.database.calibrated},
            "models": [m.as_dict() for m in self.models],
            "left_out": dict(sorted(self.left_out.items(), key=lambda kv: _natural(kv[0]))),
            "timings_s": self.timings,
        }


def write_summary(report: ReconstructReport) -> Path:
    from vsmatch.files import write_bytes_atomic

    path = report.out / "summary.json"
    write_bytes_atomic(path, (json.dumps(report.as_dict(), indent=1, allow_nan=False) + "\n").encode())
    return path


def default_pairing(num_images: int) -> str:
    """Exhaustive up to 40 images (780 pairs), else sequential:10 (a video's neighbours)."""
    return "exhaustive" if num_images <= 40 else "sequential:10"


def reconstruct(images: str | Path, out: str | Path, *, k_file: str | Path | None = None,
                cameras: str | Path | None = None, pairing: str | None = None,
                settings=None, workers: int = 1, mapper: str = "incremental",
                min_inliers: int = MIN_NUM_INLIERS, intrinsics_estimated: bool = False,
                sfm_features: int = SFM_FEATURES,
                progress: bool = False,
                console=None) -> ReconstructReport:
    """Folder of photos -> DIR/batch (vsmatch batch), DIR/database.db, DIR/sparse/N, summary.

    ``cameras`` may be a COLMAP sparse model folder (its intrinsics are used).
    ``intrinsics_estimated``: the intrinsics are guesses (EXIF / estimated): the database gets
    F / UNCALIBRATED and bundle adjustment refines focal length and distortion.
    Raises EstimationError (after writing the summary) when the mapper registers nothing.
    """
    from vsmatch.batch import list_images, run_batch

    if mapper not in MAPPERS:
        raise InputError(f"bad --mapper {mapper!r}: use one of {', '.join(MAPPERS)}")
    images, out = Path(images), Path(out)
    if not images.is_dir():
        raise InputError(f"IMAGES must be a folder of photos: {images}")
    names = list_images(images)
    if len(names) < 2:
        raise InputError(f"{images} has {len(names)} image(s); at least 2 are needed")
    if min_inliers < 1:
        raise InputError(f"--min-inliers must be >= 1, got {min_inliers}")
    if sfm_features < 0:
        raise InputError(f"--sfm-features must be >= 0, got {sfm_features}")
    if out.exists() and not out.is_dir():
        raise InputError(f"--out exists and is not a folder: {out}")
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    t_all = time.perf_counter()
    if cameras is not None and Path(cameras).is_dir():
        cameras = camera_table_from_model(cameras, out / "model_cameras")
    pairing = pairing or default_pairing(len(names))
    t0 = time.perf_counter()
    report = run_batch(images, out / "batch", pairing=pairing, k_file=k_file, cameras=cameras,
                       settings=settings, workers=workers, progress=progress, console=console)
    timings["batch"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    export = read_batch_output(out / "batch")
    # Without --K / --cameras the batch took the cameras from the photos (EXIF, else one
    # estimated focal per camera): they are guesses the mapper refines.
    intrinsics_estimated = intrinsics_estimated or export.self_calibrated
    for n in names:
        if n not in export.images and n not in export.left_out:
            export.left_out[n] = "in no pair"
    timings["database"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    if sfm_features:
        run = _run_settings(out / "batch")  # the settings the batch ran with, as batch --colmap
        export = densify(export, images, out / "batch" / "sfm_features", num_features=sfm_features,
                         max_size=run.get("max_size"), threshold=float(run.get("threshold", 1.0)),
                         min_inliers=min_inliers)
    timings["guided matching"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    db = write_database(export, out / "database.db", calibrated=not intrinsics_estimated,
                        min_inliers=min_inliers)
    timings["database"] += time.perf_counter() - t0
    t0 = time.perf_counter()
    models = run_mapper(db.path, images, out / "sparse", mapper=mapper,
                        refine_intrinsics=intrinsics_estimated, min_inliers=min_inliers,
                        num_threads=workers)
    timings["mapping"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - t_all
    left = dict(export.left_out)
    registered = set(models[0].registered) if models else set()
    for n in export.images:
        if n not in registered:
            where = next((m.index for m in models if n in m.registered), None)
            left[n] = ("not registered by the mapper" if where is None
                       else f"registered only in the smaller model sparse/{where}")
    s = {**report_settings(report, pairing, mapper), "min_inliers": min_inliers,
         "sfm_features": sfm_features}
    rep = ReconstructReport(out, len(names), report, db, models, left, timings, mapper, s)
    write_summary(rep)
    if not models:
        raise EstimationError(f"the mapper registered no images ({db.num_verified} of "
                              f"{db.num_pairs} pairs have {min_inliers}+ inliers); "
                              f"see {out / 'summary.json'}")
    return rep


def report_settings(batch_report, pairing: str, mapper: str) -> dict[str, Any]:
    """The settings summary.json records: the batch run's (run.json) plus pairing and mapper."""
    return {"pairing": pairing, "mapper": mapper, **_run_settings(batch_report.out)}


def render_report(rep: ReconstructReport):
    """A rich table: per model images, points, track length, reprojection error; stage times;
    the images left out."""
    from rich import box
    from rich.console import Group
    from rich.table import Table
    from rich.text import Text

    b = rep.batch
    head = Text(f"{len(rep.registered)} of {rep.num_images} images registered; pairs: {b.num_ok} "
                f"ok, {b.num_failed} failed ({b.computed} computed, {b.resumed} resumed)")
    t = Table(box=box.SIMPLE_HEAD, title=None)
    for c in ("model", "images", "points", "track length", "reproj. error px", "obs./image"):
        t.add_column(c, justify="right")
    for m in rep.models:
        t.add_row(f"sparse/{m.index}", str(len(m.registered)), str(m.num_points3D),
                  _fmt(m.mean_track_length), _fmt(m.mean_reprojection_error_px, 3),
                  _fmt(m.mean_observations_per_image, 1))
    times = Text("seconds: " + ", ".join(f"{k} {v:.1f}" for k, v in rep.timings.items()))
    parts = [head, t, times]
    if rep.left_out:
        lt = Table(box=box.SIMPLE_HEAD)
        lt.add_column("left out")
        lt.add_column("why", overflow="fold")
        items = sorted(rep.left_out.items(), key=lambda kv: _natural(kv[0]))
        for n, why in items[:20]:
            lt.add_row(n, why)
        if len(items) > 20:
            lt.add_row("…", f"{len(items) - 20} more in summary.json")
        parts.append(lt)
    return Group(*parts)


def _fmt(v: float | None, digits: int = 2) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


__all__ = [
    "BatchExport", "DatabaseStats", "ExportImage", "ExportPair", "ModelStats", "ModelView",
    "ReconstructReport", "camera_table_from_model", "colmap_camera", "export_database",
    "fundamental_from_essential", "pose_cycle_error_deg", "poses_from_pairs", "read_batch_output",
    "read_model", "read_poses",
    "reconstruct", "relative_pose_errors", "render_report", "run_mapper", "write_database",
]
