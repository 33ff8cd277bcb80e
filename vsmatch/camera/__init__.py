"""Cameras: the type and the normalisation of pixels (``types``), intrinsics files in every
supported format (``formats``) and per image name (``tables``), intrinsics from EXIF or a prior
(``exif``), and the focal length from a pair (``selfcal``).

The names below are the package's interface; ``exif`` and ``selfcal`` are imported by name
(``from vsmatch.camera.exif import guess_camera``).
"""
from vsmatch.camera.formats import FORMATS_TRIED, MAX_INTRINSICS_BYTES, CameraLike, as_camera, load_camera, load_cameras
from vsmatch.camera.tables import CameraTable, load_camera_table
from vsmatch.camera.types import Camera, denormalize_points, make_K, normalize_points

__all__ = ["Camera", "CameraLike", "CameraTable", "FORMATS_TRIED", "MAX_INTRINSICS_BYTES", "as_camera",
           "denormalize_points", "load_camera", "load_camera_table", "load_cameras", "make_K",
           "normalize_points"]
