"""The pose commands: ``pair`` (one pair), ``batch`` (many), ``reconstruct`` (COLMAP)."""
from __future__ import annotations

from pathlib import Path

import click
import numpy as np

import vsmatch.batch
from vsmatch import colmap
from vsmatch.camera import load_camera, load_cameras
from vsmatch.confidence import WARN_BELOW, low_confidence_reason
from vsmatch.cli.app import main
from vsmatch.cli.options import (check_image_files, check_network_files, interrupted, load_pose_file,
                                 max_size_option, method_option, network_options, precision_option,
                                 ransac_options, write_json, write_npz)
from vsmatch.errors import InputError, PartialFailure
from vsmatch.features import load_image
from vsmatch.files import check_output_file, check_output_folder
from vsmatch.geometry import rotation_error_deg, translation_error_deg
from vsmatch.pipeline import DEFAULT_METHOD, TwoViewEstimator, is_vsformer
from vsmatch.viz import draw_matches, legend, save_image


@main.command()
@click.argument("img1", type=click.Path(dir_okay=True, path_type=Path))
@click.argument("img2", type=click.Path(dir_okay=True, path_type=Path))
@click.option("--K", "k_file", default=None, type=click.Path(path_type=Path),
              help="Intrinsics of image 1 (and of image 2 unless --K2): 3x3 text, "
                   "'fx fy cx cy [dist]', 3x4 projection, KITTI calib.txt (FILE#P2 picks P2), "
                   "COLMAP cameras.txt (FILE#ID), OpenCV YAML/XML/JSON, ROS camera_info YAML. "
                   "Without it: EXIF, else the focal length estimated from the pair.")
@click.option("--K2", "k2_file", type=click.Path(path_type=Path), default=None,
              help="Intrinsics of image 2 when they differ (alone: image 1 from EXIF/the pair).")
@click.option("--no-exif", is_flag=True,
              help="Without --K: ignore EXIF and estimate the focal length from the pair.")
@method_option
@click.option("--threshold", default=1.0, show_default=True, type=float,
              help="Inlier threshold in pixels (as OpenCV means it).")
@ransac_options
@network_options(backend="auto")
@click.option("--gt", "gt_file", type=click.Path(path_type=Path), default=None,
              help="Ground-truth pose (4x4 T_0to1 or 3x4 R|t) to print the errors against.")
@click.option("--json", "json_out", type=click.Path(path_type=Path), default=None,
              help="Write the result as JSON.")
@click.option("--npz", "npz_out", type=click.Path(path_type=Path), default=None,
              help="Write the result as .npz.")
@click.option("--viz", "viz_out", type=click.Path(path_type=Path), default=None,
              help="Write a picture of the inlier matches, coloured by the network's confidence "
                   "(blue low, red high), with a legend.")
@click.option("--viz-outliers", is_flag=True, help="Also draw the outliers (faint red) in --viz.")
@max_size_option
@precision_option
@click.option("--quiet", "-q", is_flag=True, help="Print nothing but errors (no warnings, no tables).")
def pair(img1: Path, img2: Path, k_file: Path, k2_file: Path | None, method: str | None,
         threshold: float, prob: float, max_iters: int, weights: str, backend: str,
         onnx_file: Path | None, device: str, gt_file: Path | None, json_out: Path | None,
         npz_out: Path | None, viz_out: Path | None, viz_outliers: bool, max_size: int,
         quiet: bool, no_exif: bool = False, precision: str = "auto") -> None:
    """Relative pose of IMG2 with respect to IMG1 (x2 = R x1 + t, |t| = 1)."""
    # Everything that can be checked without reading images or loading the network first.
    if threshold <= 0:
        raise InputError(f"--threshold must be positive, got {threshold}")
    check_image_files(img1, img2)
    for out in (json_out, npz_out, viz_out):
        if out is not None:
            check_output_file(out)
    check_network_files(method, weights, backend, onnx_file, precision, device)

    method = method or DEFAULT_METHOD
    if k_file is not None:
        cam0, cam1 = load_cameras(k_file, k2_file)
    else:  # None: from EXIF or the pair (pipeline.estimate_with_guesses)
        cam0, cam1 = None, (load_camera(k2_file) if k2_file is not None else None)
    gt = load_pose_file(gt_file) if gt_file is not None else None
    est = TwoViewEstimator(method=method, weights=weights, backend=backend, device=device,
                           threshold=threshold, prob=prob, max_iters=max_iters,
                           onnx=str(onnx_file) if onnx_file else None, max_size=max_size,
                           precision=precision)
    res = est.estimate(img1, img2, cam0, cam1, use_exif=not no_exif)
    for warning in [] if quiet else res.warnings:
        click.echo(f"warning: {warning}", err=True)
    if not quiet and res.confidence is not None and res.confidence < WARN_BELOW:
        reason = low_confidence_reason(res.confidence_stats or {}, (res.K1_source, res.K2_source))
        click.echo(f"warning: low confidence {res.confidence:.2f} that the pose is within 5°: "
                   f"{reason}", err=True)

    errors = None
    if gt is not None:
        errors = {"rotation_error_deg": rotation_error_deg(res.R, gt[0]),
                  "translation_error_deg": translation_error_deg(res.t, gt[1])}
    if json_out is not None or npz_out is not None:
        doc = res.to_dict()
        doc.update({"image1": str(img1), "image2": str(img2)})
        if errors:
            doc.update(errors)
        if json_out is not None:
            write_json(json_out, doc)
        if npz_out is not None:
            arrays = res.arrays()
            if errors:
                arrays.update({k: np.array(v) for k, v in errors.items()})
            write_npz(npz_out, arrays)
    if viz_out is not None:
        scores = res.scores if is_vsformer(res.method) else None
        max_lines = 150  # a readable picture; the legend says how many are drawn
        canvas = draw_matches(load_image(img1), load_image(img2), res.keypoints1,
                              res.keypoints2, res.matches, res.inliers, max_lines=max_lines,
                              scores=scores, show_outliers=viz_outliers,
                              text=legend(res.method, res.num_inliers, res.num_matches, errors,
                                          shown=min(max_lines, res.num_inliers)))
        save_image(viz_out, canvas)
    if not quiet:
        print_result(res, errors)


def print_result(res, errors: dict | None) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console()
    pose = Table(title=f"relative pose ({res.method})", show_header=False)
    for i in range(3):
        pose.add_row(*(f"{v: .6f}" for v in res.R[i]), f"{res.t[i]: .6f}")
    console.print(pose)
    info = Table(show_header=False)
    info.add_row("matches", str(res.num_matches))
    info.add_row("inliers", str(res.num_inliers))
    if res.confidence is not None:
        info.add_row("confidence", f"{res.confidence:.3f} = P(pose error < 5°)")
    for i, (K, src) in enumerate(((res.K1, res.K1_source), (res.K2, res.K2_source)), start=1):
        if K is not None:
            info.add_row(f"K{i} ({src})", f"fx {K[0, 0]:.2f}  fy {K[1, 1]:.2f}  "
                                          f"cx {K[0, 2]:.2f}  cy {K[1, 2]:.2f}")
    if errors:
        info.add_row("rotation error", f"{errors['rotation_error_deg']:.3f}°")
        info.add_row("translation error", f"{errors['translation_error_deg']:.3f}°")
    console.print(info)
    times = Table(title="time per stage", show_header=True)
    times.add_column("stage")
    times.add_column("seconds", justify="right")
    for k, v in res.timings.items():
        times.add_row(k, f"{v:.3f}")
    console.print(times)




@main.command("batch")
@click.argument("source", type=click.Path(path_type=Path))
@click.option("--out", "out_dir", required=True, type=click.Path(path_type=Path),
              help="Output folder (results, summary.csv/json); rerun with the same one to resume.")
@click.option("--pairs", "pairs_file", type=click.Path(path_type=Path), default=None,
              help="With a folder SOURCE: take the pairs from this file (names relative to SOURCE).")
@click.option("--root", type=click.Path(path_type=Path), default=None,
              help="With a pairs-file SOURCE: the folder its names are relative to "
                   "(default: the pairs file's folder).")
@click.option("--K", "k_file", type=click.Path(path_type=Path), default=None,
              help="One intrinsics file for every image (any format `pair --K` reads).")
@click.option("--cameras", type=click.Path(path_type=Path), default=None,
              help="Per-image intrinsics: 'name width height fx fy cx cy ...' lines, or a "
                   "COLMAP cameras.txt (with images.txt beside it when it has several cameras).")
@click.option("--pairing", default="sequential:1", show_default=True,
              help="For a folder: sequential:W (each image with the next W) or exhaustive.")
@method_option
@click.option("--threshold", default=1.0, show_default=True, type=float,
              help="Inlier threshold in pixels.")
@ransac_options
@network_options(backend="auto")
@click.option("--workers", default=1, show_default=True, type=int,
              help="Processes running pairs in parallel (each loads the model once).")
@click.option("--dask", "dask_address", default=None, metavar="ADDRESS",
              help="Run the images and pairs as tasks of this Dask scheduler (tcp://host:8786) "
                   "instead of local processes; workers must see SOURCE and OUT at the same "
                   "paths (docs/distributed.md).")
@click.option("--dask-scheduler-file", type=click.Path(path_type=Path), default=None,
              help="Like --dask, with the scheduler's address read from its scheduler file.")
@click.option("--cache-dir", type=click.Path(path_type=Path), default=None,
              help="Feature cache folder (default: OUT/features); may be shared between runs.")
@max_size_option
@precision_option
@click.option("--colmap", "colmap_db", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Also write the results as a COLMAP database (cameras, keypoints, matches, "
                   "two-view geometries) for COLMAP's own mapper.")
@click.option("--sfm-features", default=None, type=int,
              help="With --colmap: SIFT keypoints per image in the database, matched under each "
                   "pair's pose (as reconstruct; default 8000, 0 = the batch's own and inliers).")
@click.option("--min-confidence", default=None, type=float, metavar="P",
              help="List the pairs whose confidence (P[pose error < 5°]) is below P as "
                   "unreliable in the summary; their results are saved all the same.")
@click.option("--quiet", "-q", is_flag=True, help="No progress bar and no table.")
def batch(source: Path, out_dir: Path, pairs_file: Path | None, root: Path | None,
              dask_address: str | None, dask_scheduler_file: Path | None,
              k_file: Path | None, cameras: Path | None, pairing: str, method: str | None,
              threshold: float, prob: float, max_iters: int, weights: str, backend: str,
              onnx_file: Path | None, device: str, workers: int, cache_dir: Path | None,
              max_size: int, precision: str, quiet: bool, colmap_db: Path | None = None,
              sfm_features: int | None = None, min_confidence: float | None = None) -> None:
    """Relative poses of many pairs: a folder of images (paired by --pairing) or a pairs file.

    Resumable (a rerun skips finished pairs); a failed pair is recorded with its reason and the
    run goes on. Exit code 0 when every pair succeeded, 4 when some failed.
    """
    from rich.console import Console

    if sfm_features is not None and colmap_db is None:
        raise InputError("--sfm-features is for the database: give --colmap DB too")
    if sfm_features is not None and sfm_features < 0:
        raise InputError(f"--sfm-features must be >= 0, got {sfm_features}")
    if colmap_db is not None:
        check_output_file(colmap_db, make_parents=True)  # before the pairs run, not after them
    check_network_files(method, weights, backend, onnx_file, precision, device)
    settings = vsmatch.batch.BatchSettings(
        method=method or "", weights=weights, backend=backend, device=device,
        onnx=str(onnx_file) if onnx_file else None, threshold=threshold,
        prob=prob, max_iters=max_iters, max_size=max_size, precision=precision)
    try:
        report = vsmatch.batch.run_batch(
            source, out_dir, pairs_file=pairs_file, root=root, pairing=pairing,
            k_file=k_file, cameras=cameras, settings=settings, workers=workers,
            cache_dir=cache_dir, progress=not quiet, console=Console(stderr=True),
            dask=dask_address, dask_scheduler_file=dask_scheduler_file,
            min_confidence=min_confidence)
    except KeyboardInterrupt:
        raise interrupted(out_dir) from None
    if not quiet:
        out = Console()
        out.print(vsmatch.batch.render_summary(report))
        out.print(f"results in {out_dir / 'pairs'}, summary in {out_dir / 'summary.csv'}")
    if colmap_db is not None:
        db, _ = colmap.export_database(
            out_dir, colmap_db, sfm_features=colmap.SFM_FEATURES if sfm_features is None else sfm_features,
            min_confidence=min_confidence)
        if not quiet:
            low = (f", {db.num_low_confidence} below confidence {min_confidence:g} left without "
                   "a two-view geometry" if min_confidence is not None else "")
            Console().print(f"COLMAP database {db.path}: {db.num_images} images, {db.num_cameras} "
                            f"camera(s), {db.num_pairs} pairs ({db.num_verified} with "
                            f"{colmap.MIN_NUM_INLIERS}+ inliers{low})")
    if report.num_failed:
        raise PartialFailure(f"{report.num_failed} of {len(report.records)} pairs failed; "
                             f"reasons in {out_dir / 'summary.csv'}")




@main.command("reconstruct")
@click.argument("images", type=click.Path(path_type=Path))
@click.option("--out", "out_dir", required=True, type=click.Path(path_type=Path),
              help="Output folder: batch/, database.db, sparse/N/, summary.json; rerun to resume.")
@click.option("--K", "k_file", type=click.Path(path_type=Path), default=None,
              help="One intrinsics file for every image (any format `pair --K` reads).")
@click.option("--cameras", type=click.Path(path_type=Path), default=None,
              help="Per-image intrinsics (as `batch --cameras`), or a COLMAP sparse model folder.")
@click.option("--pairing", default=None,
              help="exhaustive or sequential:W (default: exhaustive up to 40 images, else "
                   "sequential:10).")
@method_option
@click.option("--threshold", default=1.0, show_default=True, type=float,
              help="Inlier threshold in pixels.")
@network_options(backend="auto")
@click.option("--mapper", type=click.Choice(["incremental", "global"]), default="incremental",
              show_default=True, help="pycolmap's incremental mapper, or its global one (GLOMAP).")
@click.option("--min-inliers", default=colmap.MIN_NUM_INLIERS, show_default=True, type=int,
              help="Pairs with fewer inlier matches stay out of the mapper's view graph (COLMAP's "
                   "min_num_matches, 15 in COLMAP): keeps out the confident but wrong poses of "
                   "pairs that see alike structure (docs/colmap.md).")
@click.option("--sfm-features", default=None, type=int,
              help="SIFT keypoints per image in the database, matched under each pair's pose "
                   "(guided matching; default 8000, 0 = the batch's own 2000 and inliers).")
@click.option("--min-confidence", default=None, type=float, metavar="P",
              help="Pairs whose confidence (P[pose error < 5°]) is below P get no two-view "
                   "geometry in the database (the mapper ignores them); the count is reported.")
@click.option("--workers", default=1, show_default=True, type=int,
              help="Processes running pairs in parallel; also the mapper's threads.")
@max_size_option
@precision_option
@click.option("--quiet", "-q", is_flag=True, help="No progress bar and no table.")
def reconstruct(images: Path, out_dir: Path, k_file: Path | None, cameras: Path | None,
                    pairing: str | None, method: str | None, threshold: float, weights: str,
                    backend: str, onnx_file: Path | None, device: str, mapper: str,
                    min_inliers: int, sfm_features: int | None, workers: int, max_size: int,
                    precision: str, quiet: bool, min_confidence: float | None = None) -> None:
    """A COLMAP sparse model of a folder of photos, with vsmatch's pairs as its matches.

    Runs `vsmatch batch` into OUT/batch (resumable), writes OUT/database.db (COLMAP's
    format), runs pycolmap's mapper into OUT/sparse/N/ and writes OUT/summary.json.
    """
    from rich.console import Console

    check_network_files(method, weights, backend, onnx_file, precision, device)
    check_output_folder(out_dir)
    settings = vsmatch.batch.BatchSettings(
        method=method or "", weights=weights, backend=backend, device=device,
        onnx=str(onnx_file) if onnx_file else None, threshold=threshold,
        max_size=max_size, precision=precision)
    try:
        rep = colmap.reconstruct(images, out_dir, k_file=k_file, cameras=cameras, pairing=pairing,
                                 settings=settings, workers=workers, mapper=mapper,
                                 min_inliers=min_inliers,
                                 sfm_features=colmap.SFM_FEATURES if sfm_features is None else sfm_features,
                                 min_confidence=min_confidence, progress=not quiet,
                                 console=Console(stderr=True))
    except KeyboardInterrupt:
        raise interrupted(out_dir) from None
    if not quiet:
        out = Console()
        out.print(colmap.render_report(rep))
        out.print(f"model in {out_dir / 'sparse' / '0'}, database {out_dir / 'database.db'}, "
                  f"summary {out_dir / 'summary.json'}")
