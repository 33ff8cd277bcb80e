"""Worker processes: the shared pool's failure handling, --workers 2 equal to 1, one model per
worker."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from test_batch import kitti_folder
from test_batch_resume import assert_same, results, summary
from vsmatch.batch import PAIR_THREADS, BatchSettings, run_batch
from vsmatch.errors import IntrinsicsError, VsmatchError
from vsmatch.parallel import WorkerPool


def test_pool_runs_items_in_processes() -> None:
    with WorkerPool(2) as pool:
        got = sorted(pool.imap_unordered(abs, range(-7, 0), chunksize=2))
    assert got == list(range(1, 8))


def test_pool_raises_the_initializer_error_instead_of_hanging(tmp_path: Path) -> None:
    from vsmatch.camera import load_camera

    missing = tmp_path / "K.txt"
    with pytest.raises(IntrinsicsError, match="intrinsics file not found"):
        with WorkerPool(2, load_camera, (missing,)) as pool:
            list(pool.imap_unordered(abs, [1, 2, 3]))
    with pytest.raises(IntrinsicsError):  # in-process: raised at once
        with WorkerPool(1, load_camera, (missing,)):
            pass


def test_pool_reports_a_dead_worker() -> None:
    with pytest.raises(VsmatchError, match="worker process died"):
        with WorkerPool(2) as pool:
            list(pool.imap_unordered(os._exit, [3]))


def test_two_workers_equal_one(shared_data: Path, tmp_path: Path) -> None:
    folder = tmp_path / "images"
    _, K = kitti_folder(shared_data, folder, 5)
    r1 = run_batch(folder, tmp_path / "w1", k_file=K, pairing="sequential:2", workers=1)
    r2 = run_batch(folder, tmp_path / "w2", k_file=K, pairing="sequential:2", workers=2)
    assert r1.num_failed == r2.num_failed == 0 and len(r2.records) == 7
    assert_same(results(tmp_path / "w1"), results(tmp_path / "w2"))
    assert summary(tmp_path / "w1") == summary(tmp_path / "w2")


class _CountingPruner:
    """A stand-in network (scores by descriptor-free geometry are not needed here): every match
    kept with the same score; counts its calls."""

    calls = 0

    def __call__(self, xn, img0, img1):
        from vsmatch.runtime import PrunerOutput

        _CountingPruner.calls += 1
        n = len(xn)
        return PrunerOutput(scores=np.full(n, 0.5, np.float32), E=np.eye(3),
                            kept=np.arange(n, dtype=np.int64), epi=np.zeros(n))


def test_model_loaded_once_for_the_whole_run(shared_data: Path, tmp_path: Path,
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    import vsmatch.pipeline as pipeline
    import vsmatch.runtime as runtime

    loads = []

    def fake_get_pruner(**kw):
        loads.append(kw)
        return _CountingPruner()

    monkeypatch.setattr(runtime, "get_pruner", fake_get_pruner)
    monkeypatch.setattr(pipeline, "_PRUNERS", {})
    _CountingPruner.calls = 0
    folder = tmp_path / "images"
    _, K = kitti_folder(shared_data, folder, 4)
    rep = run_batch(folder, tmp_path / "out", k_file=K, pairing="exhaustive",
                    settings=BatchSettings(method="vsformer+magsac", weights="w.safetensors"))
    assert rep.num_failed == 0 and len(rep.records) == 6
    assert len(loads) == 1 and loads[0]["weights"] == "w.safetensors"
    # onnxruntime where it fits (as pair), with the network's threads fixed per pair
    assert loads[0]["backend"] == "auto" and loads[0]["threads"] == PAIR_THREADS
    assert _CountingPruner.calls == 6


@pytest.mark.slow
def test_network_method_with_two_workers(shared_data: Path, tmp_path: Path) -> None:
    """Real (random, light) weights in two spawned workers: the same results as one process."""
    import torch

    from vsmatch.model import VSFormer, VSFormerConfig
    from vsmatch.training.train import save_weights

    torch.manual_seed(0)
    weights = save_weights(VSFormer(VSFormerConfig.light()).eval(), tmp_path / "light.safetensors")
    folder = tmp_path / "images"
    _, K = kitti_folder(shared_data, folder, 4)
    s = BatchSettings(method="vsformer+magsac", weights=str(weights))
    # The reference runs on as many torch threads as each worker gets: a different thread
    # count reorders float sums, and a near-tie in the network's top-k pruning then flips
    # (bitwise equality holds only for equal thread counts; README "Batch").
    from vsmatch.parallel import threads_per_worker

    before = torch.get_num_threads()
    torch.set_num_threads(threads_per_worker(2))
    try:
        r1 = run_batch(folder, tmp_path / "w1", k_file=K, pairing="sequential:1", settings=s)
    finally:
        torch.set_num_threads(before)
    r2 = run_batch(folder, tmp_path / "w2", k_file=K, pairing="sequential:1", settings=s, workers=2)
    assert len(r1.records) == len(r2.records) == 3
    assert summary(tmp_path / "w1") == summary(tmp_path / "w2")
    assert_same(results(tmp_path / "w1"), results(tmp_path / "w2"))
