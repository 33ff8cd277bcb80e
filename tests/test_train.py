"""The training loop: a tiny run learns, resume is exact, DDP keeps replicas identical."""
from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from vsmatch.training.build import synth_one
from vsmatch.training.cache import PairCache, make_record, write_cache
from vsmatch.errors import InputError, WeightsError
from vsmatch.training.train import (DataStream, TrainConfig, collate, load_state, save_weights, solved_pose_error, train,
                           validate)

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def tiny_cache(tmp_path_factory) -> Path:
    """Two synthetic pairs cut to their first 96 correspondences (cheap steps)."""
    recs = []
    for i in range(2):
        r = synth_one(11, i)
        recs.append(make_record(r.xs[:96], r.R, r.t, r.K0, r.K1, r.img0, r.img1,
                                r.name0, r.name1, r.ratios[:96], r.mutual[:96]))
    return write_cache(tmp_path_factory.mktemp("tiny") / "tiny.h5", recs, source="test")


def _rows(path: Path) -> list[dict]:
    with path.open() as fh:
        return list(csv.DictReader(fh))


def _cfg(cache: Path, out: Path, **kw) -> TrainConfig:
    base = dict(data=[str(cache)], out=str(out), steps=4, batch=2, num_points=None,
                save_every=100, threads=1, essential_warmup=2, log_every=100)
    base.update(kw)
    return TrainConfig(**base)


def test_tiny_run_lowers_the_loss(tiny_cache, tmp_path):
    cfg = _cfg(tiny_cache, tmp_path / "run", steps=8, lr=1e-3, essential_warmup=100,
               val=[str(tiny_cache)], val_every=8, val_pairs=2)
    summary = train(cfg)
    rows = _rows(tmp_path / "run" / "log.csv")
    cls = [float(r["cls"]) for r in rows]
    assert len(rows) == 8 and summary["step"] == 8
    assert np.mean(cls[-2:]) < 0.9 * cls[0], cls
    assert (tmp_path / "run" / "best.safetensors").is_file()
    val = _rows(tmp_path / "run" / "val.csv")
    assert {r["source"] for r in val} == {"tiny", "mean"}
    # The weights load with the model helper's loader.
    from vsmatch.model import load

    net = load(tmp_path / "run" / "last.safetensors")
    st = load_state(tmp_path / "run" / "state.pt")
    assert all(torch.equal(net.state_dict()[k], v) for k, v in st["model"].items())


def test_resume_is_exact(tiny_cache, tmp_path):
    """2 steps + resume 2 steps == 4 steps straight, bit for bit (essential loss switching on
    in between, so the step counter is restored too)."""
    train(_cfg(tiny_cache, tmp_path / "a", steps=4))
    train(_cfg(tiny_cache, tmp_path / "b", steps=2))
    train(_cfg(tiny_cache, tmp_path / "b", steps=4), resume=True)
    a, b = load_state(tmp_path / "a" / "state.pt"), load_state(tmp_path / "b" / "state.pt")
    assert a["step"] == b["step"] == 4
    assert a["model"].keys() == b["model"].keys()
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    for k, s in a["optimizer"]["state"].items():
        for name in ("exp_avg", "exp_avg_sq", "step"):
            assert torch.equal(s[name], b["optimizer"]["state"][k][name])
    ra, rb = _rows(tmp_path / "a" / "log.csv"), _rows(tmp_path / "b" / "log.csv")
    assert [r["total"] for r in ra] == [r["total"] for r in rb]
    assert [r["ess_on"] for r in ra] == ["0", "0", "1", "1"]
    assert torch.equal(a["rng"]["torch"], b["rng"]["torch"])


def test_ema_writes_the_moving_average_and_resumes_exactly(tiny_cache, tmp_path):
    """ema > 0: last.safetensors holds the average of the weights of every step (decay d per
    step, starting from the first weights), not the raw weights, and 2 + 2 steps == 4."""
    from vsmatch.model import load

    d = 0.5
    train(_cfg(tiny_cache, tmp_path / "raw1", steps=1, lr=1e-3))
    train(_cfg(tiny_cache, tmp_path / "raw2", steps=2, lr=1e-3))
    train(_cfg(tiny_cache, tmp_path / "ema", steps=2, lr=1e-3, ema=d))
    start = _cfg(tiny_cache, tmp_path / "s", steps=0)
    from vsmatch.training.train import Trainer

    w0 = Trainer(start).net.state_dict()
    w1 = load_state(tmp_path / "raw1" / "state.pt")["model"]
    w2 = load_state(tmp_path / "raw2" / "state.pt")["model"]
    avg = load(tmp_path / "ema" / "last.safetensors").state_dict()
    raw = load_state(tmp_path / "ema" / "state.pt")["model"]
    name = next(k for k, v in w0.items() if v.is_floating_point() and not torch.equal(w1[k], w2[k]))
    want = d * (d * w0[name] + (1 - d) * w1[name]) + (1 - d) * w2[name]
    assert torch.allclose(avg[name], want, atol=1e-6)
    assert torch.equal(raw[name], w2[name]) and not torch.allclose(avg[name], raw[name])
    # resume carries the average on
    train(_cfg(tiny_cache, tmp_path / "a", steps=4, ema=d))
    train(_cfg(tiny_cache, tmp_path / "b", steps=2, ema=d))
    train(_cfg(tiny_cache, tmp_path / "b", steps=4, ema=d), resume=True)
    a, b = (load(tmp_path / x / "last.safetensors").state_dict() for x in "ab")
    assert all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(InputError, match="ema"):
        train(_cfg(tiny_cache, tmp_path / "bad", ema=1.0))


def test_data_stream_order_and_collate():
    class Fake:
        def __init__(self, sizes):
            self.sizes = sizes

        def __len__(self):
            return len(self.sizes)

    s = DataStream.__new__(DataStream)
    s.index = np.arange(10)
    s.seed = 3
    s._perm = None
    seen = [i for step in range(5) for i in s.batch_indices(step, 2)]
    assert sorted(seen) == list(range(10))  # one epoch = every pair once
    # Two ranks split each global batch without overlap.
    r0, r1 = s.batch_indices(0, 2, 0, 2), s.batch_indices(0, 2, 1, 2)
    assert not set(r0) & set(r1) and r0 == seen[:2]
    rng = np.random.default_rng(0)
    items = [{"xs": np.random.rand(n, 4).astype(np.float32), "ys": np.random.rand(n).astype(np.float32),
              "virt": np.zeros((400, 4), np.float32), "img0": np.zeros((3, 120, 160), np.float32),
              "img1": np.zeros((3, 120, 160), np.float32)} for n in (50, 70)]
    b = collate(items, None, rng)
    assert b["x"].shape == (2, 1, 50, 4) and b["y"].shape == (2, 50) and b["virt"].shape == (2, 400, 4)
    np.testing.assert_array_equal(b["x"][0, 0].numpy(), items[0]["xs"])  # the smallest is untouched
    b = collate(items, 30, rng)
    assert b["x"].shape == (2, 1, 30, 4)
    # Subsampled rows are rows of the pair, with their own labels.
    row = b["x"][1, 0, 0].numpy()
    j = int(np.where((items[1]["xs"] == row).all(1))[0][0])
    assert b["y"][1, 0].item() == items[1]["ys"][j]


def test_validate_reports_auc_per_source(tiny_cache):
    from vsmatch.model import VSFormer

    torch.manual_seed(0)
    res = validate(VSFormer(), [PairCache.open(tiny_cache)], max_pairs=2)
    assert set(res) == {"tiny", "mean"}
    assert 0.0 <= res["tiny"]["auc5"] <= 1.0 and res["tiny"]["pairs"] == 2


def test_solved_pose_error_counts_a_failed_solve_as_inf():
    """What validation and e_diagnosis score a pair by: the error of the solved pose, inf when the
    solve raises (no E, no cheirality, singular) or gives a non-finite pose."""
    from vsmatch.errors import DegenerateGeometryError

    a = 0.1
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    it = {"R": R, "t": np.array([1.0, 0.0, 0.0])}
    assert solved_pose_error(lambda: (R, np.array([2.0, 0.0, 0.0])), it) == pytest.approx(0.0, abs=1e-5)
    assert solved_pose_error(lambda: (np.eye(3), it["t"]), it) == pytest.approx(np.degrees(a), rel=1e-4)
    for exc in (DegenerateGeometryError("no cheirality"), np.linalg.LinAlgError("no E")):
        def fail(exc=exc):
            raise exc
        assert solved_pose_error(fail, it) == float("inf")
    assert solved_pose_error(lambda: (R, np.array([np.nan, 0.0, 0.0])), it) == float("inf")


def test_ddp_two_processes_gloo_identical_weights(tiny_cache, tmp_path):
    """torchrun with 2 CPU processes (gloo) for 2 steps: both ranks end with the same weights."""
    env = dict(os.environ, OMP_NUM_THREADS="1",
               PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
           "--master_port", str(29500 + os.getpid() % 1000), "-m", "vsmatch.cli", "train",
           "--data", str(tiny_cache), "--out", str(out), "--steps", "2", "--batch", "1",
           "--threads", "1", "--save-every", "1", "--essential-warmup", "1"]
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600, cwd=REPO)
    assert p.returncode == 0, p.stderr[-3000:]
    info = json.loads((out / "ddp_ranks.json").read_text())
    assert info["world_size"] == 2 and len(info["digests"]) == 2 and info["in_sync"], info
    st = load_state(out / "state.pt")
    assert st["step"] == 2
    # The global batch is 2 (1 per rank): lr follows the official rule for it.
    assert float(_rows(out / "log.csv")[0]["lr"]) == pytest.approx(1e-3 * 2 / 32)


def test_max_minutes_stops_and_saves_a_resumable_state(tiny_cache, tmp_path):
    s = train(_cfg(tiny_cache, tmp_path / "t", steps=50, max_minutes=1e-6))
    assert s["step"] == 1
    assert load_state(tmp_path / "t" / "state.pt")["step"] == 1
    s = train(_cfg(tiny_cache, tmp_path / "t", steps=2), resume=True)
    assert s["step"] == 2 and len(_rows(tmp_path / "t" / "log.csv")) == 2


def test_side_input_run_from_init_weights_and_snapshot_resume(tiny_cache, tmp_path):
    """--init + side inputs: step 0 is the init network's function; the compact snapshot
    (weights + step, no Adam moments) resumes with a linear lr warm-up."""
    from safetensors import safe_open

    from vsmatch.model import VSFormer, VSFormerConfig, load

    torch.manual_seed(5)
    init = save_weights(VSFormer(VSFormerConfig()), tmp_path / "init.safetensors")
    cfg = _cfg(tiny_cache, tmp_path / "a", steps=2, side_inputs=["ratio", "mutual"], init=str(init),
               lr=1e-3, lr_warmup=4, val=[str(tiny_cache)], val_every=2, val_pairs=2,
               select="kept_poselib")
    train(cfg)
    net = load(tmp_path / "a" / "last.safetensors")
    assert net.config.side_inputs == ("ratio", "mutual")
    snap = tmp_path / "a" / "snapshot.safetensors"
    with safe_open(str(snap), "pt") as fh:
        meta = fh.metadata()
        assert meta["format"] == "vsmatch.train-snapshot" and meta["step"] == "2"
    val = _rows(tmp_path / "a" / "val.csv")
    assert {"kp_auc5", "auc5"} <= set(val[0]) and float(val[-1]["kp_auc5"]) >= 0
    # Resume in a new folder from the snapshot: steps continue at 2 with lr ramping 1/4, 2/4.
    cfg_b = _cfg(tiny_cache, tmp_path / "b", steps=4, side_inputs=["ratio", "mutual"], lr=1e-3, lr_warmup=4)
    summary = train(cfg_b, resume=True, resume_from=str(snap))
    rows = _rows(tmp_path / "b" / "log.csv")
    assert summary["step"] == 4 and [int(r["step"]) for r in rows] == [3, 4]
    assert [float(r["lr"]) for r in rows] == pytest.approx([2.5e-4, 5e-4])
    st = load_state(tmp_path / "b" / "state.pt")
    assert st["lr_warm_from"] == 2
    with pytest.raises(InputError, match="not a training snapshot"):
        train(_cfg(tiny_cache, tmp_path / "c", steps=3), resume_from=str(init))
    # Fine-tuning side-input weights needs no --side-inputs: the run takes the init's; asking
    # for none explicitly would drop their columns, which is refused.
    tuned = _cfg(tiny_cache, tmp_path / "e", steps=1, init=str(tmp_path / "a" / "last.safetensors"))
    train(tuned)
    assert load(tmp_path / "e" / "last.safetensors").config.side_inputs == ("ratio", "mutual")
    with pytest.raises(WeightsError, match="dropping"):
        train(_cfg(tiny_cache, tmp_path / "f", steps=1, side_inputs=[], init=tuned.init))
    # A snapshot stored as float16 (weights_tools half: how the shipped weights are kept) is
    # still one: the run goes on from its step, in float32.
    from weights_tools.convert import half_file

    half = tmp_path / "snapshot16.safetensors"
    assert half_file(snap, half)["format"] == "vsmatch.train-snapshot"
    summary = train(_cfg(tiny_cache, tmp_path / "d", steps=3, side_inputs=["ratio", "mutual"], lr=1e-3,
                         lr_warmup=4), resume_from=str(half))
    assert summary["step"] == 3 and [int(r["step"]) for r in _rows(tmp_path / "d" / "log.csv")] == [3]
    assert next(load(tmp_path / "d" / "last.safetensors").parameters()).dtype == torch.float32


def test_lr_warms_up_from_init_weights_when_asked(tiny_cache, tmp_path):
    """init_warmup (adapt --lr-warmup): the lr ramps over lr_warmup steps from trained weights;
    without it the run starts at the full rate, as the recipe does."""
    from vsmatch.model import VSFormer, VSFormerConfig

    torch.manual_seed(6)
    init = str(save_weights(VSFormer(VSFormerConfig()), tmp_path / "init.safetensors"))
    train(_cfg(tiny_cache, tmp_path / "w", steps=2, init=init, lr=1e-3, lr_warmup=4, init_warmup=True))
    assert [float(r["lr"]) for r in _rows(tmp_path / "w" / "log.csv")] == pytest.approx([2.5e-4, 5e-4])
    train(_cfg(tiny_cache, tmp_path / "n", steps=2, init=init, lr=1e-3, lr_warmup=4))
    assert [float(r["lr"]) for r in _rows(tmp_path / "n" / "log.csv")] == pytest.approx([1e-3, 1e-3])


def test_cosine_schedule_and_essential_weight_in_a_run(tiny_cache, tmp_path):
    """--lr-schedule cosine: the lr of optimiser step s is lr * (1 + cos(pi s / steps)) / 2,
    a pure function of the step (so a resumed run follows the same curve);
    --essential-weight reaches the loss."""
    from vsmatch.training.train import Trainer, scheduled_lr

    assert scheduled_lr(1e-3, 0, 4, "cosine") == pytest.approx(1e-3)
    assert scheduled_lr(1e-3, 2, 4, "cosine") == pytest.approx(5e-4)
    assert scheduled_lr(1e-3, 4, 4, "cosine") == pytest.approx(0.0)
    assert scheduled_lr(1e-3, 3, 4, "constant") == 1e-3
    cfg = _cfg(tiny_cache, tmp_path / "cos", steps=4, lr=1e-3, lr_schedule="cosine",
               essential_weight=2.0, essential_warmup=0)
    assert Trainer(cfg).loss_fn.cfg.loss_essential == 2.0
    train(cfg)
    rows = _rows(tmp_path / "cos" / "log.csv")  # row k logs step k + 1 with the lr it used
    want = [1e-3 * 0.5 * (1 + np.cos(np.pi * s / 4)) for s in range(4)]
    assert [float(r["lr"]) for r in rows] == pytest.approx(want)
    with pytest.raises(InputError, match="schedule"):
        Trainer(_cfg(tiny_cache, tmp_path / "bad", lr_schedule="step"))


def test_label_px_sets_each_pairs_threshold_from_its_focal_length(tiny_cache, tmp_path):
    """--label-px P: each pair's labels are d < (P / f)^2 (its own K), passed to the loss as th;
    a source without intrinsics is refused with a clear error, not a wrong threshold."""
    from vsmatch.training.cache import PairCache
    from vsmatch.training.loss import label_threshold

    cache = PairCache.open(tiny_cache)
    items = [cache[0], cache[1]]
    b = collate(items, None, np.random.default_rng(0), label_px=2.0)
    want = [label_threshold(it["K0"], it["K1"], 2.0) for it in items]
    assert b["th"].tolist() == pytest.approx(want, rel=1e-12)
    f = 0.25 * (items[0]["K0"][0, 0] + items[0]["K0"][1, 1] + items[0]["K1"][0, 0] + items[0]["K1"][1, 1])
    assert want[0] == pytest.approx((2.0 / f) ** 2)
    assert "th" not in collate(items, None, np.random.default_rng(0))  # official default: 1e-4
    bare = [{k: v for k, v in it.items() if k not in ("K0", "K1")} for it in items]
    with pytest.raises(InputError, match="intrinsics"):
        collate(bare, None, np.random.default_rng(0), label_px=2.0)
    # In a run: the same first batch, a different classification loss than the official labels.
    train(_cfg(tiny_cache, tmp_path / "px", steps=1, label_px=2.0))
    train(_cfg(tiny_cache, tmp_path / "off", steps=1))
    px, off = _rows(tmp_path / "px" / "log.csv")[0], _rows(tmp_path / "off" / "log.csv")[0]
    assert px["ess"] == off["ess"] and px["cls"] != off["cls"]


def test_compare_tool_pairs_two_weights_on_the_same_validation_pairs(tiny_cache, tmp_path):
    """training/compare.py: per-pair errors of each weights file (kept in --errors-dir), the
    second compared with the first; a file against itself differs by exactly zero."""
    import importlib.util
    import json

    from vsmatch.model import VSFormer

    spec = importlib.util.spec_from_file_location("compare", REPO / "training" / "compare.py")
    compare = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(compare)
    torch.manual_seed(0)
    a = save_weights(VSFormer().eval(), tmp_path / "a.safetensors")
    torch.manual_seed(1)
    b = save_weights(VSFormer().eval(), tmp_path / "b.safetensors")
    import contextlib
    import io

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert compare.main([str(a), str(a), str(b), "--val", str(tiny_cache),
                             "--errors-dir", str(tmp_path / "errs"), "--resamples", "20"]) == 0
    rows = json.loads(out.getvalue().strip().splitlines()[-1])["compare"]
    assert [r["weights"] for r in rows] == [str(a), str(a), str(b)]
    same = rows[1]["kept_poselib"]["vs_first"]
    assert same["diff"] == same["lo"] == same["hi"] == 0.0
    assert "vs_first" in rows[2]["e_hat"] and "vs_first" not in rows[0]["e_hat"]
    assert len(list((tmp_path / "errs").glob("*.json"))) == 2  # one file of errors per weights file


def test_e_diagnosis_reports_where_the_eight_point_weight_goes(tiny_cache, tmp_path):
    """training/e_diagnosis.py on exact correspondences (60 of 100 correct): the eight-point on
    every labelled match recovers the pose; the rest is well-formed for an untrained network."""
    import importlib.util

    from vsmatch.training.cache import PairCache
    from vsmatch.model import VSFormer

    rng = np.random.default_rng(4)
    r0 = synth_one(11, 0)
    recs = []
    for _ in range(2):
        A = rng.normal(size=(3, 3))
        R = np.linalg.qr(A)[0] * np.sign(np.linalg.det(np.linalg.qr(A)[0]))
        t = rng.normal(size=3)
        X = np.c_[rng.uniform(-2, 2, (100, 2)), rng.uniform(4, 8, 100)]
        X2 = X @ R.T + t
        x1, x2 = X[:, :2] / X[:, 2:], X2[:, :2] / X2[:, 2:]
        x2[60:] = x2[60:][rng.permutation(40)] + rng.normal(0, 0.2, (40, 2))
        recs.append(make_record(np.c_[x1, x2], R, t, r0.K0, r0.K1, r0.img0, r0.img1))
    exact = write_cache(tmp_path / "exact.h5", recs, source="test")

    spec = importlib.util.spec_from_file_location("e_diagnosis", REPO / "training" / "e_diagnosis.py")
    diag = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(diag)
    torch.manual_seed(0)
    r = diag.diagnose(VSFormer().eval(), PairCache.open(exact), px=2.0)
    assert r["pairs"] == 2 and 0.0 <= r["weight_within_px"] <= 1.0
    assert r["all_labelled_err"] < 1.0  # exact labels: the plain eight-point is right
    assert r["e_hat_err"] >= 0 and r["equal_weights_on_good_err"] >= 0
    k = diag.diagnose_kept(VSFormer().eval(), PairCache.open(exact), px=2.0)
    assert k["pairs"] == 2 and k["kept"] == 25  # N // 4 of 100
    assert k["correct_in_kept"] <= k["kept"] and 0.0 <= k["recall"] <= 1.0
    assert k["auc5_all_correct"] > 80.0  # PoseLib on the 60 exact matches


def test_virtual_points_over_the_matches_box(tiny_cache, tmp_path):
    """--virtual-points matches: the essential loss's 400 points on a 20x20 grid over the box of
    the pair's correspondences, on its true geometry; the box (-1,-1,1,1) is the official grid."""
    from vsmatch.training.cache import PairCache, epipolar_distance_np, matches_extent, virtual_points
    from vsmatch.training.train import Trainer

    it = PairCache.open(tiny_cache)[0]
    np.testing.assert_allclose(virtual_points(it["E"], (-1, -1, 1, 1)), virtual_points(it["E"]), atol=1e-6)
    x0, y0, x1, y1 = matches_extent(it["xs"])
    both = np.r_[it["xs"][:, :2], it["xs"][:, 2:]]
    assert (x0, y0, x1, y1) == pytest.approx((*both.min(0), *both.max(0)), abs=1e-6)
    b = collate([it], None, np.random.default_rng(0), virtual="matches")
    v = b["virt"][0].numpy().astype(np.float64)
    assert epipolar_distance_np(v, it["E"]).max() < 1e-9  # on the ground-truth geometry
    span = max(x1 - x0, y1 - y0)
    assert v[:, 0].min() > x0 - 0.1 * span and v[:, 0].max() < x1 + 0.1 * span  # over the box
    assert np.abs(v - it["virt"]).max() > 1e-3  # not the stored official grid
    np.testing.assert_array_equal(collate([it], None, np.random.default_rng(0))["virt"][0].numpy(), it["virt"])
    with pytest.raises(InputError, match="virtual"):
        Trainer(_cfg(tiny_cache, tmp_path / "bad", virtual_points="image"))
    train(_cfg(tiny_cache, tmp_path / "m", steps=1, virtual_points="matches", essential_warmup=0))
    train(_cfg(tiny_cache, tmp_path / "o", steps=1, essential_warmup=0))
    assert _rows(tmp_path / "m" / "log.csv")[0]["ess"] != _rows(tmp_path / "o" / "log.csv")[0]["ess"]
