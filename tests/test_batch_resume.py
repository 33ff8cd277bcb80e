"""A batch run killed with SIGKILL (during features, then during pairs) and rerun gives the
results of an uninterrupted run and leaves no temporary file."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from conftest import REPO_ROOT, run_cli
from test_batch import kitti_folder
from vsmatch.batch import run_batch

# Differ between runs by nature: wall time, and the per-stage timings.
VOLATILE = {"time", "timings"}


def start_batch(*args: object) -> subprocess.Popen:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.Popen([sys.executable, "-m", "vsmatch.cli", "batch", *map(str, args)],
                            cwd=str(REPO_ROOT), env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)


def kill_when(proc: subprocess.Popen, folder: Path, pattern: str, timeout: float = 300) -> None:
    """SIGKILL ``proc`` as soon as a file matching ``pattern`` appears in ``folder``.

    Files get their final name only by a rename after being written in full, so the first
    one is a finished result and the run is still busy with the rest.
    """
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if folder.is_dir() and any(folder.glob(pattern)):
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=60)
            return
        if proc.poll() is not None:
            raise AssertionError(f"the run ended (rc={proc.returncode}) before it could be "
                                 f"killed: {proc.stderr.read() if proc.stderr else ''}")
        time.sleep(0.002)
    proc.kill()
    raise AssertionError(f"no {pattern} in {folder} after {timeout} s")


def results(out: Path) -> dict[str, dict]:
    """Every result file's content, volatile keys left out."""
    got: dict[str, dict] = {}
    for f in sorted((out / "pairs").iterdir()):
        if f.name.startswith(".") and f.suffix == ".tmp":  # a killed writer's (next run removes it)
            continue
        if f.suffix == ".npz":
            with np.load(f) as z:
                got[f.name] = {k: z[k] for k in z.files if k not in VOLATILE}
        else:
            got[f.name] = {k: v for k, v in json.loads(f.read_text()).items() if k != "time_s"}
    return got


def assert_same(a: dict[str, dict], b: dict[str, dict]) -> None:
    assert sorted(a) == sorted(b)
    for name in a:
        assert sorted(a[name]) == sorted(b[name]), name
        for k, v in a[name].items():
            assert np.array_equal(np.asarray(v), np.asarray(b[name][k])), (name, k)


def summary(out: Path) -> list[tuple]:
    doc = json.loads((out / "summary.json").read_text())
    return [(p["pair"], p["image0"], p["image1"], p["status"], p["num_matches"],
             p["num_inliers"], p["reason"], p["result"]) for p in doc["pairs"]]


def test_sigkill_then_resume_equals_uninterrupted_run(shared_data: Path, tmp_path: Path) -> None:
    folder = tmp_path / "images"
    _, K = kitti_folder(shared_data, folder, 12, step=2)
    args = ("--K", K, "--pairing", "sequential:3", "-q")
    n_pairs = 9 * 3 + 2 + 1

    ref = tmp_path / "ref"
    report = run_batch(folder, ref, k_file=K, pairing="sequential:3")
    assert report.num_failed == 0 and len(report.records) == n_pairs

    out = tmp_path / "out"
    # Killed while describing images, as soon as the first image's features are on disk.
    proc = start_batch(folder, "--out", out, *args)
    kill_when(proc, out / "features", "*.npz")
    assert proc.returncode == -signal.SIGKILL
    assert not (out / "summary.csv").exists()
    # Killed again while estimating pairs, after the first result.
    proc = start_batch(folder, "--out", out, *args)
    kill_when(proc, out / "pairs", "*_matches.npz")
    done = len(list((out / "pairs").glob("*_matches.npz")))
    assert 1 <= done < n_pairs, done  # really midway: the rerun has work left
    # What a kill in the middle of a write leaves: a temporary file with a partial body.
    (out / "pairs" / ".00_good_02_good_matches.npz.k1ll3d.tmp").write_bytes(b"PK\x03\x04 partial")

    r = run_cli("batch", folder, "--out", out, *args)
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    doc = json.loads((out / "summary.json").read_text())
    assert doc["resumed"] >= done and doc["resumed"] + doc["computed"] == n_pairs
    assert doc["num_ok"] == n_pairs

    assert_same(results(out), results(ref))
    assert summary(out) == summary(ref)
    leftovers = [p for p in out.rglob("*") if p.name.endswith(".tmp")]
    assert leftovers == [], leftovers
