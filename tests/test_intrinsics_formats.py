"""Intrinsics file formats recognised by content: KITTI, 3x4 projections, OpenCV FileStorage
(YAML/XML/JSON), ROS camera_info, and the one-line error naming every format tried."""
from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from vsmatch.camera import FORMATS_TRIED, load_camera, load_camera_table, load_cameras
from vsmatch.errors import IntrinsicsError

K = np.array([[800.0, 0.0, 320.5], [0.0, 810.0, 240.25], [0.0, 0.0, 1.0]])
DIST = np.array([-0.1, 0.01, 0.001, 0.002, 0.0005])
KITTI_P0 = ("7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 0.000000000000e+00 "
            "0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 "
            "0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00")
KITTI_P2 = ("7.070912000000e+02 0.000000000000e+00 6.018873000000e+02 4.688783000000e+01 "
            "0.000000000000e+00 7.070912000000e+02 1.831104000000e+02 1.178601000000e-01 "
            "0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 6.203223000000e-03")
K_KITTI0 = np.array([[718.856, 0, 607.1928], [0, 718.856, 185.2157], [0, 0, 1]])


def write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def write_filestorage(path: Path, flags: int = 0, names=("camera_matrix", "distortion_coefficients")) -> Path:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE | flags)
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.write(names[0], K)
    fs.write(names[1], DIST.reshape(-1, 1))
    fs.release()
    return path


def test_kitti_named_projections_p0_by_default_and_selection(tmp_path: Path) -> None:
    p = write(tmp_path, "calib.txt", f"P0: {KITTI_P0}\nP1: {KITTI_P0}\nP2: {KITTI_P2}\n"
                                     "Tr: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    assert np.allclose(load_camera(p).K, K_KITTI0)
    c0, c1 = load_cameras(p)  # one projection serves both images
    assert np.array_equal(c0.K, c1.K)
    assert np.allclose(load_camera(f"{p}#P2").K,
                       [[707.0912, 0, 601.8873], [0, 707.0912, 183.1104], [0, 0, 1]])
    with pytest.raises(IntrinsicsError, match="no camera with id Tr"):
        load_camera(f"{p}#Tr")  # a pose, never a camera
    assert np.allclose(load_camera_table(p).get("000000.png").K, K_KITTI0)


def test_real_kitti_calib_of_shared_data(shared_data: Path) -> None:
    calib = shared_data / "kitti" / "seq01_frames000-050" / "calib.txt"
    assert np.allclose(load_camera(calib).K, K_KITTI0)
    assert np.allclose(load_camera(f"{calib}#P1").K, K_KITTI0)


@pytest.mark.parametrize("text", [
    "800 0 320.5 0\n0 810 240.25 0\n0 0 1 0\n",
    "800 0 320.5 0 0 810 240.25 0 0 0 1 0\n",
    # a camera that is rotated and translated: K is still recovered (RQ decomposition)
    None,
])
def test_projection_matrix_text(tmp_path: Path, text: str | None) -> None:
    if text is None:
        R = cv2.Rodrigues(np.array([0.1, -0.2, 0.3]))[0]
        P = K @ np.c_[R, [0.5, -1.0, 2.0]]
        text = "\n".join(" ".join(f"{v:.12g}" for v in row) for row in P) + "\n"
    assert np.allclose(load_camera(write(tmp_path, "P.txt", text)).K, K, atol=1e-6)


@pytest.mark.parametrize("ext, flags", [(".yml", 0), (".xml", 0),
                                        (".json", cv2.FILE_STORAGE_FORMAT_JSON)])
def test_opencv_filestorage(tmp_path: Path, ext: str, flags: int) -> None:
    cam = load_camera(write_filestorage(tmp_path / f"calib{ext}", flags))
    assert np.array_equal(cam.K, K) and np.allclose(cam.dist, DIST)
    assert (cam.width, cam.height) == (640, 480)


def test_opencv_names_and_stereo_file(tmp_path: Path) -> None:
    cam = load_camera(write_filestorage(tmp_path / "a.yml", names=("cameraMatrix", "distCoeffs")))
    assert np.array_equal(cam.K, K)
    fs = cv2.FileStorage(str(tmp_path / "intrinsics.yml"), cv2.FILE_STORAGE_WRITE)
    fs.write("M1", K)
    fs.write("D1", DIST.reshape(1, -1))
    fs.write("M2", K * [[0.5], [0.5], [1]])
    fs.write("D2", np.zeros((1, 5)))
    fs.release()
    c0, c1 = load_cameras(tmp_path / "intrinsics.yml")
    assert np.array_equal(c0.K, K) and c1.fx == 400.0 and c1.dist is None


ROS_CALIB = """image_width: 640
image_height: 480
camera_name: narrow_stereo
camera_matrix:
  rows: 3
  cols: 3
  data: [800, 0, 320.5, 0, 810, 240.25, 0, 0, 1]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.1, 0.01, 0.001, 0.002, 0.0005]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
projection_matrix:
  rows: 3
  cols: 4
  data: [800, 0, 320.5, 0, 0, 810, 240.25, 0, 0, 0, 1, 0]
"""
ROS_MSG = """header:
  seq: 0
  frame_id: camera
height: 480
width: 640
distortion_model: "plumb_bob"
D: [-0.1, 0.01, 0.001, 0.002, 0.0005]
K: [800.0, 0.0, 320.5, 0.0, 810.0, 240.25, 0.0, 0.0, 1.0]
R: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
P: [800.0, 0.0, 320.5, 0.0, 0.0, 810.0, 240.25, 0.0, 0.0, 0.0, 1.0, 0.0]
"""


@pytest.mark.parametrize("text", [ROS_CALIB, ROS_MSG])
def test_ros_camera_info(tmp_path: Path, text: str) -> None:
    cam = load_camera(write(tmp_path, "camera_info.yaml", text))
    assert np.array_equal(cam.K, K) and np.allclose(cam.dist, DIST)
    assert (cam.width, cam.height) == (640, 480)


def test_ros_unsupported_model_and_uncalibrated(tmp_path: Path) -> None:
    with pytest.raises(IntrinsicsError, match="distortion model 'equidistant' is not supported"):
        load_camera(write(tmp_path, "a.yaml", ROS_MSG.replace('"plumb_bob"', "equidistant")))
    zero = ROS_MSG.replace("K: [800.0, 0.0, 320.5, 0.0, 810.0, 240.25, 0.0, 0.0, 1.0]", "K: [0, 0, 0, 0, 0, 0, 0, 0, 0]")
    with pytest.raises(IntrinsicsError, match="focal length must be positive"):
        load_camera(write(tmp_path, "b.yaml", zero))  # an uncalibrated camera_info


@pytest.mark.parametrize("text, match", [
    ("hello world\n", re.escape("tried: " + ", ".join(FORMATS_TRIED))),
    ("%YAML:1.0\n---\nfoo: 1\n", "without a camera matrix"),
    ("a: [1, 2\n", "bad YAML"),
    ('{"K": [1, 2, 3]}', "needs 9 numbers"),
    ('{"K": [[800, 0, 320], [0, 800, 240], [0, 0, 1]], "D": [1, "x"]}', "not a matrix of numbers"),
    ("K: [800, 0, 320, 0, .nan, 240, 0, 0, 1]\n", "non-finite"),
    ("P0: 1 0 0 0 0 1 0 0 0 0 0 0\n", "singular"),
    ("<?xml version='1.0'?><opencv_storage><K>1 2", "cannot parse intrinsics"),
])
def test_unparseable_files_say_what_was_tried(tmp_path: Path, text: str, match: str) -> None:
    with pytest.raises(IntrinsicsError, match=match) as info:
        load_camera(write(tmp_path, "bad.txt", text))
    assert "\n" not in str(info.value)


def test_a_far_principal_point_is_not_a_singular_projection(tmp_path: Path) -> None:
    """Found by the slow fuzz run: K = [[1, 0, 0], [0, 1, 1e4], [0, 0, 1]] as a KITTI P0 was
    called singular (|det| = 1 was held against the largest entry cubed)."""
    cam = load_camera(write(tmp_path, "calib.txt", "P0: 1 0 0 0 0 1 10000 0 0 0 1 0\n"))
    np.testing.assert_allclose(cam.K, [[1, 0, 0], [0, 1, 1e4], [0, 0, 1]])


def test_binary_and_huge_files(tmp_path: Path) -> None:
    (tmp_path / "bin").write_bytes(b"\x00\x01\x02" * 10)
    with pytest.raises(IntrinsicsError, match="binary"):
        load_camera(tmp_path / "bin")
    (tmp_path / "big").write_bytes(b"1 " * (3 << 20))
    with pytest.raises(IntrinsicsError, match="too large"):
        load_camera(tmp_path / "big")


def test_all_formats_give_the_same_pose_as_the_3x3_file(shared_data: Path, tmp_path: Path) -> None:
    """Done means: KITTI calib.txt, OpenCV YAML and ROS YAML give the pose of the 3x3 file."""
    from vsmatch.pipeline import TwoViewEstimator

    folder = shared_data / "kitti" / "seq01_frames000-050"
    imgs = sorted(folder.rglob("*.png"))[:2]
    k3 = write(tmp_path, "K.txt", "718.856 0 607.1928\n0 718.856 185.2157\n0 0 1\n")
    fs = cv2.FileStorage(str(tmp_path / "K.yml"), cv2.FILE_STORAGE_WRITE)
    fs.write("camera_matrix", K_KITTI0)
    fs.release()
    ros = write(tmp_path, "ros.yaml", "width: 1241\nheight: 376\ndistortion_model: plumb_bob\n"
                                      "D: []\nK: [718.856, 0, 607.1928, 0, 718.856, 185.2157, 0, 0, 1]\n")
    est = TwoViewEstimator(method="ratio+poselib")
    ref = est.estimate(imgs[0], imgs[1], k3)
    for k in (folder / "calib.txt", tmp_path / "K.yml", ros):
        res = est.estimate(imgs[0], imgs[1], k)
        assert res.K1_source == "file"
        assert np.array_equal(res.R, ref.R) and np.array_equal(res.t, ref.t), k


def test_cli_names_the_formats_tried(tmp_path: Path, shared_data: Path) -> None:
    from conftest import run_cli

    img = sorted((shared_data / "kitti").rglob("*.png"))[0]
    bad = write(tmp_path, "camera.yaml", "camera: {fx: 1}\n")
    r = run_cli("pair", img, img, "--K", bad)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "tried:" in lines[0] and "ROS camera_info YAML" in lines[0]
