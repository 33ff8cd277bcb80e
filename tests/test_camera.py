"""Intrinsics files and point normalisation."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from vsmatch.camera import Camera, as_camera, load_camera, load_cameras, make_K, normalize_points
from vsmatch.errors import IntrinsicsError

K = make_K(800.0, 810.0, 320.5, 240.25)


def write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_matrix_file(tmp_path: Path) -> None:
    p = write(tmp_path, "K.txt", "# camera\n800 0 320.5\n0 810 240.25\n0 0 1\n")
    c0, c1 = load_cameras(p)
    assert np.array_equal(c0.K, K) and c1 is c0 and c0.dist is None


def test_matrix_file_with_commas_and_distortion(tmp_path: Path) -> None:
    p = write(tmp_path, "K.txt", "800, 0, 320.5\n0, 810, 240.25\n0, 0, 1\n-0.1 0.01 0.001 0.002 0.0005\n")
    c = load_camera(p)
    assert np.array_equal(c.K, K)
    assert np.allclose(c.dist, [-0.1, 0.01, 0.001, 0.002, 0.0005])


def test_single_line_forms(tmp_path: Path) -> None:
    c = load_camera(write(tmp_path, "a.txt", "800 810 320.5 240.25\n"))
    assert np.array_equal(c.K, K) and c.dist is None
    c = load_camera(write(tmp_path, "b.txt", "800 810 320.5 240.25 0.1 -0.05 0 0\n"))
    assert np.allclose(c.dist, [0.1, -0.05, 0, 0])
    c = load_camera(write(tmp_path, "c.txt", "800 0 320.5 0 810 240.25 0 0 1\n"))
    assert np.array_equal(c.K, K)
    # all-zero coefficients mean no distortion (fast path)
    assert load_camera(write(tmp_path, "d.txt", "800 810 320.5 240.25 0 0 0 0\n")).dist is None


COLMAP = """# Camera list with one line of data per camera:
#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]
1 PINHOLE 640 480 800 810 321 240.75
2 SIMPLE_PINHOLE 1024 768 900 512.5 384.5
3 SIMPLE_RADIAL 1024 768 900 512.5 384.5 -0.02
4 RADIAL 1024 768 900 512.5 384.5 -0.02 0.003
5 OPENCV 1024 768 900 905 512.5 384.5 -0.02 0.003 0.0001 -0.0002
"""


def test_colmap_models_and_half_pixel_shift(tmp_path: Path) -> None:
    p = write(tmp_path, "cameras.txt", COLMAP)
    c = load_camera(f"{p}#1")
    assert np.allclose(c.K, make_K(800, 810, 320.5, 240.25))  # 0.5 px origin removed
    assert (c.width, c.height) == (640, 480)
    c2 = load_camera(f"{p}#2")
    assert np.allclose(c2.K, make_K(900, 900, 512.0, 384.0)) and c2.dist is None
    assert np.allclose(load_camera(f"{p}#3").dist, [-0.02, 0, 0, 0])
    assert np.allclose(load_camera(f"{p}#4").dist, [-0.02, 0.003, 0, 0])
    c5 = load_camera(f"{p}#5")
    assert np.allclose(c5.K, make_K(900, 905, 512.0, 384.0))
    assert np.allclose(c5.dist, [-0.02, 0.003, 0.0001, -0.0002])
    with pytest.raises(IntrinsicsError, match="5 cameras"):
        load_cameras(p)
    with pytest.raises(IntrinsicsError, match="no camera with id 9"):
        load_camera(f"{p}#9")


def test_colmap_one_and_two_cameras(tmp_path: Path) -> None:
    one = write(tmp_path, "one.txt", "1 PINHOLE 640 480 800 810 321 240.75\n")
    a, b = load_cameras(one)
    assert a is b
    two = write(tmp_path, "two.txt", "1 PINHOLE 640 480 800 810 321 240.75\n"
                                     "2 SIMPLE_PINHOLE 640 480 700 320.5 240.5\n")
    a, b = load_cameras(two)
    assert a.fx == 800 and b.fx == 700 and b.K[0, 2] == 320.0


def test_one_file_each(tmp_path: Path) -> None:
    a = write(tmp_path, "a.txt", "800 810 320.5 240.25\n")
    b = write(tmp_path, "b.txt", "700 700 300 200\n")
    c0, c1 = load_cameras(a, b)
    assert c0.fx == 800 and c1.fx == 700


@pytest.mark.parametrize("text, match", [
    ("0 810 320 240\n", "focal length must be positive"),
    ("800 -5 320 240\n", "focal length must be positive"),
    ("800 0 320\n0 810 240\n0 0 2\n", "must have the form"),
    ("hello world\n", "cannot parse"),
    ("800 810\n", "expected a 3x3"),
    ("", "empty"),
    ("800 810 320 240 0.1 0.2 0.3\n", "4, 5, 8, 12 or 14"),
    ("800 810 320 nan\n", "non-finite"),
    ("1 PINHOLE 640 480 0 810 320 240\n", "focal length must be positive"),
    ("1 PINHOLE 640 480 800 810 320\n", "needs 4 parameters"),
    ("1 OPENCV_FISHEYE 640 480 800 810 320 240 0 0 0 0\n", "unsupported COLMAP camera model"),
])
def test_bad_files(tmp_path: Path, text: str, match: str) -> None:
    with pytest.raises(IntrinsicsError, match=match):
        load_cameras(write(tmp_path, "K.txt", text))


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(IntrinsicsError, match="not found"):
        load_cameras(tmp_path / "nope.txt")


def test_normalize_without_distortion() -> None:
    cam = Camera(K)
    pts = np.array([[320.5, 240.25], [1120.5, 1050.25], [0.0, 0.0]])
    xn = normalize_points(pts, cam)
    assert np.allclose(xn[0], [0, 0]) and np.allclose(xn[1], [1, 1])
    h = np.c_[pts, np.ones(3)] @ np.linalg.inv(K).T
    assert np.allclose(xn, h[:, :2])


def test_normalize_inverts_projection_with_distortion() -> None:
    dist = np.array([-0.25, 0.08, 0.001, -0.0015, -0.01])
    cam = Camera(K, dist)
    rng = np.random.default_rng(0)
    xn = rng.uniform(-0.45, 0.45, (200, 2))
    px, _ = cv2.projectPoints(np.c_[xn, np.ones(200)], np.zeros(3), np.zeros(3), K, dist)
    back = normalize_points(px.reshape(-1, 2), cam)
    assert np.abs(back - xn).max() * 800 < 1e-3  # < 0.001 px


def test_as_camera_accepts_arrays_cameras_and_paths(tmp_path: Path) -> None:
    assert np.array_equal(as_camera(K).K, K)
    c = Camera(K)
    assert as_camera(c) is c
    p = write(tmp_path, "K.txt", "800 810 320.5 240.25\n")
    assert np.array_equal(as_camera(p).K, K)
    with pytest.raises(IntrinsicsError):
        as_camera(np.eye(2))
