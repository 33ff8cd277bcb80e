"""Training cache format, virtual points, the official-dump reader, the real-pairs builder."""
from __future__ import annotations

import h5py
import numpy as np
import pytest

from vsmatch.training.build import build_real, filter_pairs
from vsmatch.training.cache import (
    PairCache,
    epipolar_distance_np,
    essential_from_Rt,
    make_record,
    virtual_points,
    write_cache,
)
from vsmatch.training.official_dump import OfficialDump, is_official_dump
from vsmatch.pairs import read_pairs
from vsmatch.training.split import SHARED_SPLIT
from vsmatch.errors import InputError


def _rot(rng: np.random.Generator, max_deg: float = 20.0) -> np.ndarray:
    import cv2

    v = rng.normal(size=3)
    R, _ = cv2.Rodrigues(v / np.linalg.norm(v) * np.deg2rad(rng.uniform(1, max_deg)))
    return R


def _pair(rng: np.random.Generator, n: int = 100, inliers: int = 60):
    """Correspondences of random 3D points (first ``inliers`` exact, the rest shuffled)."""
    R, t = _rot(rng), rng.normal(size=3)
    X = np.c_[rng.uniform(-2, 2, (n, 2)), rng.uniform(4, 8, n)]
    x1 = X[:, :2] / X[:, 2:]
    X2 = X @ R.T + t
    x2 = X2[:, :2] / X2[:, 2:]
    x2[inliers:] = x2[inliers:][rng.permutation(n - inliers)] + rng.normal(0, 0.2, (n - inliers, 2))
    return np.c_[x1, x2], R, t


def test_virtual_points_grid_order_and_geometry():
    rng = np.random.default_rng(0)
    R, t = _rot(rng), rng.normal(size=3)
    E = essential_from_Rt(R, t)
    v = virtual_points(E)
    assert v.shape == (400, 4) and v.dtype == np.float32
    # Before correction the grid is arange(-1, 1, 0.1) with x fastest; the correction moves
    # points only slightly, so the order is still visible.
    assert v[1, 0] > v[0, 0] and abs(v[1, 1] - v[0, 1]) < 0.1 and v[20, 1] > v[0, 1]
    assert np.abs(v[:, 0] - np.tile(np.arange(-1, 1, 0.1), 20)).max() < 0.5
    # On the ground-truth geometry (float32 rounding only).
    assert epipolar_distance_np(v, E).max() < 1e-9


def test_make_record_labels_and_cache_roundtrip(tmp_path):
    rng = np.random.default_rng(1)
    recs = []
    for i in range(3):
        xs, R, t = _pair(rng, n=100 + 10 * i)
        img = rng.integers(0, 256, (3, 120, 160)).astype(np.float32)
        recs.append(make_record(xs, R, t, np.eye(3), np.eye(3), img, img, f"a{i}", f"b{i}"))
    y = recs[0].ys
    assert (y[:60] < 1e-12).all() and (y[60:] < 1e-4).mean() < 0.1
    path = write_cache(tmp_path / "c.h5", recs, source="test")
    c = PairCache.open(path)
    assert len(c) == 3 and c.num_points(2) == 120
    with h5py.File(path) as f:
        shapes = {k: f[k].shape for k in f}
        assert f.attrs["format"] == "vsmatch-train-cache" and f.attrs["num_pairs"] == 3
    assert shapes["offsets"] == (4,) and shapes["xs"] == (330, 4) and shapes["ys"] == (330,)
    assert shapes["virt"] == (3, 400, 4) and shapes["E"] == (3, 3, 3) and shapes["t"] == (3, 3)
    assert shapes["img0"] == (3, 3, 120, 160) and shapes["name0"] == (3,)
    it = c[1]
    assert it["xs"].shape == (110, 4) and it["xs"].dtype == np.float32
    assert it["img0"].dtype == np.float32 and it["img0"].shape == (3, 120, 160)
    np.testing.assert_array_equal(it["ys"], recs[1].ys)
    np.testing.assert_array_equal(it["img1"], recs[1].img1.astype(np.float32))
    assert it["name0"] == "a1" and abs(np.linalg.norm(it["t"]) - 1) < 1e-12


def test_cache_rejects_foreign_files(tmp_path):
    with h5py.File(tmp_path / "x.h5", "w") as f:
        f["a"] = np.zeros(3)
    with pytest.raises(InputError):
        PairCache.open(tmp_path / "x.h5")
    with pytest.raises(InputError):
        PairCache.open(tmp_path / "missing.h5")


def _write_official_dump(path, img_dir, rng, n_pairs=2):
    """A tiny HDF5 file in the layout of VSFormer's dump_match scripts (reference §5.1)."""
    import cv2

    img_dir.mkdir()
    for name in ("i0.jpg", "i1.jpg"):
        cv2.imwrite(str(img_dir / name), rng.integers(0, 256, (240, 320, 3)).astype(np.uint8))
    truth = []
    with h5py.File(path, "w") as f:
        groups = {g: f.create_group(g) for g in
                  ("xs", "ys", "Rs", "ts", "ratios", "mutuals", "cx1s", "cy1s", "cx2s", "cy2s",
                   "f1s", "f2s", "pairimage_path")}
        for i in range(n_pairs):
            xs, R, t = _pair(rng, n=80 + i)
            t = t / np.linalg.norm(t)
            ys = epipolar_distance_np(xs, essential_from_Rt(R, t))
            k = str(i)
            groups["xs"][k] = xs.astype(np.float32)[None]
            groups["ys"][k] = ys.astype(np.float32)[:, None]
            groups["Rs"][k] = R
            groups["ts"][k] = t.reshape(3, 1)
            groups["ratios"][k] = rng.uniform(0.5, 1, len(xs)).astype(np.float32)
            groups["mutuals"][k] = rng.integers(0, 2, len(xs)).astype(np.float32)
            for g, v in (("cx1s", 160.0), ("cy1s", 120.0), ("cx2s", 161.0), ("cy2s", 119.0)):
                groups[g][k] = np.array([v])
            groups["f1s"][k] = np.array([[300.0, 301.0]])
            groups["f2s"][k] = np.array([[302.0, 303.0]])
            groups["pairimage_path"].create_dataset(
                k, data=np.array([f"imgs/i0.jpg|imgs/i1.jpg"], dtype=object),
                dtype=h5py.string_dtype())
            truth.append((xs, ys, R, t))
    return truth


def test_official_dump_reader(tmp_path):
    from vsmatch.features import load_image, model_image

    rng = np.random.default_rng(2)
    truth = _write_official_dump(tmp_path / "yfcc-sift-2000-train.hdf5", tmp_path / "imgs", rng)
    assert is_official_dump(tmp_path / "yfcc-sift-2000-train.hdf5")
    d = OfficialDump(tmp_path / "yfcc-sift-2000-train.hdf5", image_root=tmp_path)
    assert len(d) == 2 and d.num_points(1) == 81
    it = d[1]
    xs, ys, R, t = truth[1]
    assert it["xs"].shape == (81, 4) and it["ys"].shape == (81,)
    np.testing.assert_allclose(it["xs"], xs.astype(np.float32))
    np.testing.assert_allclose(it["ys"], ys.astype(np.float32))
    np.testing.assert_allclose(it["R"], R)
    assert it["virt"].shape == (400, 4)
    assert epipolar_distance_np(it["virt"], essential_from_Rt(R, t)).max() < 1e-9
    np.testing.assert_array_equal(it["img0"], model_image(load_image(tmp_path / "imgs" / "i0.jpg")))
    assert it["img1"].shape == (3, 120, 160)
    K0, K1 = d.intrinsics(0)
    assert K0[0, 0] == 300 and K0[1, 1] == 301 and K0[0, 2] == 160 and K1[1, 2] == 119
    np.testing.assert_array_equal(d[0]["K0"], K0)  # the items carry them (train --label-px)
    np.testing.assert_array_equal(d[0]["K1"], K1)
    # The trainer reads it as any other source.
    from vsmatch.training.train import open_source

    assert isinstance(open_source(str(tmp_path / "yfcc-sift-2000-train.hdf5"), str(tmp_path)), OfficialDump)


def test_official_dump_without_images_says_so(tmp_path):
    rng = np.random.default_rng(3)
    _write_official_dump(tmp_path / "d.hdf5", tmp_path / "imgs", rng, n_pairs=1)
    with h5py.File(tmp_path / "d.hdf5", "a") as f:
        del f["pairimage_path"]
    d = OfficialDump(tmp_path / "d.hdf5", image_root=tmp_path)
    with pytest.raises(InputError, match="pairimage_path"):
        d[0]


def test_shared_split_keeps_images_on_one_side(shared_data):
    sides: dict[str, dict[str, set[str]]] = {}
    for r in SHARED_SPLIT:
        ps = filter_pairs(read_pairs(shared_data / r.source / "pairs_gt.txt"), r.include, r.exclude)
        assert ps, r
        sides.setdefault(r.source, {})[r.side] = {n for p in ps for n in (p.name0, p.name1)}
    for src, s in sides.items():
        if "val" in s:
            assert not (s["train"] & s["val"]), src
    assert all("entry-P10" in n for n in sides["strecha"]["val"])
    assert not any("entry-P10" in n for n in sides["strecha"]["train"])
    kitti_frames = {int(n[-10:-4]) for n in sides["kitti"]["train"]}
    assert max(kitti_frames) <= 30 and min(int(n[-10:-4]) for n in sides["kitti"]["val"]) >= 34


def test_build_real_strecha_pair_labels(shared_data, tmp_path):
    """Two real pairs through the inference front end; labels agree with the ground truth."""
    root = shared_data / "strecha"
    path, n, skipped = build_real(root / "pairs_gt.txt", root, tmp_path / "s.h5",
                                  include=r"^entry-P10/images/000[01]\.jpg$")
    assert n == 1 and not skipped
    c = PairCache.open(path)
    it = c[0]
    assert it["xs"].shape[1] == 4 and 1000 < len(it["xs"]) <= 2000
    inl = it["ys"] < 1e-4
    assert 0.1 < inl.mean() < 0.9
    # Independent check of the labels: the GT pose from the pairs file gives the same distances.
    p = [q for q in read_pairs(root / "pairs_gt.txt") if q.name0.endswith("0000.jpg")
         and q.name1.endswith("0001.jpg") and q.name0.startswith("entry")][0]
    np.testing.assert_allclose(it["ys"], epipolar_distance_np(it["xs"], essential_from_Rt(p.R, p.t)),
                               rtol=1e-4, atol=1e-12)
    # The network images are the front end's.
    from vsmatch.features import load_image, model_image

    np.testing.assert_array_equal(it["img0"], model_image(load_image(root / p.name0)))


def test_cli_dataset_build_and_synth(shared_data, tmp_path):
    from conftest import run_cli

    root = shared_data / "strecha"
    p = run_cli("dataset", "build", root / "pairs_gt.txt", "--root", root, "--out", tmp_path / "e.h5",
                "--include", r"^entry-P10/images/000[12]\.jpg$")
    assert p.returncode == 0, p.stderr
    assert "1 pairs" in p.stdout and len(PairCache.open(tmp_path / "e.h5")) == 1
    p = run_cli("dataset", "synth", "--out", tmp_path / "s.h5", "--pairs", "1", "--seed", "3",
                "--style", "object")  # the default style: test_data_synth's build_synth test
    assert p.returncode == 0, p.stderr
    c = PairCache.open(tmp_path / "s.h5")
    assert len(c) == 1 and "style=object" in c.source and c[0]["name0"] == "synth_object000000_0"
    p = run_cli("dataset", "build", root / "pairs_gt.txt", "--root", root, "--out", tmp_path / "x.h5",
                "--include", "no-such-scene")
    assert p.returncode == 2 and p.stderr.startswith("error:") and len(p.stderr.splitlines()) == 1


def test_build_real_undistorts_with_the_cameras_header(shared_data, tmp_path):
    """fox_pseudo_gt's images are distorted (cameras.txt header): the builder undistorts, which
    brings the likely-correct matches closer to the ground-truth epipolar geometry."""
    root = shared_data / "fox_pseudo_gt"
    (tmp_path / "plain.txt").write_text("# no distortion noted\n")
    kw = dict(include=r"images/00(01|07)\.jpg$", feature_cache=tmp_path / "f")
    p_dist, n, _ = build_real(root / "pairs_gt.txt", root, tmp_path / "d.h5", **kw)
    p_plain, _, _ = build_real(root / "pairs_gt.txt", root, tmp_path / "p.h5",
                               cameras=tmp_path / "plain.txt", **kw)
    d, pl = PairCache.open(p_dist), PairCache.open(p_plain)
    assert n == 1 and "distortion=[0.0578421" in d.source and "distortion=None" in pl.source
    good = d.ratios < 0.8  # Lowe-consistent matches: mostly correct
    assert np.median(d.ys[good]) < np.median(pl.ys[good])
    assert not np.allclose(d.xs, pl.xs)
