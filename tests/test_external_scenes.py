"""training/external_scenes.py: the ground truth of the two scenes from outside ../shared,
checked on rendered chessboard views of a known rig and on known camera poses."""
from __future__ import annotations

import importlib.util
import json

import cv2
import numpy as np
import pytest
from conftest import REPO_ROOT

from vsmatch.pairs import read_pairs
from vsmatch.geometry import rotation_error_deg

spec = importlib.util.spec_from_file_location("external_scenes", REPO_ROOT / "training" / "external_scenes.py")
ext = importlib.util.module_from_spec(spec)
spec.loader.exec_module(ext)

K = np.array([[540.0, 0, 322], [0, 540, 238], [0, 0, 1]])
RIG = np.eye(4)
RIG[:3, :3] = cv2.Rodrigues(np.array([0.01, -0.02, 0.005]))[0]
RIG[:3, 3] = [-0.08, 0.002, 0.001]
PX = 40  # texture pixels per board square


def _board_views(n: int, seed: int = 0) -> list[np.ndarray]:
    """n board-to-left-camera poses (4x4), the board 0.45-0.7 m away, tilted up to 25 degrees."""
    rng = np.random.default_rng(seed)
    views = []
    for _ in range(n):
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(np.radians(rng.uniform(-25, 25, 3)))[0]
        T[:3, 3] = [-0.1 + rng.uniform(-0.03, 0.03), -0.06 + rng.uniform(-0.02, 0.02), rng.uniform(0.45, 0.7)]
        views.append(T)
    return views


def _render(board_to_cam: np.ndarray) -> np.ndarray:
    """A 640x480 grey view of OpenCV's 9x6 chessboard (10x7 squares, white margin)."""
    tex = np.full((9 * PX, 12 * PX), 255, np.uint8)
    for r in range(7):
        for c in range(10):
            if (r + c) % 2 == 0:
                tex[(r + 1) * PX:(r + 2) * PX, (c + 1) * PX:(c + 2) * PX] = 0
    # Texture pixel -> board metres: the first inner corner is the edge between texture pixels
    # 2 PX - 1 and 2 PX, at 2 PX - 0.5 (pixel centres at integers).
    o = -(2 * PX - 0.5) * ext.SQUARE_M / PX
    S = np.array([[ext.SQUARE_M / PX, 0, o], [0, ext.SQUARE_M / PX, o], [0, 0, 1]])
    H = K @ board_to_cam[:3, [0, 1, 3]] @ S
    return cv2.warpPerspective(tex, H, (640, 480), flags=cv2.INTER_AREA, borderValue=160)


def test_stereo_rig_recovers_a_known_rig_from_rendered_board_views(tmp_path):
    src = tmp_path / ext.OPENCV_DATA
    src.mkdir(parents=True)
    for i, T in zip(ext.STEREO_IDS[:8], _board_views(8)):
        cv2.imwrite(str(src / f"left{i}.jpg"), _render(T), [cv2.IMWRITE_JPEG_QUALITY, 98])
        cv2.imwrite(str(src / f"right{i}.jpg"), _render(RIG @ T), [cv2.IMWRITE_JPEG_QUALITY, 98])
    # A pair whose right view misses the board is left out, not guessed.
    cv2.imwrite(str(src / f"left{ext.STEREO_IDS[8]}.jpg"), _render(_board_views(1, 1)[0]))
    cv2.imwrite(str(src / f"right{ext.STEREO_IDS[8]}.jpg"), np.full((480, 640), 128, np.uint8))
    out = tmp_path / "out" / "opencv_stereo"
    # Missing later views fail with one line naming the file.
    with pytest.raises(SystemExit, match=f"left{ext.STEREO_IDS[9]}.jpg"):
        ext.build_opencv_stereo(src, out)
    for i in ext.STEREO_IDS[9:]:
        for side in ("left", "right"):
            cv2.imwrite(str(src / f"{side}{i}.jpg"), np.full((480, 640), 128, np.uint8))
    msg = ext.build_opencv_stereo(src, out)
    pairs = read_pairs(out / "pairs_gt.txt")
    assert msg.startswith("opencv_stereo: 8 pairs") and len(pairs) == 8
    assert [p.name0 for p in pairs] == [f"left{i}.png" for i in ext.STEREO_IDS[:8]]
    T = pairs[0].T_0to1
    angle = rotation_error_deg(T[:3, :3], RIG[:3, :3])
    # The rig turns by 1.3 degrees: its inverse or transpose would be off by 2.6.  What is left
    # is the calibration's own uncertainty (measured: 0.05 degrees from these 8 views).
    assert angle < 0.5 and np.abs(T[:3, 3] - RIG[:3, 3]).max() < 2e-3, (angle, T[:3, 3])
    assert np.abs(pairs[0].K0 - K).max() < 2.0 and np.abs(pairs[0].K1 - K).max() < 2.0
    assert cv2.imread(str(out / "right01.png"), cv2.IMREAD_GRAYSCALE).shape == (480, 640)


def test_castle_pairs_map_camera_0_points_into_camera_1(tmp_path):
    rng = np.random.default_rng(3)
    src = tmp_path / ext.VISP_CASTLE
    for d in ("Images", "CameraPose", "Config"):
        (src / d).mkdir(parents=True)
    (src / "Config" / "chateau.xml").write_text(
        "<conf><camera><px>700</px><py>710</py><u0>320</u0><v0>240</v0></camera></conf>")
    poses = []
    for k in range(1, 13):
        cMo = np.eye(4)
        cMo[:3, :3] = cv2.Rodrigues(rng.normal(0, 0.3, 3))[0]
        cMo[:3, 3] = rng.normal(0, 0.2, 3) + [0, 0, 0.6]
        poses.append(cMo)
        np.savetxt(src / "CameraPose" / f"Camera_{k:03d}.txt", cMo)
        cv2.imwrite(str(src / "Images" / f"Image_{k:04d}.pgm"), np.full((48, 64), k, np.uint8))
    assert ext.build_visp_castle(src, tmp_path / "castle") == "visp_castle: 9 pairs of 12 frames"
    pairs = read_pairs(tmp_path / "castle" / "pairs_gt.txt")
    assert [(p.name0, p.name1) for p in pairs[:2]] == [("Image_0001.png", "Image_0006.png"),
                                                       ("Image_0002.png", "Image_0007.png")]
    assert (pairs[-1].name0, pairs[-1].name1) == ("Image_0002.png", "Image_0012.png")
    assert np.allclose(pairs[0].K0, [[700, 0, 320], [0, 710, 240], [0, 0, 1]])
    world = np.array([0.1, -0.2, 0.3, 1.0])
    for p, (i, j) in zip(pairs, [(i, i + 5) for i in range(7)] + [(i, i + 10) for i in range(2)]):
        assert np.allclose(p.T_0to1 @ (poses[i] @ world), poses[j] @ world, atol=1e-9)


def test_summarize_shows_and_pairs_a_report_of_any_other_scene(tmp_path, capsys):
    """training/summarize.py: an external scene's report (any name) gets its own column and
    its own paired line, outside the held-out mean."""
    spec = importlib.util.spec_from_file_location("summarize", REPO_ROOT / "training" / "summarize.py")
    summ = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(summ)
    errs = {"a": [1.0, 2.0, 9.0, 3.0], "b": [0.5, 1.0, 4.0, 8.0]}
    pairs = [{"name0": f"{i}0", "name1": f"{i}1", "failure": None,
              "methods": {m: {"err_R": e[i], "err_t": 0.0, "failure": None} for m, e in errs.items()}}
             for i in range(4)]
    methods = {m: {"auc5": 0.1, "auc10": 0.2, "auc20": 0.3, "time_per_pair": 0.1} for m in errs}
    (tmp_path / "opencv_stereo.json").write_text(json.dumps(
        {"version": 1, "num_pairs": 4, "methods": methods, "pairs": pairs}))
    assert summ.main([str(tmp_path), "--paired", "a,b"]) == 0
    out = capsys.readouterr().out
    assert "opencv_stereo (4)" in out and "10.0 / 20.0 / 30.0  —" in out
    got = json.loads((tmp_path / "summary.json").read_text())["paired"]
    assert list(got) == ["opencv_stereo"] and (got["opencv_stereo"]["wins"], got["opencv_stereo"]["losses"]) == (3, 1)
