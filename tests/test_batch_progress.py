"""The batch progress bar's rate and ETA count only the pairs computed in this run: not the
pairs resumed from an earlier run, not the pairs of unreadable images (failed at once), and
not a burst of results (a finished chunk) as if it were speed."""
from __future__ import annotations

import io
from pathlib import Path

import pytest
from rich.console import Console

import vsmatch.batch.run as run_mod
from test_batch import kitti_folder
from vsmatch.batch import BatchSettings, run_batch
from vsmatch.batch.run import RunEtaColumn, RunRateColumn, run_rate


def test_rate_and_eta_leave_out_resumed_pairs_and_bursts() -> None:
    now = [0.0]
    bar = run_mod._progress(Console(file=io.StringIO()), True, get_time=lambda: now[0])
    with bar:
        t = bar.add_task("pairs", total=17, completed=4, base=4)  # 4 from an earlier run
        task = bar.tasks[0]
        assert run_rate(task) is None and RunEtaColumn().render(task).plain == "-:--:--"
        now[0] = 10.0
        bar.advance(t, 2)
        # 2 pairs in 10 s: 0.2/s (rich's own rate had 4 + 2 or a burst's microseconds in it)
        assert run_rate(task) == pytest.approx(0.2)
        assert RunRateColumn().render(task).plain == "0.20/s"
        assert RunEtaColumn().render(task).plain == "0:00:55"  # 11 left at 0.2/s
        now[0] = 20.0
        bar.advance(t, 8)  # a chunk of 8 at one instant
        assert run_rate(task) == pytest.approx(0.5)
        now[0] = 26.0
        bar.advance(t, 3)
        assert task.finished and RunEtaColumn().render(task).plain == "0:00:00"
        assert RunRateColumn().render(task).plain == "0.50/s"  # 13 in the 26 s to the end


def test_the_pair_bar_starts_from_what_is_not_computed(shared_data: Path, tmp_path: Path,
                                                       monkeypatch) -> None:
    folder = tmp_path / "images"
    _, K = kitti_folder(shared_data, folder, 5)
    (folder / "03_bad.png").write_bytes(b"not an image")  # pairs 02-03 and 03-04 fail at once
    bars = []

    def spy(console, enabled, get_time=None):
        bars.append(real(console, enabled, get_time))
        return bars[-1]

    real = run_mod._progress
    monkeypatch.setattr(run_mod, "_progress", spy)
    settings = BatchSettings(method="ratio+poselib")
    out = tmp_path / "out"
    rep = run_batch(folder, out, k_file=K, settings=settings)
    (pairs,) = [t for t in bars[-1].tasks if t.description.startswith("pairs")]
    assert rep.num_failed == 2 and pairs.completed == 5 and pairs.fields["base"] == 2
    # A rerun with one result gone: 4 resumed, 1 computed.
    next((out / "pairs").glob("06*_matches.npz")).unlink()
    rep = run_batch(folder, out, k_file=K, settings=settings)
    (pairs,) = [t for t in bars[-1].tasks if t.description.startswith("pairs")]
    assert rep.resumed == 4 and rep.computed == 1
    assert pairs.completed == 5 and pairs.fields["base"] == 4
    assert run_rate(pairs) == pytest.approx(1 / pairs.finished_time)
