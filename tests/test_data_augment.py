"""Exact geometric augmentation (vsmatch.training.augment): the flipped pair keeps exact ground truth."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from vsmatch.cli import main
from vsmatch.training.augment import augment_pair, check_augmentations, flip_signs
from vsmatch.training.build import synth_one
from vsmatch.training.cache import PairCache, epipolar_distance_np, essential_from_Rt, make_record, write_cache
from vsmatch.errors import InputError
from vsmatch.training.train import TrainConfig, collate, train

ALL_FLIPS = [np.array(s, float) for s in (
    [[-1, 1], [-1, 1]],     # mirror
    [[-1, -1], [1, 1]],     # view 1 turned 180 degrees
    [[1, 1], [-1, -1]],     # view 2 turned
    [[-1, -1], [-1, -1]],   # both turned
    [[1, -1], [-1, 1]],     # mirror, view 1 turned
    [[1, -1], [1, -1]],     # mirror, both turned
)]


@pytest.fixture(scope="module")
def item(tmp_path_factory):
    r = synth_one(11, 0)
    rec = make_record(r.xs, r.R, r.t, r.K0, r.K1, r.img0, r.img1, r.name0, r.name1, r.ratios, r.mutual)
    return PairCache.open(write_cache(tmp_path_factory.mktemp("aug") / "one.h5", [rec], source="test"))[0]


@pytest.mark.parametrize("signs", ALL_FLIPS, ids=["mirror", "rot1", "rot2", "rot12", "mirror_rot1", "mirror_rot12"])
def test_a_flipped_pair_has_exact_ground_truth(item, signs):
    """R' is a rotation, E' = [t']x R' up to scale, every match keeps its epipolar distance (so its
    label), the stored virtual points stay on the geometry, and recoverPose on the flipped correct
    matches finds (R', t')."""
    out = augment_pair(item, signs)
    R, t, E = (np.asarray(out[k], np.float64) for k in ("R", "t", "E"))
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.linalg.det(R) == pytest.approx(1.0, abs=1e-6)
    E_rt = essential_from_Rt(R, t)
    assert min(np.abs(E_rt - E / np.linalg.norm(E)).max(), np.abs(E_rt + E / np.linalg.norm(E)).max()) < 1e-6
    d0 = epipolar_distance_np(item["xs"], np.asarray(item["E"], np.float64))
    d1 = epipolar_distance_np(out["xs"], E)
    np.testing.assert_allclose(d1, d0, rtol=1e-4, atol=1e-12)
    np.testing.assert_array_equal(out["ys"], item["ys"])
    assert epipolar_distance_np(out["virt"], E).max() < 1e-9
    good = np.asarray(item["ys"]) < 1e-6
    assert good.sum() >= 20
    p1, p2 = (np.ascontiguousarray(out["xs"][good][:, c], np.float64) for c in (slice(0, 2), slice(2, 4)))
    _, Rp, tp, _ = cv2.recoverPose(E, p1, p2, np.eye(3))
    np.testing.assert_allclose(Rp, R, atol=1e-4)
    np.testing.assert_allclose(tp.ravel(), t.ravel() / np.linalg.norm(t), atol=1e-4)


def test_thumbnails_and_match_columns_flip_together(item):
    """Mirror flips x of both views and the thumbnails' columns; a 180-degree turn of view 2 flips
    its x and y and its thumbnail both ways; what the flips do not touch is the same object."""
    m = augment_pair(item, ALL_FLIPS[0])
    np.testing.assert_array_equal(m["xs"], item["xs"] * [-1, 1, -1, 1])
    np.testing.assert_array_equal(m["img0"], item["img0"][:, :, ::-1])
    np.testing.assert_array_equal(m["img1"], item["img1"][:, :, ::-1])
    r2 = augment_pair(item, ALL_FLIPS[2])
    np.testing.assert_array_equal(r2["xs"], item["xs"] * [1, 1, -1, -1])
    np.testing.assert_array_equal(r2["img0"], item["img0"])
    np.testing.assert_array_equal(r2["img1"], item["img1"][:, ::-1, ::-1])
    for k in ("ys", "ratios", "mutual", "K0", "K1"):
        assert r2[k] is item[k]
    assert augment_pair(item, np.ones((2, 2))) is item
    with pytest.raises(ValueError, match="det"):
        augment_pair(item, np.array([[-1.0, 1.0], [1.0, 1.0]]))  # a mirror of one view only


def test_flip_draws_are_deterministic_and_cover_every_case():
    """Each named flip with probability 1/2 from the generator alone; none named, none drawn."""
    draws = [flip_signs(["mirror", "rot180"], np.random.default_rng([3, s, 0, 1])) for s in range(400)]
    again = [flip_signs(["mirror", "rot180"], np.random.default_rng([3, s, 0, 1])) for s in range(400)]
    assert all(np.array_equal(a, b) for a, b in zip(draws, again))
    seen = {tuple(d.ravel()) for d in draws}
    assert len(seen) == 8  # mirror x view-1 turn x view-2 turn
    assert all(np.prod(d[0]) == np.prod(d[1]) for d in draws)
    assert {tuple(flip_signs(["mirror"], np.random.default_rng(s)).ravel()) for s in range(50)} == {
        (1, 1, 1, 1), (-1, 1, -1, 1)}
    assert np.array_equal(flip_signs([], np.random.default_rng(0)), np.ones((2, 2)))
    with pytest.raises(InputError, match="unknown augmentation 'rot90'"):
        check_augmentations(["mirror", "rot90"])


def test_training_with_augmentation_keeps_the_batches_and_changes_the_inputs(item, tmp_path, monkeypatch):
    """--augment: same pairs and subsets as the run without it (its own random stream), other
    coordinates; an unknown name is a one-line error before any step."""
    cache = write_cache(tmp_path / "c.h5", [make_record(
        item["xs"][:96], item["R"], item["t"], item["K0"], item["K1"],
        item["img0"].astype(np.uint8), item["img1"].astype(np.uint8), "a", "b",
        item["ratios"][:96], item["mutual"][:96])] * 2, source="test")
    base = dict(data=[str(cache)], steps=6, batch=2, save_every=100, threads=1, essential_warmup=0,
                log_every=100)
    import csv

    import vsmatch.training.train as train_module

    seen: dict[str, list] = {"aug": [], "off": []}
    real_collate = train_module.collate

    def recording_collate(items, num_points, rng, *args, **kw):  # which pairs, which subsets
        seen[run].append(([it["name0"] for it in items], rng.bit_generator.state["state"]))
        return real_collate(items, num_points, rng, *args, **kw)

    monkeypatch.setattr(train_module, "collate", recording_collate)
    for run, extra in (("aug", {"augment": ["mirror", "rot180"]}), ("off", {})):
        train(TrainConfig(out=str(tmp_path / run), **base, **extra))
    assert len(seen["aug"]) == 6 and seen["aug"] == seen["off"]
    rows = {k: list(csv.DictReader((tmp_path / k / "log.csv").open())) for k in ("aug", "off")}
    assert any(a["cls"] != o["cls"] for a, o in zip(rows["aug"], rows["off"]))
    # The flipped batch is the official collate of the flipped items.
    b = collate([augment_pair(item, ALL_FLIPS[3])], None, np.random.default_rng(0))
    np.testing.assert_array_equal(b["x"][0, 0].numpy(), (item["xs"] * -1).astype(np.float32))
    res = CliRunner().invoke(main, ["train", "--data", str(cache), "--out", str(tmp_path / "bad"),
                                    "--steps", "1", "--augment", "mirror,rot90"])
    assert res.exit_code != 0 and "unknown augmentation 'rot90'" in res.output
    assert "Traceback" not in res.output
