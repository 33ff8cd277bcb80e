"""ONNX export and runtime of weights with side inputs (x gets the ratio and mutual columns).

One export of random widened weights (about two minutes): the graph's x is (1, N, 6), its
metadata names the side inputs, OnnxPruner feeds them, and ``vsmatch pair --backend onnx``
gives the torch backend's pose. Marked slow (a full export); the default run covers side
inputs through the PyTorch paths (tests/test_side_inputs.py).
"""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from conftest import run_cli
from vsmatch.errors import VsmatchError
from vsmatch.geometry import rotation_error_deg
from vsmatch.model import VSFormer, VSFormerConfig, with_side_inputs
from vsmatch.runtime.onnx_backend import OnnxPruner
from vsmatch.train import save_weights

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    d = tmp_path_factory.mktemp("onnx_side")
    torch.manual_seed(3)
    net = with_side_inputs(VSFormer(VSFormerConfig()), ("ratio", "mutual"))
    with torch.no_grad():  # the side columns must matter in the graph
        net.embed.linear.weight[:, 4:] = torch.randn(128, 2) * 0.5
    w = save_weights(net, d / "side.safetensors")
    onnx = d / "side.onnx"
    p = run_cli("export-onnx", "--weights", w, "--out", onnx, "--check-sizes", "600", "-q", timeout=1200)
    assert p.returncode == 0, p.stderr
    return w, onnx


def test_graph_takes_the_side_columns(exported):
    _, onnx = exported
    pr = OnnxPruner(onnx)
    assert pr.side_inputs == ("ratio", "mutual")
    x = pr.session.get_inputs()[0]
    assert x.name == "x" and x.shape[2] == 6
    rng = np.random.default_rng(0)
    xn = (rng.random((300, 4)) - 0.5).astype(np.float32)
    img = (rng.random((3, 120, 160)) * 255).astype(np.float32)
    a = pr(xn, img, img, side=np.zeros((300, 2), np.float32))
    b = pr(xn, img, img, side=np.ones((300, 2), np.float32))
    assert np.abs(a.scores - b.scores).max() > 1e-4
    with pytest.raises(VsmatchError, match="side inputs"):
        pr(xn, img, img)


def test_cli_pose_matches_the_torch_backend(exported, example_pair, tmp_path):
    """Both backends through ``vsmatch pair``: the same per-match scores up to float32 near-ties
    (random weights have many; see tests/test_onnx_export.py) and nearly the same pose (a kept
    set that differs by a near-tie can move MAGSAC's answer slightly)."""
    w, onnx = exported
    poses, scores = {}, {}
    for backend in ("torch", "onnx"):
        out = tmp_path / f"{backend}.json"
        p = run_cli("pair", example_pair / "image0.png", example_pair / "image1.png",
                    "--K", example_pair / "K.txt", "--method", "vsformer+magsac", "--weights", w,
                    "--backend", backend, "--onnx", onnx, "--json", out, "-q")
        assert p.returncode == 0, p.stderr
        doc = json.loads(out.read_text())
        poses[backend], scores[backend] = np.array(doc["R"]), np.array(doc["scores"])
    differ = np.abs(scores["onnx"] - scores["torch"]) > 1e-3
    assert differ.mean() < 0.02, differ.mean()
    assert rotation_error_deg(poses["onnx"], poses["torch"]) < 0.5
