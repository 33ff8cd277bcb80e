"""Structure from motion: COLMAP's own pipeline against ``vsmatch reconstruct``, same images.

    python bench/sfm_colmap.py [--dino-images 24] [--method M] [--min-inliers N] [--threads 1]
                               [--keep DIR] [--sets castle,dino]

For each image set, both pipelines get the ground-truth intrinsics (fixed in bundle
adjustment) and exhaustive pairs:

* **colmap**: pycolmap's SIFT extraction (its defaults: up to 8192 features, images up to
  3200 px), exhaustive matching with its geometric verification, incremental mapping;
* **vsmatch**: ``vsmatch.colmap.reconstruct`` (vsmatch batch with ``--method``, default the
  pipeline's DEFAULT_METHOD, then the database export and the same incremental mapper).

Sets: ``castle`` = ../shared/data/strecha/castle-P19 (19 images, 1536x1024; the folder has no
per-image cameras.txt, so the ground-truth poses are chained from its pairs_gt.txt, whose
relative poses agree to the cycle error printed), ``dino`` = the first ``--dino-images`` of
../shared/data/middlebury_dino (640x480, untextured; poses from its cameras.txt).

Printed per set and pipeline: images registered, the relative-rotation and relative-direction
errors (degrees; direction = angle between the baselines, sign included) over all pairs of
registered images against the ground truth (median, max), and seconds. Ends with one JSON
line. Every stage runs with ``--threads`` CPU threads (vsmatch: one worker process).
Wall times on a shared machine are noisy: compare figures from the same run only.
"""
from __future__ import annotations

import argparse
import json
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from vsmatch import colmap  # noqa: E402
from vsmatch.batch import BatchSettings, list_images  # noqa: E402
from vsmatch.pipeline import DEFAULT_METHOD  # noqa: E402

DATA = REPO.parent / "shared" / "data"


def cpu_model() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
        return next(ln.split(":", 1)[1].strip() for ln in out.splitlines() if ln.startswith("Model name"))
    except (OSError, StopIteration):
        return platform.processor() or "unknown"


def image_sets(dino_images: int, work: Path) -> dict[str, dict]:
    """name -> {folder, names, gt (name -> ModelView), cycle_deg}; subsets as symlink folders."""
    sets = {}
    castle = DATA / "strecha" / "castle-P19" / "images"
    cams = castle.parent.parent / "cameras.txt"
    if cams.is_file():
        gt, cycle = colmap.read_poses(cams), 0.0
    else:
        pf, prefix = DATA / "strecha" / "pairs_gt.txt", "castle-P19/images/"
        gt = colmap.poses_from_pairs(pf, prefix)
        cycle = colmap.pose_cycle_error_deg(pf, gt, prefix)
    sets["castle"] = {"folder": castle, "names": list_images(castle), "gt": gt, "cycle_deg": cycle}
    dino = DATA / "middlebury_dino"
    names = list_images(dino)[:dino_images]
    sub = work / "dino_images"
    sub.mkdir(parents=True, exist_ok=True)
    for n in names:
        if not (sub / n).is_symlink():  # a --keep folder of an earlier run has them
            (sub / n).symlink_to(dino / n)
    sets["dino"] = {"folder": sub, "names": names, "gt": colmap.read_poses(dino / "cameras.txt"),
                    "cycle_deg": 0.0}
    return sets


def errors_of(model_dir: Path | None, gt: dict) -> dict:
    """Registered images and relative-pose errors (median, max) against ``gt``."""
    if model_dir is None:
        return {"registered": 0, "rot_med": None, "rot_max": None, "dir_med": None, "dir_max": None}
    est = colmap.read_model(model_dir)
    rows = colmap.relative_pose_errors(est, gt)
    rot = [r["rot_err_deg"] for r in rows]
    dirs = [r["dir_err_deg"] for r in rows]
    f = (lambda v, fn: float(fn(v)) if v else None)
    return {"registered": len(est), "pairs": len(rows), "rot_med": f(rot, np.median),
            "rot_max": f(rot, np.max), "dir_med": f(dirs, np.median), "dir_max": f(dirs, np.max)}


def run_colmap(folder: Path, names: list[str], gt: dict, out: Path, threads: int) -> dict:
    """pycolmap's SIFT + exhaustive matching + incremental mapping with the GT intrinsics."""
    import pycolmap

    pycolmap.logging.minloglevel = 1
    out.mkdir(parents=True, exist_ok=True)
    db_path = out / "database.db"
    t0 = time.perf_counter()
    ext = pycolmap.FeatureExtractionOptions()
    ext.num_threads = threads
    ext.use_gpu = False
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    pycolmap.extract_features(str(db_path), str(folder), image_names=names,
                              camera_mode=pycolmap.CameraMode.PER_IMAGE, reader_options=reader,
                              extraction_options=ext, device=pycolmap.Device.cpu)
    # The known intrinsics of every image (COLMAP's pixel centres are at +0.5).
    db = pycolmap.Database.open(str(db_path))
    for im in db.read_all_images():
        cam = db.read_camera(im.camera_id)
        K = gt[im.name].camera.K
        cam.params = np.array([K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5])
        cam.has_prior_focal_length = True
        db.update_camera(cam)
    db.close()
    t_ext = time.perf_counter() - t0
    t0 = time.perf_counter()
    match = pycolmap.FeatureMatchingOptions()
    match.num_threads = threads
    match.use_gpu = False
    pycolmap.match_exhaustive(str(db_path), matching_options=match, device=pycolmap.Device.cpu)
    t_match = time.perf_counter() - t0
    t0 = time.perf_counter()
    opts = pycolmap.IncrementalPipelineOptions()
    opts.ba_refine_focal_length = False
    opts.ba_refine_principal_point = False
    opts.ba_refine_extra_params = False
    opts.num_threads = threads
    opts.random_seed = 0
    sparse = out / "sparse"
    sparse.mkdir(exist_ok=True)
    recs = pycolmap.incremental_mapping(str(db_path), str(folder), str(sparse), opts)
    t_map = time.perf_counter() - t0
    best = max(recs, key=lambda k: recs[k].num_reg_images()) if recs else None
    res = errors_of(sparse / str(best) if best is not None else None, gt)
    if best is not None:
        r = recs[best]
        res.update(points=r.num_points3D(), track=r.compute_mean_track_length(),
                   reproj=r.compute_mean_reprojection_error())
    res["seconds"] = {"features": t_ext, "matching": t_match, "mapping": t_map,
                      "total": t_ext + t_match + t_map}
    return res


def run_vsmatch(folder: Path, gt: dict, out: Path, method: str, threads: int,
                min_inliers: int, sfm_features: int) -> dict:
    """vsmatch reconstruct with the GT intrinsics as a per-image cameras file."""
    cams = out.parent / f"{out.name}_cameras.txt"
    lines = []
    for n, v in gt.items():
        K = v.camera.K
        w, h = v.camera.width or 0, v.camera.height or 0
        lines.append(f"{n} {w} {h} " + " ".join(repr(float(v)) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2])))
    cams.write_text("\n".join(lines) + "\n")
    t0 = time.perf_counter()
    rep = colmap.reconstruct(folder, out, cameras=cams, pairing="exhaustive",
                             settings=BatchSettings(method=method), workers=threads,
                             min_inliers=min_inliers, sfm_features=sfm_features)
    total = time.perf_counter() - t0
    res = errors_of(out / "sparse" / "0" if rep.models else None, gt)
    if rep.models:
        m = rep.models[0]
        res.update(points=m.num_points3D, track=m.mean_track_length,
                   reproj=m.mean_reprojection_error_px)
    res["seconds"] = {**{k: v for k, v in rep.timings.items() if k != "total"}, "total": total}
    res["pairs_ok"] = rep.batch.num_ok
    return res


def fmt(v, d=2):
    return "-" if v is None else f"{v:.{d}f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sets", default="castle,dino")
    ap.add_argument("--dino-images", type=int, default=24)
    ap.add_argument("--method", default=DEFAULT_METHOD, help="vsmatch's estimator")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--min-inliers", type=int, default=colmap.MIN_NUM_INLIERS,
                    help="vsmatch reconstruct --min-inliers")
    ap.add_argument("--sfm-features", type=int, default=colmap.SFM_FEATURES,
                    help="vsmatch reconstruct --sfm-features (0: the batch's own keypoints)")
    ap.add_argument("--keep", type=Path, default=None, help="keep the outputs here")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="sfm_colmap_")) if args.keep is None else args.keep
    work.mkdir(parents=True, exist_ok=True)
    results = {"cpu": cpu_model(), "method": args.method, "threads": args.threads,
               "min_inliers": args.min_inliers, "sfm_features": args.sfm_features, "sets": {}}
    try:
        sets = image_sets(args.dino_images, work)
        print(f"CPU: {results['cpu']}; threads {args.threads}; vsmatch method {args.method}, "
              f"--min-inliers {args.min_inliers}, --sfm-features {args.sfm_features}")
        print(f"{'set':8} {'pipeline':8} {'reg':>7} {'rot med':>8} {'rot max':>8} {'dir med':>8} "
              f"{'dir max':>8} {'points':>7} {'track':>6} {'reproj':>6} {'seconds':>8}")
        for name in [s.strip() for s in args.sets.split(",") if s.strip()]:
            s = sets[name]
            row = {"images": len(s["names"]), "gt_cycle_deg": s["cycle_deg"]}
            row["colmap"] = run_colmap(s["folder"], s["names"], s["gt"], work / name / "colmap",
                                       args.threads)
            row["vsmatch"] = run_vsmatch(s["folder"], s["gt"], work / name / "vsmatch", args.method,
                                         args.threads, args.min_inliers, args.sfm_features)
            for pipe in ("colmap", "vsmatch"):
                r = row[pipe]
                print(f"{name:8} {pipe:8} {r['registered']:>3}/{len(s['names']):<3} "
                      f"{fmt(r['rot_med'], 3):>8} {fmt(r['rot_max'], 3):>8} {fmt(r['dir_med'], 3):>8} "
                      f"{fmt(r['dir_max'], 3):>8} {r.get('points', 0):>7} {fmt(r.get('track')):>6} "
                      f"{fmt(r.get('reproj'), 3):>6} {r['seconds']['total']:>8.1f}", flush=True)
            results["sets"][name] = row
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)
    print(json.dumps(results))


if __name__ == "__main__":
    main()
