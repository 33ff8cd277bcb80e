"""vsmatch as a front end for COLMAP: batch results -> database -> pycolmap mapper -> sparse model.

Modules, each usable alone:

* ``batch_output`` (``read_batch_output``): a finished batch output folder as images and pairs;
* ``matching`` (``densify``): guided matching, many more keypoints under each pair's pose;
* ``database`` (``export_database``): a finished ``vsmatch batch`` output folder (its
  ``summary.json`` and ``pairs/*_matches.npz``) becomes a COLMAP database written with
  pycolmap's ``Database`` API: one camera per distinct intrinsics (PINHOLE, OPENCV or
  FULL_OPENCV), one trivial rig and frame per image, the per-image SIFT keypoints, the raw
  NN matches of every pair, and its two-view geometry (vsmatch's inlier matches, E and the
  relative pose as ``cam2_from_cam1``; config CALIBRATED, or F / UNCALIBRATED when the
  intrinsics are only estimates). Batch describes every image once, so the keypoints of an
  image are the same arrays in every pair it is in; the export checks that and refuses
  otherwise (the keypoint indices of the matches would not agree across pairs).
* ``mapping`` (``run_mapper``): pycolmap's incremental mapper (or the global one) on that
  database into ``sparse/N/`` (COLMAP's binary model).
* ``model`` (``read_model``, ``read_poses``, ``camera_table_from_model``): a sparse
  model as per-image cameras and world-to-camera poses (ground truth, or ``--cameras``);
* ``report`` (``reconstruct``): batch, export and mapping chained for ``vsmatch reconstruct``.

Pixel conventions: vsmatch (OpenCV) puts the centre of the top-left pixel at (0, 0), COLMAP
at (0.5, 0.5); keypoints and principal points gain 0.5 on the way into COLMAP and lose it on
the way out (as ``camera.formats`` does for COLMAP's cameras.txt). Poses: COLMAP's
``cam_from_world`` is x_cam = R X + t, vsmatch's relative pose x_cam1 = R x_cam0 + t, so
vsmatch's (R, t) of a pair is COLMAP's ``cam2_from_cam1`` as it is.

Everything written is written atomically: the database to a temporary file in its folder
and renamed, the sparse models to a temporary folder and renamed; leftovers of a killed run
are removed by the next one.
"""
from vsmatch.colmap.batch_output import SUMMARY_VERSION, BatchExport, ExportImage, ExportPair, read_batch_output
from vsmatch.colmap.database import DatabaseStats, colmap_camera, export_database, write_database
from vsmatch.colmap.mapping import MAPPERS, ModelStats, run_mapper
from vsmatch.colmap.matching import MIN_NUM_INLIERS, SFM_FEATURES, densify, guided_inliers
from vsmatch.colmap.model import (ModelView, camera_table_from_model, pose_cycle_error_deg, poses_from_pairs,
                                  read_model, read_poses, relative_pose_errors)
from vsmatch.colmap.report import ReconstructReport, reconstruct, render_report

__all__ = [
    "BatchExport", "DatabaseStats", "ExportImage", "ExportPair", "MAPPERS", "MIN_NUM_INLIERS", "ModelStats",
    "ModelView", "ReconstructReport", "SFM_FEATURES", "SUMMARY_VERSION", "camera_table_from_model",
    "colmap_camera", "densify", "export_database", "guided_inliers", "pose_cycle_error_deg", "poses_from_pairs",
    "read_batch_output", "read_model", "read_poses", "reconstruct", "relative_pose_errors", "render_report",
    "run_mapper", "write_database",
]
