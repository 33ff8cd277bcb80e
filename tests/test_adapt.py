"""``vsmatch adapt`` end to end on 8 real photos (Strecha entry-P10 at 640 px, 0.3 minutes of
fine-tuning), its resume, the adapted weights in ``pair`` and ``export-onnx``, bad input; and
unit tests of the pair selection, the held-out draw and the replay mix."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import REPO_ROOT, run_cli, sigint_as_at_a_terminal
from vsmatch.adapt import finetune, pairs, report

ENTRY = "strecha/entry-P10/images"
K_LINE = "1379.74 1382.08 760.095 503.155\n"  # entry-P10's K at 1536 x 1024 (cameras.txt)
NAMES = [f"{i:04d}.jpg" for i in range(8)]
ARGS = ("--max-size", "640", "--minutes", "0.3", "--replay", "synth:1", "--holdout", "0.3")


def link_images(src: Path, dest: Path, names: list[str]) -> Path:
    dest.mkdir(parents=True, exist_ok=True)
    for n in names:
        (dest / n).symlink_to(src / n)
    return dest


def start_cli(*args: object) -> subprocess.Popen:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.Popen([sys.executable, "-m", "vsmatch.cli", *map(str, args)], cwd=str(REPO_ROOT),
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True,
                            preexec_fn=sigint_as_at_a_terminal)


@pytest.fixture(scope="module")
def adapted(shared_data, tmp_path_factory):
    """One adaptation run three times: Ctrl-C (SIGINT) once fine-tuning has saved its first
    state, a rerun that finishes, and a rerun that finds everything done."""
    root = tmp_path_factory.mktemp("adapt")
    photos = link_images(shared_data / ENTRY, root / "photos", NAMES)
    k = root / "K.txt"
    k.write_text(K_LINE)
    out = root / "out"
    args = ("adapt", photos, "--out", out, "--K", k, *ARGS)
    proc = start_cli(*args)
    interrupted = False
    try:
        t_end = time.monotonic() + 600
        while time.monotonic() < t_end and proc.poll() is None:
            if (out / "train" / "state.pt").is_file():
                os.killpg(proc.pid, signal.SIGINT)
                interrupted = True
                break
            time.sleep(0.05)
        _, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=60)
    cut = {"returncode": proc.returncode, "stderr": err, "interrupted": interrupted,
           "state": _state_step(out)}
    first = run_cli(*args)
    assert first.returncode == 0, first.stderr
    timings = json.loads((out / "timings.json").read_text())
    second = run_cli(*args)
    return {"root": root, "photos": photos, "out": out, "K": k, "cut": cut, "first": first,
            "second": second, "timings": timings, "args": args}


def _state_step(out: Path) -> int | None:
    import torch

    p = out / "train" / "state.pt"
    return int(torch.load(p, map_location="cpu", weights_only=True)["step"]) if p.is_file() else None


def _pairs(path: Path) -> list[list[str]]:
    return [line.split() for line in path.read_text().splitlines() if line.strip()]


def test_reconstruction_registers_the_photos(adapted):
    rep = json.loads((adapted["out"] / "report.json").read_text())
    assert rep["reconstruction"]["num_images"] == 8
    assert rep["reconstruction"]["num_registered"] >= 7
    assert rep["reconstruction"]["method"] == "ratio+poselib"
    summary = json.loads((adapted["out"] / "reconstruction" / "summary.json").read_text())
    assert rep["settings"]["min_inliers"] == summary["settings"]["min_inliers"] == 100


def test_pseudo_ground_truth_agrees_with_the_real_one(adapted, shared_data):
    from vsmatch.pairs import read_pairs
    from vsmatch.geometry import rotation_error_deg, translation_error_deg

    gt = {(p.name0.split("/")[-1], p.name1.split("/")[-1]): p
          for p in read_pairs(shared_data / "strecha" / "pairs_gt.txt") if p.name0.startswith("entry-P10/")}
    rot, direction = [], []
    for split in ("train", "val"):
        for p in read_pairs(adapted["out"] / "pairs" / f"{split}_pairs.txt"):
            g = gt.get((p.name0, p.name1))
            if g is None:
                continue
            rot.append(rotation_error_deg(p.R, g.R))
            direction.append(translation_error_deg(p.t, g.t))
            # OpenCV pixels (COLMAP's principal point minus 0.5), the K that --K gave
            np.testing.assert_allclose(p.K0, g.K0, atol=1e-6)
    assert len(rot) >= 5, "too few pairs shared with pairs_gt.txt to compare"
    assert max(rot) < 1.0, rot
    assert max(direction) < 3.0, direction


def test_held_out_images_never_train(adapted):
    out = adapted["out"]
    stats = json.loads((out / "pairs" / "pairs.json").read_text())
    held = set(stats["held_out"])
    assert len(held) == round(0.3 * len(stats["registered"]))
    train = _pairs(out / "pairs" / "train_pairs.txt")
    val = _pairs(out / "pairs" / "val_pairs.txt")
    assert train and val
    assert not any(t[0] in held or t[1] in held for t in train)
    assert all(v[0] in held and v[1] in held for v in val)
    for c in stats["pairs"]:  # every kept pair passes the rules
        if c["split"]:
            cap = pairs.MAX_TRAIN_ROTATION_DEG if c["split"] == "train" else pairs.MAX_ROTATION_DEG
            assert c["covisible"] >= pairs.MIN_COVISIBLE and c["rotation_deg"] <= cap
            assert c["triangulation_deg"] >= pairs.MIN_TRIANGULATION_DEG


def test_weights_are_float16_and_load(adapted):
    from safetensors import safe_open

    from vsmatch.model import load

    w = adapted["out"] / "weights.safetensors"
    with safe_open(str(w), framework="pt") as fh:
        dtypes = {fh.get_tensor(k).dtype for k in fh.keys()}
        meta = fh.metadata()
    import torch

    assert torch.float16 in dtypes
    assert meta["source"] == "fine-tuned by vsmatch adapt" and "held_out" in meta
    net = load(w)
    assert net.config.side_inputs == load("default").config.side_inputs


def test_report_has_every_figure(adapted):
    out = adapted["out"]
    rep = json.loads((out / "report.json").read_text())
    for key in ("reconstruction", "pairs", "training", "evaluation", "timings_s", "weights", "settings"):
        assert key in rep
    assert set(rep["timings_s"]) >= {"reconstruct", "pairs", "evaluate before", "fine-tune", "evaluate after"}
    assert set(rep["cpu_s"]) == set(rep["timings_s"])
    assert rep["training"]["steps"] >= 1 and rep["training"]["batch"] == 4
    assert rep["training"]["num_points"] == 1000
    ev = rep["evaluation"]
    assert ev["num_pairs"] == rep["pairs"]["val_pairs"] >= 1
    for m in ("vsformer+poselib (start weights)", "vsformer+poselib (adapted weights)", "ratio+poselib",
              "poselib", "magsac", "ratio+magsac"):
        assert set(ev["auc"][m]) == {"auc5", "auc10", "auc20"}
    for name in ("adapted - start", "adapted - ratio+poselib"):
        d = ev["paired"][name]["auc5"]
        assert d["lo"] <= d["diff"] <= d["hi"]
    md = (out / "report.md").read_text()
    assert "AUC@5" in md and "registered" in md
    assert ev["verdict"] == report.verdict(ev) and f"Verdict: {ev['verdict']['verdict']}" in md
    warned = f"warning: {ev['verdict']['says']}" in adapted["second"].stderr
    assert warned == (ev["verdict"]["verdict"] != "better")  # on the console unless better


def _evaluation(n, start, adapted, lo, diff, hi):
    a = {"vsformer+poselib (start weights)": {"auc5": start},
         "vsformer+poselib (adapted weights)": {"auc5": adapted}}
    return {"num_pairs": n, "auc": a, "paired": {"adapted - start": {"auc5": {"lo": lo, "diff": diff, "hi": hi}}}}


def test_verdict_reads_the_interval_and_the_count():
    assert report.verdict(_evaluation(3, 0.9, 0.95, 0.01, 0.05, 0.1))["verdict"] == "too few pairs"
    assert report.verdict(_evaluation(40, 0.8, 0.85, 0.01, 0.05, 0.1))["verdict"] == "better"
    v = report.verdict(_evaluation(40, 0.8, 0.78, -0.05, -0.02, 0.01))
    assert v["verdict"] == "not better" and "keep the start weights" in v["says"] and "78.0 against 80.0" in v["says"]
    assert report.verdict(_evaluation(40, 0.8, 0.82, -0.01, 0.02, 0.05))["verdict"] == "unclear"


def test_ctrl_c_saves_the_training_state_and_a_rerun_continues(adapted):
    cut = adapted["cut"]
    assert cut["interrupted"], "the run ended before fine-tuning saved a state"
    assert cut["returncode"] == 130, cut["stderr"]
    last = cut["stderr"].strip().splitlines()[-1]
    assert last.startswith("error: ") and "rerun the same command" in last, cut["stderr"]
    assert "Traceback" not in cut["stderr"]
    r = adapted["first"].stderr
    for stage in ("reconstruct", "pairs", "evaluate before"):
        assert f"{stage}: done before, kept" in r, r
    assert "fine-tune: done before" not in r
    rep = json.loads((adapted["out"] / "report.json").read_text())
    assert rep["training"]["steps"] >= cut["state"] >= 0


def test_rerun_resumes_every_stage(adapted):
    r = adapted["second"]
    assert r.returncode == 0, r.stderr
    for stage in ("reconstruct", "pairs", "evaluate before", "fine-tune", "evaluate after"):
        assert f"{stage}: done before, kept" in r.stderr, r.stderr
    assert json.loads((adapted["out"] / "timings.json").read_text()) == adapted["timings"]


def test_other_settings_in_the_same_folder_are_refused(adapted):
    args = list(adapted["args"])
    args[args.index("0.3", args.index("--holdout"))] = "0.4"
    r = run_cli(*args)
    assert r.returncode == 2
    assert r.stderr.strip().startswith("error: ") and "holdout" in r.stderr and "Traceback" not in r.stderr


def test_adapted_weights_work_in_pair(adapted, tmp_path):
    w = adapted["out"] / "weights.safetensors"
    photos = adapted["photos"]
    r = run_cli("pair", photos / "0000.jpg", photos / "0001.jpg", "--K", adapted["K"], "--weights", w,
                "--max-size", "640", "--json", tmp_path / "p.json", "-q")
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "p.json").read_text())["num_inliers"] > 50


@pytest.mark.slow
def test_adapted_weights_export_to_onnx(adapted, tmp_path):
    """slow: the ONNX export alone takes minutes of one core."""
    w = adapted["out"] / "weights.safetensors"
    r = run_cli("export-onnx", "--weights", w, "--out", tmp_path / "a.onnx", "--check-sizes", "600", "-q")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "a.onnx").stat().st_size > 1_000_000


@pytest.mark.parametrize("case", ["one_photo", "unreadable", "bad_weights", "too_few_registered",
                                  "min_inliers_too_high", "min_inliers_zero", "train_rotation_zero",
                                  "lr_warmup_negative"])
def test_bad_input_is_one_line(case, tmp_path, shared_data):
    photos = tmp_path / "photos"
    extra: list[str] = []
    want = 2
    if case == "one_photo":
        link_images(shared_data / ENTRY, photos, ["0000.jpg"])
    elif case == "unreadable":
        photos.mkdir()
        for i in range(5):
            (photos / f"{i}.jpg").write_bytes(b"not a photo")
        want = 3
    elif case == "too_few_registered":  # 3 photos and a broken file: a model of 3 < 4
        link_images(shared_data / ENTRY, photos, NAMES[:3])
        (photos / "broken.jpg").write_bytes(b"not a photo")
        extra = ["--K", tmp_path / "K.txt", "--minutes", "0.1"]
        (tmp_path / "K.txt").write_text(K_LINE)
        want = 3
    elif case.startswith("min_inliers"):  # no pair of entry-P10 has 5000 inliers of 2000 matches
        link_images(shared_data / ENTRY, photos, NAMES[:4])
        extra = ["--min-inliers", "5000" if case.endswith("high") else "0"]
        want = 3 if case.endswith("high") else 2
    elif case in ("train_rotation_zero", "lr_warmup_negative"):
        link_images(shared_data / ENTRY, photos, NAMES[:4])
        extra = ["--max-train-rotation", "0"] if case.startswith("train") else ["--lr-warmup", "-1"]
    else:
        link_images(shared_data / ENTRY, photos, NAMES[:4])
        (tmp_path / "w.safetensors").write_bytes(b"garbage")
        extra = ["--weights", tmp_path / "w.safetensors"]
    r = run_cli("adapt", photos, "--out", tmp_path / "out", "--max-size", "640", *extra, "-q")
    assert r.returncode == want, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in r.stderr, r.stderr
    if want == 2:  # refused before any work: no output folder left behind
        assert not (tmp_path / "out").exists()
    named = {"min_inliers_too_high": "--min-inliers", "min_inliers_zero": "--min-inliers",
             "train_rotation_zero": "--max-train-rotation", "lr_warmup_negative": "--lr-warmup"}
    if case in named:  # the line names the option to change
        assert named[case] in lines[0], lines[0]


def test_a_setting_added_later_reads_as_its_default(tmp_path):
    """A folder made before ``min_inliers`` existed resumes at the default and refuses another."""
    from dataclasses import asdict

    from vsmatch.adapt.run import VERSION, AdaptSettings, _check_settings
    from vsmatch.errors import InputError

    old = {"version": VERSION, **asdict(AdaptSettings("photos"))}
    del old["min_inliers"]
    (tmp_path / "adapt.json").write_text(json.dumps(old))
    _check_settings(tmp_path, AdaptSettings("photos"))  # the default: the same settings
    (tmp_path / "adapt.json").write_text(json.dumps(old))
    with pytest.raises(InputError, match="min_inliers"):
        _check_settings(tmp_path, AdaptSettings("photos", min_inliers=30))



def test_a_folder_made_before_the_training_rules_changed_keeps_its_own(tmp_path):
    """Folders made before --max-train-rotation / --lr-warmup used 40 degrees and no warm-up:
    they resume with those, and the new defaults (another run) are refused there."""
    from dataclasses import asdict

    from vsmatch.adapt.run import VERSION, AdaptSettings, _check_settings
    from vsmatch.errors import InputError

    old = {"version": VERSION, **asdict(AdaptSettings("photos"))}
    del old["max_train_rotation"], old["lr_warmup"]
    (tmp_path / "adapt.json").write_text(json.dumps(old))
    _check_settings(tmp_path, AdaptSettings("photos", max_train_rotation=40.0, lr_warmup=0))
    (tmp_path / "adapt.json").write_text(json.dumps(old))
    with pytest.raises(InputError, match="max_train_rotation|lr_warmup"):
        _check_settings(tmp_path, AdaptSettings("photos"))


# ----------------------------------------------------------------------------- units


def _pose(angle_deg: float, center: tuple[float, float, float]):
    """A camera at ``center`` turned by ``angle_deg`` about the y axis (world-to-camera R, t)."""
    a = np.radians(angle_deg)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    return R, -R @ np.asarray(center, float)


def test_candidates_measure_rotation_and_triangulation():
    poses = {"a": _pose(0, (0, 0, 0)), "b": _pose(10, (1, 0, 0)), "c": _pose(0, (0.001, 0, 0))}
    X = np.array([[0, 0, 10.0], [0.5, 0.2, 10.0], [-0.5, 0.1, 9.0]])
    tracks = [(x, ["a", "b", "c"]) for x in X]
    cands = {(c.name0, c.name1): c for c in pairs.candidates(tracks, poses)}
    assert set(cands) == {("a", "b"), ("a", "c"), ("b", "c")}
    ab = cands[("a", "b")]
    assert ab.covisible == 3 and abs(ab.rotation_deg - 10) < 1e-9
    assert abs(ab.triangulation_deg - np.degrees(np.arctan(1 / 10))) < 0.5
    assert cands[("a", "c")].triangulation_deg < 0.01


def test_select_applies_each_rule_and_the_split():
    C = pairs.Candidate
    cands = [C("a", "b", 500, 10, 5), C("a", "c", 10, 10, 5), C("b", "c", 500, 50, 5),
             C("c", "d", 500, 10, 0.2), C("a", "d", 500, 10, 5), C("d", "e", 500, 10, 5)]
    out = pairs.select(cands, held_out=["d", "e"])
    got = {(c.name0, c.name1): (c.split, c.reason) for c in out}
    assert got[("a", "b")] == ("train", "")
    assert "common points" in got[("a", "c")][1] and not got[("a", "c")][0]
    assert "rotation" in got[("b", "c")][1]
    assert "triangulation" in got[("c", "d")][1]
    assert got[("a", "d")] == ("", "one image held out, one not")
    assert got[("d", "e")] == ("val", "")


def test_training_pairs_may_turn_further_than_validation_pairs():
    C = pairs.Candidate
    cands = [C("a", "b", 500, 50, 5), C("d", "e", 500, 50, 5), C("a", "c", 500, 70, 5)]
    got = {(c.name0, c.name1): (c.split, c.reason)
           for c in pairs.select(cands, held_out=["d", "e"], max_train_rotation_deg=60)}
    assert got[("a", "b")] == ("train", "")
    assert got[("d", "e")][0] == "" and "rotation 50.0 deg > 40" in got[("d", "e")][1]
    assert "rotation 70.0 deg > 60" in got[("a", "c")][1]


def test_holdout_is_seeded_and_a_fraction_of_images():
    names = [f"{i:03d}.jpg" for i in range(25)]
    a = pairs.holdout_images(names, 0.25, seed=0)
    assert a == pairs.holdout_images(list(reversed(names)), 0.25, seed=0)[::-1]
    assert len(a) == 6 and a == sorted(a)
    assert a != pairs.holdout_images(names, 0.25, seed=1)
    assert len(pairs.holdout_images(names[:4], 0.1)) == pairs.MIN_HELD_OUT
    with pytest.raises(Exception, match="fewer than 2 to train"):
        pairs.holdout_images(names[:3], 0.25)
    with pytest.raises(Exception, match="between 0 and 1"):
        pairs.holdout_images(names, 1.0)


def test_holdout_grows_through_usable_pairs():
    """A chain of photos (each pairs with its next two): the held-out photos are a run of
    neighbours, so they pair among themselves, and the draw is seeded."""
    names = [f"{i:02d}.jpg" for i in range(20)]
    usable = [pairs.Candidate(names[i], names[j], 100, 10, 5)
              for i in range(20) for j in (i + 1, i + 2) if j < 20]
    for seed in range(4):
        held = pairs.holdout_images(names, 0.25, seed, usable)
        idx = [names.index(n) for n in held]
        assert len(held) == 5 and max(idx) - min(idx) <= 6, held
        assert held == pairs.holdout_images(names, 0.25, seed, usable)
        val = [c for c in pairs.select(usable, held) if c.split == "val"]
        assert len(val) >= 4
    assert len({tuple(pairs.holdout_images(names, 0.25, s, usable)) for s in range(6)}) > 1


def test_relative_pose_and_pairs_line_round_trip():
    from vsmatch.pairs import parse_pair_line

    R0, t0 = _pose(5, (0, 0, 0))
    R1, t1 = _pose(-20, (2, 0.5, 0))
    T = pairs.relative_pose(R0, t0, R1, t1)
    X = np.array([0.3, -0.2, 7.0])
    np.testing.assert_allclose(T[:3, :3] @ (R0 @ X + t0) + T[:3, 3], R1 @ X + t1, atol=1e-12)
    K = np.array([[500.0, 0, 319.5], [0, 500, 239.5], [0, 0, 1]])
    info = parse_pair_line(pairs.pair_line("x.jpg", "y.jpg", K, K, T))
    np.testing.assert_allclose(info.T_0to1, T)
    np.testing.assert_allclose(info.K1, K)


def test_replay_spec_and_mix(tmp_path):
    assert finetune.parse_replay("none") == (0, [])
    assert finetune.parse_replay("synth") == (32, [])
    c = tmp_path / "c.h5"
    c.write_bytes(b"")
    assert finetune.parse_replay(f"synth:4,{c}") == (4, [c])
    with pytest.raises(Exception, match="not found"):
        finetune.parse_replay(str(tmp_path / "missing.h5"))
    assert finetune.synth_counts(32) == [("hard", 24), ("object", 8)]
    assert finetune.synth_counts(1) == [("hard", 1)]
    place = Path("place.h5")
    assert finetune.stream_specs(place, 100, []) == ["place.h5"]
    # a quarter of the draws from the replay: 100 place pairs, 32 replay pairs -> 32 + 1 x
    specs = finetune.stream_specs(place, 100, [(Path("r.h5"), 32)])
    assert specs == ["place.h5", "r.h5"]
    assert finetune.stream_specs(place, 12, [(Path("r.h5"), 32)]) == ["place.h5*8", "r.h5"]
    assert finetune.stream_specs(place, 300, [(Path("r.h5"), 32)]) == ["place.h5", "r.h5*3"]
