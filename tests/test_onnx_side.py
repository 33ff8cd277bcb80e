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

from conftest import network_input, run_cli
from vsmatch.errors import VsmatchError
from vsmatch.model import VSFormer, VSFormerConfig, with_side_inputs
from vsmatch.runtime.onnx_backend import OnnxPruner
from vsmatch.training.train import save_weights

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


def test_real_pair_meets_the_export_standard_and_the_cli_runs_both_backends(exported, shared_data, tmp_path):
    """On a real strecha pair with its real ratio / mutual columns the graph's decisions are
    PyTorch's up to float32 margins and, replayed, its scores and E agree (``export.compare``,
    the standard of tests/test_onnx_export.py: random weights have many near-ties, so plain
    outputs may differ where a tie flips); ``vsmatch pair`` runs with both backends."""
    from conftest import read_gt_pair
    from vsmatch.export import compare
    from vsmatch.model import load

    w, onnx = exported
    pr = OnnxPruner(onnx)
    net = load(w).float().eval()
    xs, i0, i1 = network_input(shared_data / "strecha", 0, ("ratio", "mutual"))
    p = read_gt_pair(shared_data / "strecha", 0)
    check = compare(pr.run_graph(xs, i0, i1), net, xs, i0, i1)
    assert check.passed, check.failures
    # (the graph holds its weights: a weights file beside it would be refused)
    for backend, net_args in (("torch", ("--weights", w)), ("onnx", ("--onnx", onnx))):
        out = tmp_path / f"{backend}.json"
        r = run_cli("pair", p["image0"], p["image1"], "--K", _k_file(tmp_path, p["K0"]),
                    "--method", "vsformer+magsac", *net_args, "--backend", backend,
                    "--json", out, "-q")
        assert r.returncode == 0, r.stderr
        assert len(json.loads(out.read_text())["scores"]) == xs.shape[1]


def _k_file(folder, K):
    path = folder / "K.txt"
    np.savetxt(path, K)
    return path
