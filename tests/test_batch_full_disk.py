"""A full disk during ``vsmatch batch``: on a small tmpfs this test mounts itself (root only;
skipped with the reason elsewhere), the run stops with one line (exit 2), leaves no half-written
file and no pair recorded as failed for want of space, and the same command resumes once space
is freed, giving the results of an uninterrupted run."""
from __future__ import annotations

import json
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from conftest import run_cli
from test_batch import kitti_folder
from test_batch_resume import assert_same, results
from vsmatch.batch import BatchSettings, run_batch

METHOD = "ratio+poselib"  # classic: bitwise the same results in every run
NUM_PAIRS = 7


@pytest.fixture(scope="module")
def frames(shared_data: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    """(image folder, K file, an uninterrupted run's OUT) of 8 small KITTI frames."""
    base = tmp_path_factory.mktemp("full_disk")
    _, K = kitti_folder(shared_data, base / "images", 8)
    ref = base / "ref"
    rep = run_batch(base / "images", ref, k_file=K, settings=BatchSettings(method=METHOD))
    assert rep.num_ok == NUM_PAIRS
    return base / "images", K, ref


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[tuple[Path, int]]:
    """A 12 MiB tmpfs mounted for the test, unmounted in a finally -> (its folder, size)."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    size = 12 * 2**20
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size},mode=0755", "tmpfs", str(mnt)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (root and CAP_SYS_ADMIN needed): "
                    f"{(r.stderr or r.stdout).strip()}")
    try:
        yield mnt, size
    finally:
        if subprocess.run(["umount", str(mnt)], capture_output=True).returncode != 0:
            subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def ballast(disk: Path, size: int, room: int) -> Path:
    """A file that leaves about ``room`` bytes free on ``disk``."""
    f = disk / "ballast"
    with open(f, "wb") as fh:
        fh.write(b"\0" * (size - room))
    return f


@pytest.mark.parametrize("where, workers", [("results", 2), ("features", 1)])
def test_full_disk_stops_in_one_line_and_resumes(frames, small_disk, where: str,
                                                 workers: int) -> None:
    """results: the feature cache elsewhere, the disk fills while results are written (room
    for about half of them); features: the cache in OUT, the disk fills while images are
    described (room for about 3 of 8)."""
    folder, K, ref = frames
    disk, size = small_disk
    out = disk / "out"
    extra = ["--cache-dir", str(disk.parent / "features")] if where == "results" else []
    room = 300 * 2**10 if where == "results" else 3 * 2**20
    fill = ballast(disk, size, room)
    args = ("batch", folder, "--out", out, "--K", K, "--method", METHOD, "--workers", workers,
            *extra, "-q")

    r = run_cli(*args)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert lines[0].startswith("error: ") and "No space left on device" in lines[0], lines
    assert "run the same command again to resume" in lines[0] and str(out) in lines[0], lines
    # the file it could not write is named
    assert ("cannot write the feature cache " if where == "features" else f"cannot write {out}/pairs/") in lines[0], lines
    # Nothing half-written, and nothing recorded as failed for want of space.
    leftovers = [p for p in out.rglob("*") if p.is_file() and p.name.endswith(".tmp")]
    assert leftovers == [], leftovers
    assert not list((out / "pairs").glob("*_failed.json"))
    kept = results(out)
    assert len(kept) < NUM_PAIRS and (where == "features" or len(kept) >= 1), sorted(kept)
    reference = results(ref)
    assert_same(kept, {name: reference[name] for name in kept})  # complete and correct

    fill.unlink()  # space freed: the same command resumes
    r = run_cli(*args)
    assert r.returncode == 0, r.stderr
    doc = json.loads((out / "summary.json").read_text())
    assert doc["num_ok"] == NUM_PAIRS and doc["resumed"] == len(kept), doc
    assert_same(results(out), reference)
