"""vsmatch as a COLMAP front end: reconstruct end to end on real castle-P19 images, the
database contents, batch --colmap, reading models back, bad input, a killed run resuming.

The default run builds one small model (5 castle-P19 images and one broken file, method
ratio+magsac, the run killed once during its pairs and resumed); the full 19-image check with
the default method is ``slow``.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from conftest import REPO_ROOT, run_cli
from vsmatch import colmap
from vsmatch.camera import Camera, load_camera_table
from vsmatch.errors import EstimationError, IntrinsicsError

CASTLE = "strecha/castle-P19/images"
CASTLE_K = "1379.74 1382.08 760.095 503.155\n"
FAST = "ratio+magsac"


def castle_gt(shared: Path) -> dict:
    return colmap.poses_from_pairs(shared / "strecha" / "pairs_gt.txt", "castle-P19/images/")


def link_images(shared: Path, dest: Path, names: list[str]) -> Path:
    dest.mkdir(parents=True, exist_ok=True)
    for n in names:
        (dest / n).symlink_to(shared / CASTLE / n)
    return dest


def start_cli(*args: object) -> subprocess.Popen:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.Popen([sys.executable, "-m", "vsmatch.cli", *map(str, args)],
                            cwd=str(REPO_ROOT), env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)


@pytest.fixture(scope="module")
def small_model(shared_data, tmp_path_factory):
    """5 castle images + one file that is no image; the first run is SIGKILLed as soon as
    its first pair result exists, the second resumes and finishes."""
    root = tmp_path_factory.mktemp("colmap")
    images = link_images(shared_data, root / "images", [f"{i:04d}.jpg" for i in range(5)])
    (images / "broken.jpg").write_bytes(b"this is not a JPEG")
    k_file = root / "K.txt"
    k_file.write_text(CASTLE_K)
    out = root / "rec"
    args = ("reconstruct", images, "--out", out, "--K", k_file, "--method", FAST, "-q")
    proc = start_cli(*args)
    killed = False
    try:
        t_end = time.monotonic() + 300
        while time.monotonic() < t_end and proc.poll() is None:
            if any((out / "batch" / "pairs").glob("*_matches.npz")):
                os.killpg(proc.pid, signal.SIGKILL)
                killed = True
                break
            time.sleep(0.005)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)
    after_kill = sorted(p.name for p in out.iterdir()) if out.is_dir() else []
    rerun = run_cli(*args)
    return {"root": root, "images": images, "out": out, "K": k_file, "killed": killed,
            "after_kill": after_kill, "rerun": rerun}


def test_reconstruct_registers_all_and_matches_ground_truth(small_model, shared_data):
    r = small_model["rerun"]
    assert r.returncode == 0, r.stderr
    out = small_model["out"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["num_images"] == 6 and summary["num_registered"] == 5
    assert list(summary["left_out"]) == ["broken.jpg"]
    assert "broken.jpg" in summary["left_out"] and summary["left_out"]["broken.jpg"]
    m = summary["models"][0]
    assert m["num_registered"] == 5 and m["num_points3D"] > 200
    assert m["mean_track_length"] > 2 and 0 < m["mean_reprojection_error_px"] < 1.0
    assert set(summary["timings_s"]) == {"batch", "guided matching", "database", "mapping", "total"}
    assert summary["settings"]["sfm_features"] == colmap.SFM_FEATURES
    assert summary["database"]["calibrated"] is True and summary["database"]["num_cameras"] == 1
    # COLMAP's binary model, readable by pycolmap, with the known intrinsics kept.
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert rec.num_reg_images() == 5
    est = colmap.read_model(out / "sparse" / "0")
    np.testing.assert_allclose(est["0000.jpg"].camera.K[:2, 2], [760.095, 503.155], atol=1e-9)
    errs = colmap.relative_pose_errors(est, castle_gt(shared_data))
    assert len(errs) == 10
    rot = [e["rot_err_deg"] for e in errs]
    assert np.median(rot) < 0.2 and max(rot) < 0.5, rot
    assert np.median([e["dir_err_deg"] for e in errs]) < 1.0


def test_killed_run_left_nothing_half_written_and_resumed(small_model):
    assert small_model["killed"], "the first run ended before it could be killed"
    # Killed during the pairs: no database and no model yet (each appears only when complete).
    assert "database.db" not in small_model["after_kill"] and "sparse" not in small_model["after_kill"]
    summary = json.loads((small_model["out"] / "summary.json").read_text())
    assert summary["pairs"]["resumed"] >= 1
    assert summary["pairs"]["total"] == 15 and summary["pairs"]["ok"] == 10
    leftovers = [p.name for p in small_model["out"].iterdir() if p.name.startswith(".")]
    assert leftovers == []


def test_database_holds_vsmatch_keypoints_matches_and_geometries(small_model):
    """The database of reconstruct: each image's 8000 keypoints (the guided-matching features)
    and, per pair, their NN matches, the guided inliers and vsmatch's pose of the pair."""
    from vsmatch.camera import normalize_points
    from vsmatch.features import FeatureCache
    from vsmatch.geometry import sampson_sq

    out = small_model["out"]
    batch = colmap.read_batch_output(out / "batch")
    assert sorted(batch.images) == [f"{i:04d}.jpg" for i in range(5)]
    export = colmap.densify(batch, small_model["images"], out / "batch" / "sfm_features")
    cache = FeatureCache(out / "batch" / "sfm_features", num_features=colmap.SFM_FEATURES)
    for name, im in export.images.items():
        assert 4000 < len(im.keypoints) <= colmap.SFM_FEATURES
        np.testing.assert_array_equal(im.keypoints, cache.get(small_model["images"] / name)
                                      .features.keypoints)
    by_name = {(p.name0, p.name1): p for p in batch.pairs}
    dense_pairs = guided = 0
    for p in export.pairs:
        b = by_name[(p.name0, p.name1)]
        np.testing.assert_array_equal(p.E, b.E)  # the pose is vsmatch's, unchanged
        if b.num_inliers < colmap.MIN_NUM_INLIERS:
            assert len(p.nn_matches) == 0
            continue
        dense_pairs += 1
        kp0 = export.images[p.name0].keypoints[p.nn_matches[p.inliers, 0]]
        kp1 = export.images[p.name1].keypoints[p.nn_matches[p.inliers, 1]]
        assert len(np.unique(p.nn_matches[p.inliers, 1])) == p.num_inliers  # one to one
        if p.num_inliers >= b.num_inliers:  # guided: more points for bundle adjustment
            guided += 1
            cam = export.images[p.name0].camera
            x0, x1 = normalize_points(kp0, cam), normalize_points(kp1, cam)
            assert np.sqrt(sampson_sq(p.E, x0, x1)).max() * cam.mean_focal < 1.0  # within 1 px
        else:  # the pair's own inliers, the same points in the dense keypoints' indices
            own = {(tuple(a), tuple(c)) for a, c in zip(
                batch.images[p.name0].keypoints[b.nn_matches[b.inliers, 0]].tolist(),
                batch.images[p.name1].keypoints[b.nn_matches[b.inliers, 1]].tolist())}
            assert {(tuple(a), tuple(c)) for a, c in zip(kp0.tolist(), kp1.tolist())} <= own
    assert dense_pairs >= 5 and guided >= 5
    db = pycolmap.Database.open(str(out / "database.db"))
    try:
        assert db.num_images() == 5 and db.num_cameras() == 1 and db.num_frames() == 5
        cam = db.read_all_cameras()[0]
        assert cam.model.name == "PINHOLE" and cam.has_prior_focal_length
        np.testing.assert_allclose(cam.params, [1379.74, 1382.08, 760.595, 503.655])
        ids = {im.name: im.image_id for im in db.read_all_images()}
        for name, im in export.images.items():
            kp = db.read_keypoints(ids[name])[:, :2]
            np.testing.assert_allclose(kp, im.keypoints + 0.5, atol=1e-4)  # COLMAP's +0.5
        for p in export.pairs:
            a, b = ids[p.name0], ids[p.name1]
            raw = db.read_matches(a, b)
            tvg = db.read_two_view_geometry(a, b)
            if a > b:  # COLMAP stores a pair in image-id order
                raw, p_nn = raw[:, ::-1], p.nn_matches
            else:
                p_nn = p.nn_matches
            np.testing.assert_array_equal(raw.astype(np.int64), p_nn)
            inl = tvg.inlier_matches.astype(np.int64)
            np.testing.assert_array_equal(inl if a < b else inl[:, ::-1], p_nn[p.inliers])
            assert tvg.config == pycolmap.TwoViewGeometryConfiguration.CALIBRATED
            R = tvg.cam2_from_cam1.rotation.matrix()
            np.testing.assert_allclose(R, p.R if a < b else p.R.T, atol=1e-9)
    finally:
        db.close()


def test_guided_matching_and_mapper_report_progress(small_model, tmp_path):
    """The stages without a bar of their own call progress(label, done, total): guided
    matching per image and per pair, the mapper per registered image, each ending complete."""
    out = small_model["out"]
    calls = []
    export = colmap.densify(colmap.read_batch_output(out / "batch"), small_model["images"],
                            out / "batch" / "sfm_features", progress=lambda *a: calls.append(a))
    n_img, n_pairs = len(export.images), len(export.pairs)
    sift = [c for c in calls if c[0] == f"SIFT-{colmap.SFM_FEATURES}"]
    guided = [c for c in calls if c[0] == "guided matching"]
    assert sift[0] == (sift[0][0], 0, n_img) and sift[-1] == (sift[0][0], n_img, n_img)
    assert guided[-1] == ("guided matching", n_pairs, n_pairs)
    assert [c[1] for c in guided] == sorted(c[1] for c in guided)
    db = colmap.write_database(export, tmp_path / "db.db")
    mapping = []
    models = colmap.run_mapper(db.path, small_model["images"], tmp_path / "sparse",
                               progress=lambda *a: mapping.append(a), num_images=n_img)
    assert mapping[0] == ("mapping", 0, n_img)
    assert mapping[-1] == ("mapping", len(models[0].registered), n_img) == ("mapping", n_img, n_img)


def test_ctrl_c_cancels_the_mapper_at_once():
    """The mapper runs in a thread: Ctrl-C in the caller cancels it and goes on up, without
    waiting for the work to end."""
    import _thread
    import threading

    from vsmatch.colmap.mapping import _interruptible

    stop = threading.Event()
    cancelled = []

    def cancel():
        cancelled.append(time.monotonic())
        stop.set()

    # Ctrl-C as at a terminal: a suite started in the background has SIGINT ignored, and
    # interrupt_main() acts as the signal would.
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        threading.Timer(0.2, _thread.interrupt_main).start()
        t0 = time.monotonic()
        with pytest.raises(KeyboardInterrupt):
            _interruptible(lambda: stop.wait(60) and "cancelled", cancel)
    finally:
        signal.signal(signal.SIGINT, previous)
    assert cancelled and time.monotonic() - t0 < 5
    assert _interruptible(lambda: 42, cancel) == 42
    with pytest.raises(ZeroDivisionError):  # the work's own errors reach the caller
        _interruptible(lambda: 1 / 0, cancel)


def test_cancelled_mapper_stops(small_model, tmp_path):
    """pycolmap's mapper honours the cancellation token run_mapper gives it."""
    import pycolmap

    out = small_model["out"]
    export = colmap.densify(colmap.read_batch_output(out / "batch"), small_model["images"],
                            out / "batch" / "sfm_features")
    db = colmap.write_database(export, tmp_path / "db.db")
    token = pycolmap.CancellationToken()
    token.cancel()
    with pytest.raises(InterruptedError):
        pycolmap.incremental_mapping(str(db.path), str(small_model["images"]), str(tmp_path),
                                     pycolmap.IncrementalPipelineOptions(), cancellation_token=token)


def test_keypoints_are_per_image_across_pairs(small_model):
    """batch describes each image once: an image's keypoints are identical in all its pairs."""
    seen: dict[str, np.ndarray] = {}
    for f in sorted((small_model["out"] / "batch" / "pairs").glob("*_matches.npz")):
        with np.load(f) as z:
            for s in "01":
                name, kp = str(z["image" + s]), z["keypoints" + s]
                if name in seen:
                    np.testing.assert_array_equal(seen[name], kp)
                seen[name] = kp
    assert len(seen) == 5


def test_batch_colmap_option_exports_the_same_database(small_model, tmp_path):
    db_path = tmp_path / "export" / "db.db"
    r = run_cli("batch", small_model["images"], "--out", small_model["out"] / "batch",
                "--K", small_model["K"], "--pairing", "exhaustive", "--method", FAST,
                "--colmap", db_path)
    assert r.returncode == 4, r.stderr  # the broken image's pairs failed
    assert "COLMAP database" in r.stdout and db_path.is_file()
    db = pycolmap.Database.open(str(db_path))
    try:
        assert db.num_images() == 5 and db.num_verified_image_pairs() == 10
    finally:
        db.close()
    assert [p.name for p in db_path.parent.iterdir()] == ["db.db"]


def test_uncalibrated_export_writes_F(small_model, tmp_path):
    export = colmap.read_batch_output(small_model["out"] / "batch")
    stats = colmap.write_database(export, tmp_path / "u.db", calibrated=False)
    assert not stats.calibrated
    db = pycolmap.Database.open(str(tmp_path / "u.db"))
    try:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        assert not db.read_all_cameras()[0].has_prior_focal_length
        p = export.pairs[0]
        a, b = ids[p.name0], ids[p.name1]
        tvg = db.read_two_view_geometry(a, b)
        assert tvg.config == pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED
        F = tvg.F if a < b else tvg.F.T
        x0 = export.images[p.name0].keypoints[p.nn_matches[p.inliers, 0]] + 0.5
        x1 = export.images[p.name1].keypoints[p.nn_matches[p.inliers, 1]] + 0.5
        h0 = np.c_[x0, np.ones(len(x0))]
        h1 = np.c_[x1, np.ones(len(x1))]
        l1 = h0 @ F.T  # epipolar lines in image 1
        d = np.abs(np.sum(h1 * l1, axis=1)) / np.linalg.norm(l1[:, :2], axis=1)
        assert np.median(d) < 1.0  # pixels: F is E in COLMAP's pixel coordinates
    finally:
        db.close()


def test_mapper_that_registers_nothing_returns_no_model(small_model, tmp_path):
    """Pairs with fewer inliers than COLMAP's correspondence graph needs: no model, no folder."""
    export = colmap.read_batch_output(small_model["out"] / "batch")
    p = export.pairs[0]
    few = p.inliers.copy()
    few[np.flatnonzero(few)[10:]] = False
    export.pairs = [colmap.ExportPair(p.name0, p.name1, p.nn_matches, few, p.E, p.R, p.t)]
    export.images = {n: export.images[n] for n in (p.name0, p.name1)}
    stats = colmap.write_database(export, tmp_path / "few.db")
    assert stats.num_verified == 0
    models = colmap.run_mapper(stats.path, small_model["images"], tmp_path / "sparse")
    assert models == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["few.db", "sparse"]
    assert list((tmp_path / "sparse").iterdir()) == []


def test_mapper_that_registers_nothing_is_one_line_with_a_summary(small_model, tmp_path):
    """--min-inliers above every pair's count: exit 3, one line, summary.json says why."""
    import shutil

    out = tmp_path / "rec"
    shutil.copytree(small_model["out"] / "batch", out / "batch")  # resumed: no recomputation
    r = run_cli("reconstruct", small_model["images"], "--out", out, "--K", small_model["K"],
                "--method", FAST, "--min-inliers", "100000", "-q")
    assert r.returncode == 3, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "registered no images" in lines[0], r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["num_registered"] == 0 and summary["pairs"]["resumed"] == 15
    assert summary["left_out"]["0000.jpg"] == "not registered by the mapper"
    assert summary["settings"]["min_inliers"] == 100000
    assert list((out / "sparse").iterdir()) == []


def test_model_as_cameras(small_model, tmp_path, shared_data):
    """A sparse model's intrinsics as --cameras: camera_table_from_model, and reconstruct
    given the model folder (3 images)."""
    model = small_model["out"] / "sparse" / "0"
    table = load_camera_table(colmap.camera_table_from_model(model, tmp_path / "cams"))
    np.testing.assert_allclose(table.get("0003.jpg").K,
                               [[1379.74, 0, 760.095], [0, 1382.08, 503.155], [0, 0, 1]], atol=1e-9)
    images = link_images(shared_data, tmp_path / "three", ["0000.jpg", "0001.jpg", "0002.jpg"])
    r = run_cli("reconstruct", images, "--out", tmp_path / "rec", "--cameras", model,
                "--method", FAST, "--mapper", "global")
    assert r.returncode == 0, r.stderr
    summary = json.loads((tmp_path / "rec" / "summary.json").read_text())
    assert summary["num_registered"] == 3 and summary["mapper"] == "global"
    assert "3 of 3 images registered" in r.stdout


def test_colmap_camera_models():
    K = np.array([[500.0, 0, 320], [0, 510, 240], [0, 0, 1]])
    c = colmap.colmap_camera(Camera(K), 640, 480)
    assert c.model.name == "PINHOLE"
    np.testing.assert_allclose(c.params, [500, 510, 320.5, 240.5])
    c = colmap.colmap_camera(Camera(K, np.array([0.1, -0.05, 0.001, 0.002])), 640, 480)
    assert c.model.name == "OPENCV"
    np.testing.assert_allclose(c.params[4:], [0.1, -0.05, 0.001, 0.002])
    c = colmap.colmap_camera(Camera(K, np.array([0.1, -0.05, 0.001, 0.002, 0.01])), 640, 480)
    assert c.model.name == "FULL_OPENCV" and len(c.params) == 12
    with pytest.raises(IntrinsicsError):
        colmap.colmap_camera(Camera(K, np.r_[np.zeros(8), 0.1, 0, 0, 0]), 640, 480)


def test_ground_truth_poses_chained_from_pairs_agree_with_cameras_txt(shared_data):
    dino = shared_data / "middlebury_dino"
    chained = colmap.poses_from_pairs(dino / "pairs_gt.txt")
    direct = colmap.read_poses(dino / "cameras.txt")
    errs = colmap.relative_pose_errors(chained, direct)
    assert len(errs) == 48 * 47 // 2
    assert max(e["rot_err_deg"] for e in errs) < 0.01 and max(e["dir_err_deg"] for e in errs) < 0.1


def test_reconstruct_without_intrinsics_self_calibrates(tmp_path, shared_data):
    """No --K: the batch estimates one focal length for the (EXIF-less) castle camera, the
    database is UNCALIBRATED and the mapper refines it; the model still matches the truth."""
    images = link_images(shared_data, tmp_path / "images", [f"{i:04d}.jpg" for i in range(5)])
    out = tmp_path / "rec"
    r = run_cli("reconstruct", images, "--out", out, "--method", FAST, "-q")
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["num_registered"] == 5 and summary["database"]["calibrated"] is False
    cams = json.loads((out / "batch" / "cameras.json").read_text())
    (group,) = cams["groups"].values()
    assert group["source"] == "estimated" and abs(group["focal"] / 1380.91 - 1) < 0.03
    est = colmap.read_model(out / "sparse" / "0")
    f = est["0000.jpg"].camera.K[0, 0]
    assert abs(f / 1380.91 - 1) < 0.02, f  # refined by bundle adjustment
    rot = [e["rot_err_deg"] for e in colmap.relative_pose_errors(est, castle_gt(shared_data))]
    assert np.median(rot) < 0.3, rot


@pytest.mark.parametrize("case", ["one_image", "no_pairs", "not_a_model"])
def test_bad_input_is_one_line(case, tmp_path, shared_data):
    images = tmp_path / "images"
    k = tmp_path / "K.txt"
    k.write_text(CASTLE_K)
    args = ["--K", k, "--method", FAST]
    want_rc = 2
    if case == "one_image":
        link_images(shared_data, images, ["0000.jpg"])
    elif case == "no_pairs":
        images.mkdir()
        for n in ("a.jpg", "b.png"):
            (images / n).write_bytes(b"not an image")
        want_rc = 3
    else:
        link_images(shared_data, images, ["0000.jpg", "0001.jpg"])
        args = ["--cameras", tmp_path, "--method", FAST]
    r = run_cli("reconstruct", images, "--out", tmp_path / "out", *args, "-q")
    assert r.returncode == want_rc, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    assert "Traceback" not in r.stderr
    out = tmp_path / "out"
    assert not (out / "database.db").exists() and not (out / "sparse").exists()


def test_write_database_refuses_nothing_to_export(tmp_path):
    with pytest.raises(EstimationError):
        colmap.write_database(colmap.BatchExport({}, [], {"x.jpg": "broken"}, None), tmp_path / "d.db")
    assert list(tmp_path.iterdir()) == []


@pytest.fixture(scope="module")
def castle_full(shared_data, tmp_path_factory):
    """All 19 castle-P19 images, exhaustive, the default method and --min-inliers (~10 min)."""
    root = tmp_path_factory.mktemp("castle")
    k = root / "K.txt"
    k.write_text(CASTLE_K)
    r = run_cli("reconstruct", shared_data / CASTLE, "--out", root / "rec", "--K", k, "-q",
                timeout=3600)
    assert r.returncode == 0, r.stderr
    est = colmap.read_model(root / "rec" / "sparse" / "0")
    rot = [e["rot_err_deg"] for e in colmap.relative_pose_errors(est, castle_gt(shared_data))]
    return est, rot


@pytest.mark.slow
def test_castle_p19_default_method_registers_all(castle_full):
    """Measured (docs/colmap.md): 19/19, median 0.153 deg, max 1.15 deg (guided matching of
    8000 keypoints; 0.31 / 1.55 deg with the batch's own 2000)."""
    est, rot = castle_full
    assert len(est) == 19 and len(rot) == 171
    assert max(rot) < 2.0


@pytest.mark.slow
def test_castle_p19_median_rotation_error_under_0_2_deg(castle_full):
    """Issue 13's target (COLMAP's own pipeline: 0.164 deg on the same images)."""
    _, rot = castle_full
    assert np.median(rot) < 0.2


def test_sfm_features_options_are_checked_first(tmp_path, shared_data):
    images = link_images(shared_data, tmp_path / "images", ["0000.jpg", "0001.jpg"])
    for cmd, extra, msg in (("batch", [], "give --colmap DB too"),
                            ("batch", ["--colmap", tmp_path / "db.db", "--sfm-features", "-1"],
                             "must be >= 0"),
                            ("reconstruct", ["--sfm-features", "-1"], "must be >= 0")):
        args = [cmd, images, "--out", tmp_path / f"out_{cmd}", "--method", FAST, *extra]
        if "--sfm-features" not in extra:
            args += ["--sfm-features", "10"]
        r = run_cli(*args, "-q")
        assert r.returncode == 2, r.stderr
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and msg in lines[0], r.stderr
    assert not (tmp_path / "out_reconstruct" / "batch").exists()  # refused before any work
