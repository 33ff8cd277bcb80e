"""Ctrl-C in ``vsmatch batch`` on the local pool: a real subprocess gets SIGINT in its process
group (as a terminal sends it), stops within a few seconds with one line and exit code 130,
keeps every finished pair, and the same command resumes."""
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

from conftest import REPO_ROOT, sigint_as_at_a_terminal
from test_batch import kitti_folder

RESUME_LINE = "run the same command again to resume"


def start_group(*args: object) -> subprocess.Popen:
    """``vsmatch ARGS`` as the leader of a new process group (its workers join the group)."""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.Popen([sys.executable, "-m", "vsmatch.cli", *map(str, args)],
                            cwd=str(REPO_ROOT), env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=sigint_as_at_a_terminal)


def group_members(pgid: int) -> list[int]:
    """Live (not zombie) processes of process group ``pgid`` (Linux /proc)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue  # gone meanwhile
        if int(fields[2]) == pgid and fields[0] != "Z":
            found.append(int(stat.parent.name))
    return found


def interrupt_after_first_result(proc: subprocess.Popen, pairs: Path, timeout: float = 300
                                 ) -> tuple[float, str]:
    """SIGINT to the group once a pair's result is on disk -> (seconds to exit, stderr)."""
    t_end = time.monotonic() + timeout
    while not (pairs.is_dir() and any(pairs.glob("*_matches.npz"))):
        assert proc.poll() is None, f"the run ended before the interrupt: {proc.stderr.read()}"
        assert time.monotonic() < t_end, "no result to interrupt after"
        time.sleep(0.005)
    t0 = time.monotonic()
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    return time.monotonic() - t0, err


def readable(pairs: Path) -> int:
    """Every result in ``pairs`` read in full; returns how many there are."""
    n = 0
    for f in pairs.glob("*_matches.npz"):
        with np.load(f) as z:
            assert z["R"].shape == (3, 3) and z["matches"].shape == z["keypoints0"].shape[:1], f
        n += 1
    return n


@pytest.mark.parametrize("workers", [2, 1])
def test_ctrl_c_stops_soon_keeps_finished_pairs_and_resumes(shared_data: Path, tmp_path: Path,
                                                           workers: int) -> None:
    folder = tmp_path / "images"
    _, K = kitti_folder(shared_data, folder, 8)
    out = tmp_path / "out"
    args = ("batch", folder, "--out", out, "--K", K, "--pairing", "sequential:2",
            "--workers", workers, "-q")  # 13 pairs, the default method
    proc = start_group(*args)
    try:
        seconds, err = interrupt_after_first_result(proc, out / "pairs")
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert proc.returncode == 130 and len(lines) == 1, err
    assert lines[0].startswith("error: interrupted") and RESUME_LINE in lines[0], err
    assert str(out) in lines[0]
    # Stopped, not waited for: the running chunks (up to 8 pairs each) were not finished first
    # (that took 6 s here), and no worker outlives the driver.
    assert seconds < 8, seconds
    # (multiprocessing's resource tracker ends when it sees the driver's pipe close: a moment)
    t_end = time.monotonic() + 5
    while group_members(proc.pid) and time.monotonic() < t_end:
        time.sleep(0.05)
    assert group_members(proc.pid) == [], "a worker outlived the interrupted run"
    kept = readable(out / "pairs")
    assert 1 <= kept < 13
    assert not (out / "summary.json").exists()
    # The same command resumes: the kept pairs are not computed again.
    rerun = subprocess.run(proc.args, cwd=str(REPO_ROOT), env=dict(os.environ, OMP_NUM_THREADS="1",
                           PYTHONPATH=str(REPO_ROOT)), capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr
    doc = json.loads((out / "summary.json").read_text())
    assert doc["resumed"] == kept and doc["computed"] == 13 - kept, doc
    assert readable(out / "pairs") == 13
    assert not list((out / "pairs").glob(".*.tmp"))
