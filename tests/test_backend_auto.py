"""--backend auto: onnxruntime through the weightless graph where it fits the weights, else torch.

The weightless graph (vsmatch/weights/vsformer_graph.onnx, ``vsmatch export-onnx --weightless``)
filled with the default weights must give the default method the pose PyTorch gives: the same
kept matches, hence the same PoseLib input and pose, on the example pair.  If the network code
changes what it computes, this fails until the graph is exported again.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from safetensors import safe_open
from safetensors.numpy import save_file

from conftest import REPO_ROOT
from vsmatch.runtime import DEFAULT_WEIGHTS_FILE, choose_backend, get_pruner
from vsmatch.runtime.onnx_backend import WEIGHTLESS_GRAPH, OnnxPruner, fill_weightless

EXAMPLE = REPO_ROOT / "examples" / "pair"


@pytest.fixture(autouse=True)
def _own_cache(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("VSMATCH_CACHE_DIR", str(tmp_path / "cache"))


def test_default_model_file_paths_agree() -> None:
    from vsmatch.model import DEFAULT_WEIGHTS

    assert DEFAULT_WEIGHTS_FILE == DEFAULT_WEIGHTS
    assert WEIGHTLESS_GRAPH.is_file() and WEIGHTLESS_GRAPH.stat().st_size < 1 << 20


def test_choose_backend_rules(tmp_path: Path) -> None:
    assert choose_backend()[0] == "onnx"
    assert choose_backend(str(DEFAULT_WEIGHTS_FILE))[0] == "onnx"
    assert choose_backend(device="cuda")[0] == "torch"
    assert choose_backend(precision="bf16")[0] == "torch"
    assert choose_backend(str(tmp_path / "official.pth"))[0] == "torch"
    assert choose_backend(onnx=str(tmp_path / "g.onnx"))[0] == "onnx"
    assert choose_backend(str(tmp_path / "g.onnx"))[0] == "onnx"


def _reconfigured(tmp_path: Path, **change) -> Path:
    """The default weights under another configuration (same tensors)."""
    with safe_open(str(DEFAULT_WEIGHTS_FILE), framework="np") as fh:
        meta = dict(fh.metadata())
        tensors = {k: fh.get_tensor(k) for k in fh.keys()}
    meta["config"] = json.dumps({**json.loads(meta["config"]), **change}, sort_keys=True)
    out = tmp_path / "other.safetensors"
    save_file(tensors, str(out), metadata=meta)
    return out


def test_threads_reach_the_onnxruntime_session() -> None:
    """batch and eval fix the network's threads per pair (results then do not depend on
    --workers); under onnxruntime that is the session's intra-op thread count."""
    for backend in ("auto", "onnx"):
        pruner = get_pruner(backend, threads=1)
        assert pruner.backend == "onnx"
        assert pruner.session.get_session_options().intra_op_num_threads == 1


def test_weights_of_another_configuration_fall_back_to_torch(tmp_path: Path) -> None:
    other = _reconfigured(tmp_path, point_scale="extent")
    with pytest.raises(Exception, match="another configuration"):
        fill_weightless(WEIGHTLESS_GRAPH, other)
    pruner = get_pruner("auto", weights=str(other))
    assert pruner.backend == "torch" and "does not fit" in pruner.backend_reason


def test_no_onnx_package_falls_back_to_torch(monkeypatch) -> None:
    """Filling the graph (an empty cache) needs the onnx package; without it, torch runs."""
    import vsmatch.runtime.onnx_backend as ob

    def no_onnx(*args):
        raise ModuleNotFoundError("No module named 'onnx'")

    monkeypatch.setattr(ob, "fill_weightless", no_onnx)
    pruner = get_pruner("auto")
    assert pruner.backend == "torch" and "onnx" in pruner.backend_reason


def test_missing_weights_fail_as_with_torch(tmp_path: Path) -> None:
    from vsmatch.errors import WeightsError

    with pytest.raises(WeightsError, match="not found"):
        get_pruner("auto", weights=str(tmp_path / "none.safetensors"))


def test_auto_gives_the_torch_pose_and_caches_its_graph(tmp_path: Path, monkeypatch) -> None:
    from vsmatch import pipeline
    from vsmatch.pipeline import TwoViewEstimator

    # A pruner an earlier test built is kept per process (pipeline.default_pruner), with its
    # graph cached under that test's VSMATCH_CACHE_DIR: start from none, under this test's.
    monkeypatch.setattr(pipeline, "_PRUNERS", {})
    args = (EXAMPLE / "image0.png", EXAMPLE / "image1.png", EXAMPLE / "K.txt")
    auto = TwoViewEstimator()  # the defaults: the default method, backend auto
    assert auto.pruner.backend == "onnx" and not auto.pruner.optimised_from_cache
    ref = TwoViewEstimator(backend="torch")
    a, b = auto.estimate(*args), ref.estimate(*args)
    assert ref.pruner.backend == "torch"
    np.testing.assert_array_equal(a.candidates, b.candidates)  # the same kept matches
    np.testing.assert_array_equal(a.inliers, b.inliers)
    cos = (np.trace(a.R.T @ b.R) - 1) / 2
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))) < 1e-3
    assert np.degrees(np.arccos(np.clip(a.t @ b.t, -1, 1))) < 1e-3
    assert np.abs(a.scores - b.scores).max() < 1e-3
    again = OnnxPruner(WEIGHTLESS_GRAPH, weights=DEFAULT_WEIGHTS_FILE)
    assert again.optimised_from_cache and again.metadata["weights_sha256"]
    x = np.concatenate([a.keypoints1[a.matches[:, 0]], a.keypoints2[a.matches[:, 1]]], 1) / 500
    side = np.stack([a.ratios, a.mutual], 1).astype(np.float32)
    img = np.zeros((3, 120, 160), np.float32)
    o1, o2 = auto.pruner(x, img, img, side=side), again(x, img, img, side=side)
    np.testing.assert_array_equal(o1.kept, o2.kept)
    np.testing.assert_array_equal(o1.scores, o2.scores)


_NO_TORCH = textwrap.dedent('''
    import importlib.abc, json, sys

    class NoTorch(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name == "torch" or name.startswith("torch."):
                raise ImportError(f"test: importing {name} is blocked")
            return None

    sys.meta_path.insert(0, NoTorch())
    from vsmatch.cli import main

    rc = main(sys.argv[1:], standalone_mode=False)
    print(json.dumps({"rc": rc or 0, "torch": sorted(m for m in sys.modules if m.split(".")[0] == "torch")}))
''')


@pytest.mark.parametrize("method", [None, "ratio+poselib"])
def test_pair_does_not_import_torch(method: str | None, tmp_path: Path) -> None:
    """`vsmatch pair` with the default method (auto backend) and with ratio+poselib."""
    script = tmp_path / "no_torch.py"
    script.write_text(_NO_TORCH)
    out = tmp_path / "pair.json"
    cmd = [sys.executable, str(script), "pair", str(EXAMPLE / "image0.png"), str(EXAMPLE / "image1.png"),
           "--K", str(EXAMPLE / "K.txt"), "--json", str(out), "-q"]
    if method:
        cmd += ["--method", method]
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT))
    r = subprocess.run(cmd, cwd=str(REPO_ROOT), env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res == {"rc": 0, "torch": []}
    doc = json.loads(out.read_text())
    assert doc["method"] == (method or "vsformer+poselib") and doc["num_inliers"] > 100
