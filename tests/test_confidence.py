"""The calibrated confidence (vsmatch/confidence.py): its metrics, the fit, the shipped
coefficients, the field in every output (pair --json, batch, the COLMAP database, eval --json).

Real pairs run with ratio+magsac / ratio+poselib where the network is not the point, the example
pair once with the default method (the network model of the shipped weights)."""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from conftest import EXAMPLE_PAIR, run_cli
from vsmatch import calibration, colmap, confidence
from vsmatch.model import DEFAULT_WEIGHTS
from vsmatch.runtime import weights_digest
from vsmatch.training.confidence_fit import fit_logistic, rows_from_reports

CASTLE_K = "1379.74 1382.08 760.095 503.155\n"
FAST = "ratio+magsac"


# ----------------------------------------------------------------------------- metrics, fit


def test_calibration_metrics_on_known_cases():
    y = np.array([1, 1, 0, 0], bool)
    assert calibration.auroc(np.array([0.9, 0.8, 0.3, 0.1]), y) == 1.0
    assert calibration.auroc(np.array([0.1, 0.3, 0.8, 0.9]), y) == 0.0
    assert calibration.auroc(np.full(4, 0.5), y) == 0.5  # ties count half
    assert calibration.auroc(np.array([0.2, 0.4]), np.array([1, 1], bool)) is None
    assert calibration.brier(np.array([1.0, 0.0]), np.array([1, 0], bool)) == 0.0
    assert calibration.brier(np.array([0.5, 0.5]), np.array([1, 0], bool)) == 0.25
    # one bin [0.7, 0.8): mean confidence 0.75, accuracy 0.5 -> ECE 0.25
    assert math.isclose(calibration.ece(np.array([0.72, 0.78]), np.array([1, 0], bool)), 0.25)
    # 1.0 goes into the last bin
    bins = calibration.reliability_bins(np.array([1.0, 0.05]), np.array([1, 0], bool))
    assert bins[-1]["n"] == 1 and bins[0]["n"] == 1 and sum(b["n"] for b in bins) == 2


def test_fit_recovers_a_known_logistic_model_and_is_calibrated():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(20000, 3)) * [1.0, 2.0, 0.5] + [0.0, 1.0, -1.0]
    true_logit = 1.5 * X[:, 0] - 0.8 * X[:, 1] + 0.2
    y = rng.random(20000) < 1 / (1 + np.exp(-true_logit))
    lr = fit_logistic(X, y, ("a", "b", "c"), l2=1e-4)
    # back from standardised to raw coefficients
    raw = lr.coef / lr.scale
    assert np.allclose(raw, [1.5, -0.8, 0.0], atol=0.1), raw
    p = lr.predict(X)
    assert calibration.ece(p, y) < 0.03
    assert calibration.auroc(p, y) > 0.8
    # a strong penalty shrinks towards the base rate
    flat = fit_logistic(X, y, ("a", "b", "c"), l2=1e3)
    assert np.abs(flat.coef).max() < 0.01 and abs(flat.predict(X).mean() - y.mean()) < 0.01


def test_model_json_round_trip_and_choice_by_weights(tmp_path):
    lr = confidence.Logistic(confidence.AGNOSTIC_FEATURES, np.zeros(len(confidence.AGNOSTIC_FEATURES)),
                             np.ones(len(confidence.AGNOSTIC_FEATURES)),
                             np.zeros(len(confidence.AGNOSTIC_FEATURES)), 0.0)
    net = confidence.Logistic(confidence.FEATURES, np.zeros(len(confidence.FEATURES)),
                              np.ones(len(confidence.FEATURES)), np.zeros(len(confidence.FEATURES)), 2.0)
    model = confidence.ConfidenceModel(net, lr, "ab" * 32, {"note": "test"})
    path = tmp_path / "c.json"
    path.write_text(json.dumps(model.to_dict()))
    back = confidence.load_model(path)
    assert back is not None and back.weights_sha256 == "ab" * 32 and back.meta == {"note": "test"}
    assert back.choose("vsformer", "ab" * 32)[1] == "network"
    assert back.choose("vsformer", "cd" * 32)[1] == "agnostic"  # other weights
    assert back.choose("ratio", "ab" * 32)[1] == "agnostic"  # no network ran
    stats = {f: 0.0 for f in confidence.FEATURES}
    assert math.isclose(confidence.predict(stats, "vsformer", "ab" * 32, back), 1 / (1 + math.exp(-2)))
    assert confidence.predict(stats, "vsformer", "cd" * 32, back) == 0.5
    bad = tmp_path / "bad.json"
    bad.write_text('{"version": 1}')
    assert confidence.load_model(bad) is None
    assert confidence.load_model(tmp_path / "missing.json") is None


def test_shipped_coefficients_belong_to_the_shipped_weights():
    model = confidence.load_model()
    assert model is not None, "vsmatch/weights/confidence.json is missing or invalid"
    assert model.weights_sha256 == weights_digest(DEFAULT_WEIGHTS)
    assert model.network.features == confidence.FEATURES
    assert model.agnostic.features == confidence.AGNOSTIC_FEATURES
    assert confidence.COEFFICIENTS_FILE.stat().st_size < 20_000


def test_pose_uncertainty_grows_as_the_baseline_shrinks():
    rng = np.random.default_rng(0)
    X = np.c_[rng.uniform(-2, 2, (400, 2)), rng.uniform(4, 8, 400)]
    a = np.radians(10)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    sds = []
    for base in (1.0, 0.1, 0.01):
        t = np.array([-1.0, 0.1, 0.2]) * base
        Y = X @ R.T + t
        x0, x1 = X[:, :2] / X[:, 2:], Y[:, :2] / Y[:, 2:] + rng.normal(0, 0.5 / 500, (400, 2))
        sds.append(confidence.pose_uncertainty(x0, x1, R, t, 0.1 / 500))
    assert sds[0][1] < 0.5 < sds[1][1] < sds[2][1]  # the translation direction loosens
    assert all(sd[0] < 0.2 for sd in sds)  # the rotation stays well determined
    assert confidence.pose_uncertainty(x0[:5], x1[:5], R, t, 1e-3) == (180.0, 180.0)


def test_statistics_of_a_synthetic_scene_separate_right_from_wrong_poses():
    """A random scene seen by two cameras: the true pose and a wrong one (rotated 20 deg)."""
    from vsmatch.camera import Camera, normalize_points
    from vsmatch.geometry import essential_from_pose

    rng = np.random.default_rng(1)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    cam = Camera(K, None, 640, 480)
    X = np.c_[rng.uniform(-2, 2, (300, 2)), rng.uniform(4, 8, 300)]
    a = np.radians(10)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    t = np.array([-1.0, 0.1, 0.2])
    t /= np.linalg.norm(t)

    def project(P):
        q = P @ K.T
        return q[:, :2] / q[:, 2:]

    p0, p1 = project(X), project(X @ R.T + t)
    keep = (p0 > 0).all(1) & (p0 < [640, 480]).all(1) & (p1 > 0).all(1) & (p1 < [640, 480]).all(1)
    p0, p1 = p0[keep], p1[keep]
    M = len(p0)
    x0, x1 = normalize_points(p0, cam), normalize_points(p1, cam)
    ratios, mutual = np.full(M, 0.5, np.float32), np.ones(M, bool)
    alt = confidence.alternative_pose(p0, p1, x0, x1, ratios, mutual, cam, cam, "", 1.0)
    assert alt is not None and confidence.pose_disagreement(alt.R, alt.t, R, t) < 1.0
    inl, cand = np.ones(M, bool), np.ones(M, bool)
    good = confidence.statistics(p0, p1, x0, x1, R, t, essential_from_pose(R, t), inl, cand, None,
                                 ratios, mutual, 500.0, 1.0, "", "poselib", alt)
    b = np.radians(20)
    Rb = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]]) @ R
    bad = confidence.statistics(p0, p1, x0, x1, Rb, t, essential_from_pose(Rb, t), inl, cand, None,
                                ratios, mutual, 500.0, 1.0, "", "poselib", alt)
    assert good["alt_disagreement"] < math.log1p(1.0) < math.log1p(15) < bad["alt_disagreement"]
    assert good["alt_support"] > 0.99 > 0.1 > bad["alt_support"]
    assert good["residual"] < 0.1 < bad["residual"]
    assert good["homography_share"] < 0.9  # a 3-D scene with translation: not one homography
    # exact correspondences: the floor of 0.1 px keeps the uncertainty small but not zero
    assert 0 < good["log_sd_rotation"] < math.log1p(0.5) and 0 < good["log_sd_translation"] < math.log1p(1.0)
    assert set(good) >= set(confidence.AGNOSTIC_FEATURES) - {"k_estimated", "k_prior", "k_exif",
                                                               "focal_spread"}
    intr = confidence.intrinsics_statistics(("estimated", "estimated"), 0.2)
    assert intr == {"k_estimated": 1.0, "k_prior": 0.0, "k_exif": 0.0, "focal_spread": 0.2}
    assert confidence.intrinsics_statistics(("file", "file"), None)["focal_spread"] == 0.0


# ----------------------------------------------------------------------------- the outputs


@pytest.fixture(scope="module")
def example_default(tmp_path_factory):
    out = tmp_path_factory.mktemp("conf") / "pair.json"
    r = run_cli("pair", EXAMPLE_PAIR / "image0.png", EXAMPLE_PAIR / "image1.png",
                "--K", EXAMPLE_PAIR / "K.txt", "--json", out)
    return r, json.loads(out.read_text()) if out.is_file() else None


def test_pair_json_and_table_carry_the_confidence(example_default):
    r, doc = example_default
    assert r.returncode == 0, r.stderr
    assert doc["method"] == "vsformer+poselib"
    assert 0.0 <= doc["confidence"] <= 1.0
    assert "confidence" in r.stdout
    # the example pair is an easy one: a good pose, no low-confidence warning
    assert doc["confidence"] > confidence.WARN_BELOW and "low confidence" not in r.stderr


def test_api_result_has_confidence_for_classic_and_referee_methods():
    import vsmatch
    from vsmatch.camera import load_camera

    K = load_camera(EXAMPLE_PAIR / "K.txt")
    res = vsmatch.estimate_pose(str(EXAMPLE_PAIR / "image0.png"), str(EXAMPLE_PAIR / "image1.png"),
                                K, method="ratio+poselib")
    assert res.confidence is not None and 0 <= res.confidence <= 1
    assert res.to_dict()["confidence"] == res.confidence
    assert float(res.arrays()["confidence"]) == res.confidence
    assert res.confidence_stats["family_ratio"] == 1.0


def test_kitti_pair_without_K_warns_that_the_focal_length_is_uncertain(shared_data):
    """The issue's case: a KITTI pair without --K gets a focal length estimated from the pair
    and a wrong pose; the pair prints one warning saying so."""
    root = shared_data / "kitti" / "seq01_frames000-050" / "image_l"
    r = run_cli("pair", root / "000023.png", root / "000024.png", "--no-exif")
    assert r.returncode == 0, r.stderr
    lines = [x for x in r.stderr.splitlines() if x.startswith("warning: low confidence")]
    assert len(lines) == 1, r.stderr
    assert "focal length was estimated from the pair and is uncertain; pass --K" in lines[0]


@pytest.fixture(scope="module")
def castle_batch(shared_data, tmp_path_factory):
    root = tmp_path_factory.mktemp("confbatch")
    images = root / "images"
    images.mkdir()
    for i in range(3):
        (images / f"{i:04d}.jpg").symlink_to(shared_data / "strecha/castle-P19/images" / f"{i:04d}.jpg")
    (root / "K.txt").write_text(CASTLE_K)
    out = root / "out"
    r = run_cli("batch", images, "--out", out, "--K", root / "K.txt", "--method", FAST,
                "--min-confidence", "1.0", "--pairing", "exhaustive")
    return r, out


def test_batch_summary_has_confidence_and_lists_unreliable_pairs(castle_batch):
    r, out = castle_batch
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader((out / "summary.csv").open()))
    assert len(rows) == 3 and all(0 <= float(x["confidence"]) <= 1 for x in rows)
    doc = json.loads((out / "summary.json").read_text())
    assert doc["min_confidence"] == 1.0
    assert doc["unreliable"] == [x["pair"] for x in doc["pairs"]] == [0, 1, 2]  # all below 1.0
    assert "3 unreliable" in r.stdout
    for x in rows:  # still saved
        with np.load(out / x["result"]) as z:
            assert math.isclose(float(z["confidence"]), float(x["confidence"]), abs_tol=1e-4)
    r2 = run_cli("batch", out.parent / "images", "--out", out, "--K", out.parent / "K.txt",
                 "--method", FAST, "--min-confidence", "1.5")
    assert r2.returncode != 0 and r2.stderr.strip().splitlines()[-1].startswith("error: --min-confidence")


def test_database_leaves_out_low_confidence_geometries(castle_batch, tmp_path):
    _, out = castle_batch
    export = colmap.read_batch_output(out)
    conf = sorted(p.confidence for p in export.pairs)
    assert len(conf) == 3 and all(c is not None for c in conf)
    thr = (conf[0] + conf[1]) / 2 if conf[0] < conf[1] else conf[0] + 1e-9
    stats = colmap.write_database(export, tmp_path / "d.db", min_confidence=thr)
    below = sum(c < thr for c in conf)
    assert stats.num_low_confidence == below >= 1
    db = pycolmap.Database.open(str(stats.path))
    try:
        assert db.num_matched_image_pairs() == 3  # the matches are all there
        kept = sum(db.exists_two_view_geometry(i, j) for i, j in ((1, 2), (1, 3), (2, 3)))
        assert kept == 3 - below
    finally:
        db.close()
    assert colmap.write_database(export, tmp_path / "all.db").num_low_confidence == 0


def test_eval_json_calibration_table_and_plot(shared_data, tmp_path):
    rep = tmp_path / "e.json"
    png = tmp_path / "r.png"
    args = ["eval", shared_data / "strecha" / "pairs_gt.txt", "--root", shared_data / "strecha",
            "--methods", "ratio+magsac,ratio+poselib", "--pair-filter", "^castle-P19/", "--every",
            "9", "--json", rep]
    try:
        import matplotlib  # noqa: F401

        args += ["--plot", png]
        has_mpl = True
    except ImportError:
        has_mpl = False
    r = run_cli(*args)
    assert r.returncode == 0, r.stderr
    doc = json.loads(rep.read_text())
    for p in doc["pairs"]:
        for m in ("ratio+magsac", "ratio+poselib"):
            o = p["methods"][m]
            assert o["confidence"] is None if o["err_R"] is None else 0 <= o["confidence"] <= 1
    c = doc["calibration"]["ratio+poselib"]
    assert c["n"] == sum(p["methods"]["ratio+poselib"]["err_R"] is not None for p in doc["pairs"])
    assert {"ece", "brier", "auroc", "bins"} <= set(c) and len(c["bins"]) == 10
    assert "ECE" in r.stdout and "AUROC" in r.stdout
    if has_mpl:
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    else:
        r2 = run_cli(*args[:-2], "--plot", png)
        assert r2.returncode != 0 and "matplotlib" in r2.stderr.strip().splitlines()[-1]
    rows = rows_from_reports([rep], source="strecha", side="test")
    assert len(rows) == c["n"] + doc["calibration"]["ratio+magsac"]["n"]


def test_referee_keeps_the_hypothesis_with_the_higher_confidence():
    from vsmatch.camera import load_camera
    from vsmatch.pipeline import TwoViewEstimator

    K = load_camera(EXAMPLE_PAIR / "K.txt")
    est = TwoViewEstimator()
    imgs = (EXAMPLE_PAIR / "image0.png", EXAMPLE_PAIR / "image1.png")
    a = est.estimate(*imgs, K, method="vsformer+poselib")
    b = est.estimate(*imgs, K, method="ratio+poselib")
    ref = est.estimate(*imgs, K, method="vsformer+ratio+poselib")
    assert ref.method == "vsformer+ratio+poselib"
    best = a if a.confidence >= b.confidence else b
    assert ref.confidence == pytest.approx(best.confidence)
    np.testing.assert_allclose(ref.R, best.R, atol=1e-9)
    # the network model scored the vsformer hypothesis: its weights are the shipped ones
    assert a.weights_sha256 == confidence.load_model().weights_sha256


def _fake_report(path: Path, rng, n: int, mode: str) -> None:
    """An eval report whose confidence_stats predict the outcome through alt_disagreement."""
    pairs = []
    for i in range(n):
        rec = {"name0": f"a{i}.png", "name1": f"b{i}.png", "methods": {}}
        for m in ("vsformer+poselib", "ratio+poselib"):
            good = rng.random() < 0.6
            err = rng.uniform(0.2, 4.0) if good else rng.uniform(6, 60)
            stats = {f: float(rng.normal()) for f in confidence.FEATURES}
            stats["alt_disagreement"] = math.log1p(err * rng.uniform(0.7, 1.3))
            rec["methods"][m] = {"err_R": err / 2, "err_t": err, "confidence": None,
                                 "confidence_stats": stats}
        rec["methods"]["ratio+poselib"]["err_R"] = None if i == 0 else rec["methods"]["ratio+poselib"]["err_R"]
        pairs.append(rec)
    path.write_text(json.dumps({"settings": {"intrinsics": mode}, "pairs": pairs}))


def test_fit_on_eval_reports_ranks_and_calibrates_held_out_rows(tmp_path):
    from vsmatch.training import confidence_fit as cf

    rng = np.random.default_rng(3)
    for side, n in (("train", 300), ("val", 150)):
        for mode in ("gt", "estimated"):
            _fake_report(tmp_path / f"src_{side}_{mode}.json", rng, n, mode)
    rows = cf.rows_from_reports(sorted(tmp_path.glob("*.json")))
    assert set(rows.side) == {"train", "val"} and set(rows.mode) == {"gt", "estimated"}
    assert len(rows) == 2 * 2 * (300 + 150) - 4  # the failed hypothesis of pair 0 is no row
    train, held = rows.where(rows.side == "train"), rows.where(rows.side == "val")
    l2n, l2a, scores = cf.choose_l2(train, held, "s" * 64)
    assert l2n in cf.L2_GRID and set(scores["agnostic"]) == set(cf.L2_GRID)
    model = cf.fit_pair(train, l2n, l2a, "s" * 64)
    p = cf.predict_rows(model, held, "s" * 64)
    s = calibration.calibration_summary(p, held.label)
    assert s["auroc"] > 0.95 and s["ece"] < 0.08, s
    # the disagreement carries the signal: the largest standardised weight, negative
    coef = dict(zip(model.agnostic.features, model.agnostic.coef))
    assert min(coef, key=coef.get) == "alt_disagreement"
    ref = cf.referee_auc(sorted(tmp_path.glob("src_val_*.json")), model, "s" * 64)
    assert set(ref) == {"src_val_gt", "src_val_estimated"}
    for r in ref.values():
        assert r["pairs"] == 150 and r["referee_auc5"] >= r["default_auc5"]
    md = cf.markdown({"held_out": cf.table(held, p), "leave_one_source_out": [],
                      "referee_held_out": ref})
    assert "| src | given | default |" in md and "referee" in md


def test_fit_takes_the_same_pairs_at_a_smaller_size(tmp_path, capsys):
    """``fit --also DIR``: those reports' rows join the fit under SOURCE@SIZE, the left-out
    source is left out at every size, and the held-out table keeps the sizes apart."""
    from vsmatch.training import confidence_fit as cf

    rng = np.random.default_rng(5)
    base, small = tmp_path / "tables", tmp_path / "tables_320"
    for folder, n in ((base, 120), (small, 80)):
        folder.mkdir()
        for side in ("train", "val"):
            for mode in ("gt", "estimated"):
                p = folder / f"kitti_{side}_{mode}.json"
                _fake_report(p, rng, n, mode)
                if folder is small:
                    rep = json.loads(p.read_text())
                    rep["settings"]["max_size"] = 320
                    p.write_text(json.dumps(rep))
    rows = cf.rows_from_reports(sorted(small.glob("*.json")), tag_size=True)
    assert set(rows.source) == {"kitti@320"}
    both = cf.rows_from_reports(sorted(base.glob("*.json"))).join(rows)
    assert cf.of_source(both, "kitti").all() and not cf.of_source(both, "strecha").any()
    md = tmp_path / "fit.md"
    assert cf.main(["fit", str(base), "--also", str(small), "--markdown", str(md)]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["rows"]["train"] == len(both.where(both.side == "train"))
    assert {r["source"] for r in result["held_out"]} == {"kitti", "all"}
    assert {r["source"] for r in result["held_out_smaller"]} == {"kitti@320", "all"}
    assert "kitti@320" in md.read_text() and "320" in result["coefficients"]["fitted_on"]
