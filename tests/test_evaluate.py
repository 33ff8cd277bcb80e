"""Metrics on hand-made error lists whose AUC and mAP are known; the runner on real pairs."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from vsmatch.camera import Camera
from vsmatch.pairs import PairInfo, read_pairs
from vsmatch.errors import InputError
from vsmatch.evaluate import (
    DEFAULT_METHODS,
    EvalSettings,
    accuracy_at,
    build_report,
    gt_inlier_mask,
    load_report,
    median_or_inf,
    parse_methods,
    pose_auc,
    pose_errors,
    pose_map,
    precision_recall_f1,
    resolve_distortion,
    run_eval,
    select_pairs,
    summarize_method,
    write_report,
)

# 4 pairs, one failure. Recall curve (0,0) (1,.25) (3,.5) (7,.75) (inf,1), computed by hand:
#   AUC@5  = [.125 + .75 + .5*2] / 5            = 0.375
#   AUC@10 = [.125 + .75 + 2.5 + .75*3] / 10     = 0.5625
#   AUC@20 = [.125 + .75 + 2.5 + .75*13] / 20    = 0.65625
#   acc@5,10,15,20 = .5, .75, .75, .75 -> mAP5 .5, mAP10 .625, mAP15 2/3, mAP20 .6875
HAND = [1.0, 3.0, 7.0, math.inf]


def test_auc_hand_computed() -> None:
    assert pose_auc(HAND) == pytest.approx([0.375, 0.5625, 0.65625])


def test_map_hand_computed() -> None:
    assert pose_map(HAND) == pytest.approx([0.5, 0.625, 2 / 3, 0.6875])
    assert accuracy_at(HAND, 5) == 0.5


def test_failures_count_never_dropped() -> None:
    # None and NaN are failures: the same as +inf, and they stay in the denominator.
    assert pose_auc([1.0, 3.0, 7.0, None]) == pose_auc(HAND)
    assert pose_map([1.0, 3.0, 7.0, float("nan")]) == pose_map(HAND)
    assert pose_auc([1.0, 3.0, 7.0]) != pose_auc(HAND)  # dropping would change the number
    assert pose_auc([None, None]) == [0.0, 0.0, 0.0]
    assert pose_map([]) == [0.0, 0.0, 0.0, 0.0]


def test_threshold_boundaries() -> None:
    # OANet's bins are [0,5), [5,10): an error of exactly 5 is not within 5 degrees.
    assert accuracy_at([5.0], 5) == 0.0 and accuracy_at([4.999], 5) == 1.0
    assert pose_auc([0.0, 0.0]) == pytest.approx([1.0, 1.0, 1.0])
    assert pose_auc([5.0])[0] == 0.0
    # one pair at 2 degrees: curve (0,0) -> (2,1), then flat: AUC@5 = (1 + 3) / 5
    assert pose_auc([2.0])[0] == pytest.approx(0.8)


def _superglue_pose_auc(errors, thresholds):
    """SuperGlue's utils.pose_auc verbatim (with np.trapezoid), the oracle."""
    sort_idx = np.argsort(errors)
    errors = np.array(errors.copy())[sort_idx]
    recall = (np.arange(len(errors)) + 1) / len(errors)
    errors = np.r_[0.0, errors]
    recall = np.r_[0.0, recall]
    aucs = []
    for t in thresholds:
        last_index = np.searchsorted(errors, t)
        r = np.r_[recall[:last_index], recall[last_index - 1]]
        e = np.r_[errors[:last_index], t]
        aucs.append(np.trapezoid(r, x=e) / t)
    return aucs


def _oanet_map(errors):
    """OANet's dump_res histogram, the oracle (bins of 5 degrees up to 30, cumulated)."""
    hist, _ = np.histogram(errors, np.arange(0, 35, 5))
    acc = np.cumsum(hist / len(errors))
    return [float(np.mean(acc[:k])) for k in (1, 2, 3, 4)]


def test_random_lists_match_the_official_definitions() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        errs = rng.exponential(8.0, size=int(rng.integers(1, 60)))
        errs[rng.random(len(errs)) < 0.2] = np.inf
        assert pose_auc(errs) == pytest.approx(_superglue_pose_auc(errs, [5, 10, 20]))
        assert pose_map(errs) == pytest.approx(_oanet_map(errs))
        # The recall curve is below acc@t everywhere on [0, t], so AUC@t <= acc@t.
        for auc, t in zip(pose_auc(errs), (5, 10, 20)):
            assert 0.0 <= auc <= accuracy_at(errs, t) + 1e-12


def test_pose_errors_is_the_max_and_rejects_bad_input() -> None:
    np.testing.assert_array_equal(pose_errors([1, None, 3], [2, 1, 0.5]), [2, np.inf, 3])
    with pytest.raises(ValueError):
        pose_errors([1], [1, 2])
    with pytest.raises(ValueError):
        pose_auc([-1.0])


def test_precision_recall_f1() -> None:
    pred = np.array([1, 1, 1, 0, 0, 1], bool)
    gt = np.array([1, 0, 1, 1, 0, 0], bool)
    p, r, f = precision_recall_f1(pred, gt)  # TP 2, 4 predicted, 3 GT
    assert (p, r) == pytest.approx((0.5, 2 / 3)) and f == pytest.approx(2 * 0.5 * (2 / 3) / (0.5 + 2 / 3))
    # nothing predicted: 0, not the official NaN
    assert precision_recall_f1(np.zeros(6, bool), gt) == (0.0, 0.0, 0.0)
    assert precision_recall_f1(pred, np.zeros(6, bool)) == (0.0, 0.0, 0.0)
    with pytest.raises(ValueError):
        precision_recall_f1(pred, gt[:3])


def test_median_counts_failures() -> None:
    assert median_or_inf([1.0, None, 3.0]) == 3.0
    assert median_or_inf([1.0, None, None]) == math.inf


# ----------------------------------------------------------------------------- runner pieces

def _rot(axis: np.ndarray, deg: float) -> np.ndarray:
    import cv2

    return cv2.Rodrigues(np.asarray(axis, np.float64) / np.linalg.norm(axis) * np.radians(deg))[0]


def test_gt_inlier_mask_on_synthetic_geometry() -> None:
    rng = np.random.default_rng(1)
    K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
    R, t = _rot([0.1, 1, 0], 10), np.array([1.0, 0.1, 0.2])
    X = np.c_[rng.uniform(-2, 2, (200, 2)), rng.uniform(4, 8, 200)]
    p0 = (X / X[:, 2:]) @ K.T
    X1 = X @ R.T + t
    p1 = (X1 / X1[:, 2:]) @ K.T
    p1[100:, :2] += rng.uniform(40, 80, (100, 2)) * rng.choice([-1, 1], (100, 2))  # gross outliers
    matches = np.c_[np.arange(200), np.arange(200)]
    cam = Camera(K)
    mask = gt_inlier_mask(p0[:, :2], p1[:, :2], matches, cam, cam, R, 3.7 * t)  # scale-free
    assert mask[:100].all() and mask[100:].mean() < 0.1
    # with a distorted camera, pixels made through the distortion are undistorted first
    import cv2

    dist = np.array([0.2, -0.1, 0.001, 0.002])
    q0 = cv2.projectPoints(X, np.zeros(3), np.zeros(3), K, dist)[0].reshape(-1, 2)
    q1 = cv2.projectPoints(X, cv2.Rodrigues(R)[0], t, K, dist)[0].reshape(-1, 2)
    dcam = Camera(K, dist)
    assert gt_inlier_mask(q0, q1, matches, dcam, dcam, R, t).all()
    assert gt_inlier_mask(q0, q1, matches, cam, cam, R, t).mean() < 1.0  # ignoring it is wrong


def test_parse_methods_and_select_pairs() -> None:
    assert parse_methods("magsac, RANSAC,magsac") == ["magsac", "ransac"]
    with pytest.raises(InputError, match="unknown method"):
        parse_methods("magsac,superglue")
    with pytest.raises(InputError):
        parse_methods(" , ")
    pairs = [PairInfo(f"s{i % 2}/a{i}.png", f"s{i % 2}/b{i}.png") for i in range(10)]
    assert [p.name0 for p in select_pairs(pairs, every=3)] == ["s0/a0.png", "s1/a3.png", "s0/a6.png", "s1/a9.png"]
    assert len(select_pairs(pairs, pair_filter=r"^s1/", every=2, max_pairs=2)) == 2
    assert all(p.name0.startswith("s1/") for p in select_pairs(pairs, pair_filter="^s1/"))
    for bad in (dict(every=0), dict(max_pairs=0), dict(pair_filter="(")):
        with pytest.raises(InputError):
            select_pairs(pairs, **bad)


def _fake_record(name: str, err: tuple[float | None, float | None], fail: str | None = None) -> dict:
    return {
        "name0": name, "name1": name + "b", "num_matches": 10, "gt_inliers": 4, "time_frontend": 0.1,
        "methods": {"magsac": {"err_R": err[0], "err_t": err[1], "num_inliers": 3, "time": 0.01,
                               "precision": 1.0, "recall": 0.75, "f1": 6 / 7, "failure": fail}},
    }


def test_report_round_trip_with_failures(tmp_path: Path) -> None:
    recs = [_fake_record("a", (1.0, 2.0)), _fake_record("b", (None, None), "too few"),
            _fake_record("c", (0.5, 9.0)), _fake_record("d", (None, None), "x")]
    settings = EvalSettings(methods=["magsac"])
    rep = build_report(recs, settings, {"pairs_file": "p.txt"})
    s = rep["methods"]["magsac"]
    assert s["failures"] == 2 and s["num_pairs"] == 4
    assert s["auc5"] == pytest.approx(pose_auc([2.0, 9.0, None, None])[0])
    assert s["map20"] == pytest.approx(pose_map([2.0, 9.0, None, None])[3])
    assert s["median_err_R"] == math.inf  # 2 of 4 failed: the median is a failure
    path = tmp_path / "sub" / "r.json"
    write_report(rep, path)
    text = path.read_text()
    assert "Infinity" not in text and "NaN" not in text  # strict JSON
    back = load_report(path)
    assert back["methods"]["magsac"] == s
    assert summarize_method(back["pairs"], "magsac") == s  # the per-pair list reproduces the table
    assert back["pairs"][1]["methods"]["magsac"]["err_R"] is None
    assert not list(path.parent.glob(".*tmp"))  # atomic write left no temp file
    with pytest.raises(InputError):
        load_report(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{\"version\": 99}")
    with pytest.raises(InputError):
        load_report(tmp_path / "bad.json")


def test_run_eval_rejects_pairs_without_gt(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no ground truth"):
        run_eval([PairInfo("a.png", "b.png")], tmp_path, EvalSettings(methods=["magsac"]), progress=False)
    with pytest.raises(InputError, match="no pairs"):
        run_eval([], tmp_path, EvalSettings(methods=["magsac"]), progress=False)


def test_distortion_is_read_from_the_folder(shared_data: Path) -> None:
    fox = shared_data / "fox_pseudo_gt"
    assert resolve_distortion(fox / "pairs_gt.txt", fox, None) == pytest.approx(
        [0.0578421, -0.0805099, -0.000980296, 0.00015575])
    kitti = shared_data / "kitti"
    assert resolve_distortion(kitti / "pairs_gt.txt", kitti, None) is None
    with pytest.raises(InputError):
        resolve_distortion(kitti / "pairs_gt.txt", kitti, kitti / "nope.txt")


def test_missing_image_is_a_recorded_failure(tmp_path: Path, shared_data: Path) -> None:
    good = read_pairs(shared_data / "kitti" / "pairs_gt.txt")[0]
    bad = PairInfo("missing0.png", good.name1, 0, 0, good.K0, good.K1, good.T_0to1)
    # Symlink the kitti folder so one name resolves and the other does not.
    (tmp_path / good.name1.split("/")[0]).symlink_to(shared_data / "kitti" / good.name1.split("/")[0])
    recs = run_eval([bad, good], tmp_path, EvalSettings(methods=["ratio+magsac"]), progress=False)
    assert len(recs) == 2
    assert recs[0]["failure"] and recs[0]["methods"]["ratio+magsac"]["err_R"] is None
    assert recs[1]["methods"]["ratio+magsac"]["err_R"] is not None
    assert summarize_method(recs, "ratio+magsac")["failures"] == 1


def test_classic_methods_on_real_pairs_and_workers_agree(shared_data: Path) -> None:
    """Two KITTI pairs end to end: sane numbers, and 2 worker processes give the same records."""
    root = shared_data / "kitti"
    pairs = read_pairs(root / "pairs_gt.txt")[:2]
    settings = EvalSettings(methods=[m for m in DEFAULT_METHODS if not m.startswith("vsformer")])
    recs = run_eval(pairs, root, settings, workers=1, progress=False)
    for r in recs:
        assert r["num_matches"] > 500 and r["gt_inliers"] > 100
        for m in ("magsac", "poselib", "ratio+magsac"):
            row = r["methods"][m]
            assert row["failure"] is None, row
            assert row["err_R"] < 2.0 and row["err_t"] < 10.0, (m, row)
            assert row["precision"] > 0.8 and 0.1 < row["recall"] <= 1.0
    rep = build_report(recs, settings)
    assert rep["methods"]["poselib"]["auc20"] > 0.5
    recs2 = run_eval(pairs, root, settings, workers=2, progress=False)

    def strip(rs):
        return [{k: v for k, v in r.items() if k != "time_frontend"}
                | {"methods": {m: {k: v for k, v in row.items() if k != "time"} for m, row in r["methods"].items()}}
                for r in rs]

    assert strip(recs2) == strip(recs)


class _ClassicPruner:
    """A stand-in pruner with the runtime interface: E from OpenCV on the normalised matches,
    scores from its epipolar distances. It exercises the vsformer plumbing (kept order, score
    order, inliers per input match) without network weights."""

    def __call__(self, xn, img0, img1):
        import cv2

        from vsmatch.geometry import epipolar_distance
        from vsmatch.runtime import PrunerOutput

        assert xn.dtype == np.float32 and xn.shape[1] == 4
        assert img0.shape == (3, 120, 160) and img1.shape == (3, 120, 160)
        x0, x1 = xn[:, :2].astype(np.float64), xn[:, 2:].astype(np.float64)
        E, _ = cv2.findEssentialMat(x0, x1, np.eye(3), method=cv2.USAC_MAGSAC, threshold=1e-3)
        E = E[:3]
        epi = epipolar_distance(x0, x1, E)
        scores = np.exp(-epi / 1e-5).astype(np.float32)
        kept = np.argsort(-scores, kind="stable")[: len(xn) // 4]
        return PrunerOutput(scores=scores, E=E, kept=kept.astype(np.int64), epi=epi)


def test_network_methods_run_through_the_pruner(shared_data: Path) -> None:
    root = shared_data / "kitti"
    pairs = read_pairs(root / "pairs_gt.txt")[:1]
    methods = ["vsformer", "vsformer+ransac", "vsformer+poselib"]
    recs = run_eval(pairs, root, EvalSettings(methods=methods), pruner=_ClassicPruner(), progress=False)
    for m in methods:
        row = recs[0]["methods"][m]
        assert row["failure"] is None, row
        assert row["err_R"] < 2.0 and row["err_t"] < 10.0, (m, row)
        assert 0 < row["num_inliers"] <= recs[0]["num_matches"] // (1 if m == "vsformer" else 4)
    with pytest.raises(InputError):
        run_eval(pairs, root, EvalSettings(methods=methods), pruner=_ClassicPruner(), workers=2)


@pytest.mark.parametrize("backend", ["torch", "onnx"])
def test_network_results_do_not_depend_on_workers(shared_data: Path, backend: str) -> None:
    """The shipped network on two KITTI pairs: 2 worker processes give the 1-process numbers
    exactly (torch's or onnxruntime's thread count is fixed by settings.threads, not by the
    worker count)."""
    root = shared_data / "kitti"
    pairs = read_pairs(root / "pairs_gt.txt")[:2]
    settings = EvalSettings(methods=["vsformer", "vsformer+magsac"], backend=backend)
    one = run_eval(pairs, root, settings, workers=1, progress=False)
    two = run_eval(pairs, root, settings, workers=2, progress=False)
    for a, b in zip(one, two):
        for m in settings.methods:
            ra, rb = a["methods"][m], b["methods"][m]
            assert ra["failure"] is None and ra["err_R"] is not None
            for k in ("err_R", "err_t", "num_inliers", "precision", "recall"):
                assert ra[k] == rb[k], (m, k, ra[k], rb[k])


def test_paired_auc_difference_cancels_what_both_share_and_brackets_the_gain():
    from vsmatch.evaluate import paired_auc_difference

    rng = np.random.default_rng(0)
    a = {"s1": list(rng.uniform(0, 10, 40)), "s2": list(rng.uniform(0, 10, 30))}
    same = paired_auc_difference(a, a, resamples=200)
    assert same["diff"] == same["lo"] == same["hi"] == 0.0 and same["wins"] == same["losses"] == 0
    # B halves every error: a sure gain, its interval above zero, every pair won.
    b = {k: [e / 2 for e in v] for k, v in a.items()}
    d = paired_auc_difference(a, b, resamples=200)
    want = np.mean([pose_auc(b[k], (5.0,))[0] - pose_auc(a[k], (5.0,))[0] for k in a])
    assert d["diff"] == pytest.approx(want) and 0 < d["lo"] <= d["diff"] <= d["hi"]
    assert d["wins"] == 70 and d["losses"] == 0 and type(d["wins"]) is int  # JSON-ready
    # Failures count (inf), and the pairs must match.
    assert paired_auc_difference({"s": [1.0, None]}, {"s": [1.0, 1.0]}, resamples=10)["wins"] == 1
    with pytest.raises(ValueError, match="pairs"):
        paired_auc_difference({"s": [1.0]}, {"s": [1.0, 2.0]})
    with pytest.raises(ValueError, match="sources"):
        paired_auc_difference({"s": [1.0]}, {"t": [1.0]})
    # Several runs of B (seeds): their mean AUC against A's, every run's pairs counted.
    worse = {k: [e * 2 for e in v] for k, v in a.items()}
    m = paired_auc_difference(a, [b, worse], resamples=200)
    want = np.mean([(pose_auc(b[k], (5.0,))[0] + pose_auc(worse[k], (5.0,))[0]) / 2
                    - pose_auc(a[k], (5.0,))[0] for k in a])
    assert m["diff"] == pytest.approx(want) and m["lo"] <= m["diff"] <= m["hi"] and m["runs"] == 2
    assert m["wins"] == 70 and m["losses"] == 70
    assert paired_auc_difference(a, [b], resamples=200) == d and d["runs"] == 1
    with pytest.raises(ValueError, match="pairs"):
        paired_auc_difference({"s": [1.0]}, [{"s": [1.0]}, {"s": [1.0, 2.0]}])


def test_summarize_paired_compares_two_methods_on_the_same_pairs(tmp_path):
    """training/summarize.py --paired A,B: B - A on the pairs both reports have, with its
    interval; a method against itself differs by exactly zero."""
    import importlib.util
    import json

    spec = importlib.util.spec_from_file_location(
        "summarize", Path(__file__).resolve().parent.parent / "training" / "summarize.py")
    summ = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(summ)
    rng = np.random.default_rng(1)
    for d, scale in (("a", 1.0), ("b", 0.5)):
        (tmp_path / d).mkdir()
        for src in summ.HELD_OUT:
            errs = rng.uniform(0, 8, 12) if d == "a" else [e * scale for e in json.loads(
                (tmp_path / "a" / f"{src}.errs").read_text())]
            if d == "a":
                (tmp_path / "a" / f"{src}.errs").write_text(json.dumps(list(errs)))
            pairs = [{"name0": f"{i}a", "name1": f"{i}b", "failure": None,
                      "methods": {"m": {"err_R": float(e), "err_t": 0.0, "failure": None}}}
                     for i, e in enumerate(errs)]
            summary = {"auc5": pose_auc(errs)[0], "auc10": 0.0, "auc20": 0.0, "time_per_pair": 0.1}
            (tmp_path / d / f"{src}.json").write_text(json.dumps(
                {"version": 1, "num_pairs": len(pairs), "methods": {"m": summary}, "pairs": pairs}))
    assert summ.main([str(tmp_path / "a"), str(tmp_path / "b"), "--paired", "m (a),m (b)"]) == 0
    got = json.loads((tmp_path / "b" / "summary.json").read_text())["paired"]["held-out mean"]
    assert got["diff"] > 0 and got["lo"] > 0 and got["wins"] == 36 and got["losses"] == 0
    per = json.loads((tmp_path / "b" / "summary.json").read_text())["paired"]
    assert [per[src]["wins"] for src in summ.HELD_OUT] == [12, 12, 12]  # each source alone too
    assert sum(per[src]["diff"] for src in summ.HELD_OUT) / 3 == pytest.approx(got["diff"])
    same = summ.paired({"m": {"s": {("x", "y"): 1.0}}}, "m", "m", ("s",))
    assert same["diff"] == 0.0 and same["wins"] == same["losses"] == 0
    with pytest.raises(SystemExit, match="no method"):
        summ.paired({"m": {}}, "m", "n", ("s",))
    # A leave-one-out report holds one source: only that source is paired (training/loso_unseen.sh).
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "kitti.json").write_text((tmp_path / "b" / "kitti.json").read_text())
    assert summ.main([str(tmp_path / "a"), str(tmp_path / "c"), "--paired", "m (a),m (c)"]) == 0
    one = json.loads((tmp_path / "c" / "summary.json").read_text())["paired"]
    assert list(one) == ["kitti"] and one["kitti"]["wins"] == 12
    with pytest.raises(SystemExit, match="no method 'n'"):
        summ.main([str(tmp_path / "a"), "--paired", "m,n"])
    # B as the mean of several runs (seeds): here b's errors twice, so exactly b's difference.
    assert summ.main([str(tmp_path / "a"), str(tmp_path / "b"), str(tmp_path / "c"),
                      "--paired", "m (a),m (b),m (b)"]) == 0
    two = json.loads((tmp_path / "c" / "summary.json").read_text())["paired"]
    assert two["held-out mean"]["diff"] == pytest.approx(got["diff"]) and two["held-out mean"]["runs"] == 2
    assert two["held-out mean"]["wins"] == 72 and two["held-out mean"]["b"] == ["m (b)", "m (b)"]
    with pytest.raises(SystemExit, match="needs A,B"):
        summ.main([str(tmp_path / "a"), "--paired", "m"])
