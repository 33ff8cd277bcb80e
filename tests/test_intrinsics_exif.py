"""K from EXIF: FocalLengthIn35mmFilm, FocalLength + focal-plane resolution, orientation,
implausible values ignored with a warning, no EXIF -> None."""
from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from exif_writer import jpeg_with_exif
from vsmatch.features import load_image
from vsmatch.camera.exif import camera_from_exif, exif_intrinsics, guess_camera, prior_camera
from vsmatch.camera.selfcal import same_camera

FOCAL_MM, FP_XRES, FP_YRES, FP_UNIT = 0x920A, 0xA20E, 0xA20F, 0xA210
PIXEL_X = 0xA002


def jpeg(tmp_path: Path, name: str, w: int = 96, h: int = 64, **exif) -> Path:
    img = np.random.default_rng(0).integers(0, 255, (h, w, 3), np.uint8)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    p = tmp_path / name
    p.write_bytes(jpeg_with_exif(buf.tobytes(), **exif) if exif else buf.tobytes())
    return p


def test_focal_35mm_diagonal_definition(tmp_path: Path) -> None:
    p = jpeg(tmp_path, "a.jpg", 96, 64, focal_35mm=28, make="Maker", model="One")
    cam, warning, info = exif_intrinsics(p)
    assert warning is None and info.camera_id == "Maker One"
    f = 28 * math.hypot(96, 64) / math.hypot(36, 24)  # = 28 / 36 * 96 for 3:2
    assert cam.fx == pytest.approx(f) and cam.fy == pytest.approx(f)
    assert cam.fx == pytest.approx(28 / 36 * 96)
    assert (cam.K[0, 2], cam.K[1, 2]) == (47.5, 31.5) and (cam.width, cam.height) == (96, 64)


def test_focal_length_with_focal_plane_resolution(tmp_path: Path) -> None:
    # 4 mm lens, 20 px/mm across, 15 px/mm down (non-square pixels): fx = 80, fy = 60 px.
    p = jpeg(tmp_path, "b.jpg", extra={FOCAL_MM: 4.0, FP_XRES: 20.0, FP_YRES: 15.0, FP_UNIT: 4})
    cam = camera_from_exif(p)
    assert (cam.fx, cam.fy) == pytest.approx((80.0, 60.0))
    # inch units (2, the EXIF default): 508 px/inch = 20 px/mm
    p = jpeg(tmp_path, "c.jpg", extra={FOCAL_MM: 4.0, FP_XRES: 508.0, FP_UNIT: 2})
    assert camera_from_exif(p).fx == pytest.approx(80.0)
    # a copy resized from a 192-px-wide original keeps the tags: scaled by PixelXDimension
    p = jpeg(tmp_path, "d.jpg", extra={FOCAL_MM: 4.0, FP_XRES: 40.0, FP_UNIT: 4, PIXEL_X: 192})
    assert camera_from_exif(p).fx == pytest.approx(80.0)


def test_35mm_tag_wins_over_focal_plane(tmp_path: Path) -> None:
    p = jpeg(tmp_path, "e.jpg", focal_35mm=36, extra={FOCAL_MM: 4.0, FP_XRES: 20.0, FP_UNIT: 4})
    assert camera_from_exif(p).fx == pytest.approx(96.0)


def test_orientation_swaps_fx_fy_like_the_pixels(tmp_path: Path) -> None:
    p = jpeg(tmp_path, "o6.jpg", 96, 64, orientation=6,
             extra={FOCAL_MM: 4.0, FP_XRES: 20.0, FP_YRES: 15.0, FP_UNIT: 4})
    h, w = load_image(p).shape[:2]
    assert (w, h) == (64, 96)  # cv2.imread turned the pixels
    cam = camera_from_exif(p, (w, h))
    assert (cam.fx, cam.fy) == pytest.approx((60.0, 80.0))
    assert (cam.K[0, 2], cam.K[1, 2], cam.width, cam.height) == (31.5, 47.5, 64, 96)
    assert camera_from_exif(p).width == 64  # default size: orientation applied


def test_implausible_exif_is_ignored_with_a_warning(tmp_path: Path) -> None:
    p = jpeg(tmp_path, "f.jpg", focal_35mm=5000)
    cam, warning, _ = exif_intrinsics(p)
    assert cam is None and "implausible" in warning
    g = guess_camera(p, (96, 64))
    assert g.source == "prior" and g.warning and g.camera.fx == pytest.approx(1.2 * 96)
    p = jpeg(tmp_path, "g.jpg", extra={FOCAL_MM: 4.0, FP_XRES: 20.0, FP_UNIT: 4})
    cam, warning, _ = exif_intrinsics(p, (50, 50))  # EXIF of another image size
    assert cam is None and "ignored" in warning


def test_no_exif(tmp_path: Path, shared_data: Path) -> None:
    assert camera_from_exif(jpeg(tmp_path, "h.jpg")) is None
    png = sorted((shared_data / "kitti").rglob("*.png"))[0]
    assert camera_from_exif(png) is None
    g = guess_camera(png, (1241, 376))
    assert g.source == "prior" and g.camera_id is None and g.warning is None


def test_prior_and_same_camera(tmp_path: Path) -> None:
    cam = prior_camera((1536, 1024))
    assert cam.fx == pytest.approx(1843.2) and cam.K[0, 2] == 767.5 and cam.K[1, 2] == 511.5
    a = guess_camera(jpeg(tmp_path, "i.jpg", make="A", model="1"), (96, 64))
    b = guess_camera(jpeg(tmp_path, "j.jpg", make="A", model="1"), (96, 64))
    c = guess_camera(jpeg(tmp_path, "k.jpg", make="B", model="2"), (96, 64))
    assert a.source == "prior" and same_camera(a, b) and not same_camera(a, c)
    d = guess_camera(jpeg(tmp_path, "l.jpg", 64, 64), (64, 64))
    assert not same_camera(guess_camera(jpeg(tmp_path, "m.jpg"), (96, 64)), d)
