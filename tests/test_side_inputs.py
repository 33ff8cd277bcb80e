"""Side information (Lowe ratio, mutual-NN flag) as extra inputs of the first embedding.

Official-shaped weights (no side inputs) are unchanged; widened weights compute the same
function until trained; the columns reach the network through every path that runs it.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from vsmatch.errors import VsmatchError
from vsmatch.model import VSFormer, VSFormerConfig, with_side_inputs
from vsmatch.pipeline import TwoViewEstimator
from vsmatch.runtime.torch_backend import TorchPruner
from vsmatch.side import SIDE_INPUTS, side_array
from vsmatch.training.train import collate, save_weights


def _net(side=()):
    torch.manual_seed(0)
    return VSFormer(VSFormerConfig(side_inputs=side)).eval()


def _inputs(n=300, k=0, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(1, 1, n, 4 + k, generator=g) - 0.5
    img = torch.rand(1, 3, 120, 160, generator=g) * 255
    return x, img, img.flip(-1)


def test_config_names_are_checked_and_official_default_is_empty():
    assert VSFormerConfig().side_inputs == ()
    assert VSFormerConfig(side_inputs=["ratio"]).side_inputs == ("ratio",)
    with pytest.raises(ValueError, match="unknown side inputs"):
        VSFormerConfig(side_inputs=("depth",))
    with pytest.raises(ValueError, match="repeated"):
        VSFormerConfig(side_inputs=("ratio", "ratio"))
    assert _net().embed.linear.weight.shape[1] == 4
    assert _net(SIDE_INPUTS).embed.linear.weight.shape[1] == 6


def test_widened_weights_compute_the_same_function_and_side_columns_matter_after_training():
    net = _net()
    wide = with_side_inputs(net, ("ratio", "mutual")).eval()
    x, i0, i1 = _inputs()
    side = torch.rand(1, 1, 300, 2)
    with torch.no_grad():
        a = net(x, i0, i1)
        b = wide(torch.cat([x, side], -1), i0, i1)
    assert torch.equal(a["idx_prune2_orig"], b["idx_prune2_orig"])
    assert torch.allclose(a["e_hat"], b["e_hat"], atol=1e-6)
    for la, lb in zip(a["logits"], b["logits"]):
        assert torch.allclose(la, lb, atol=1e-5)
    # Once the side weights move, the side columns change the scores.
    with torch.no_grad():
        wide.embed.linear.weight[:, 4:] = 1.0
        c = wide(torch.cat([x, side], -1), i0, i1)
        d = wide(torch.cat([x, 1 - side], -1), i0, i1)
    assert not torch.allclose(c["logits"][0], d["logits"][0])
    # Adding a column to weights that already have one keeps the existing one.
    one = with_side_inputs(net, ("mutual",))
    with torch.no_grad():
        one.embed.linear.weight[:, 4] = 3.0
    two = with_side_inputs(one, ("ratio", "mutual"))
    assert torch.equal(two.embed.linear.weight[:, 5], one.embed.linear.weight[:, 4])
    assert torch.equal(two.embed.linear.weight[:, 4], torch.zeros(128))
    with pytest.raises(Exception, match="dropping"):
        with_side_inputs(two, ("ratio",))


def test_network_rejects_wrong_width():
    x, i0, i1 = _inputs(k=0)
    with pytest.raises(ValueError, match=r"\(B, 1, N, 6\).*side inputs"):
        _net(SIDE_INPUTS)(x, i0, i1)
    with pytest.raises(ValueError, match=r"\(B, 1, N, 4\)"):
        _net()(torch.cat([x, x[..., :2]], -1), i0, i1)


def test_side_array_encodes_and_refuses_unknown_values():
    r = np.array([0.5, 0.9, 1.0], np.float32)
    m = np.array([True, False, True])
    a = side_array(("mutual", "ratio"), r, m, 3)
    assert a.dtype == np.float32
    np.testing.assert_array_equal(a, np.array([[1.0, 0.5], [0.0, 0.9], [1.0, 1.0]], np.float32))
    assert side_array((), r, m, 3) is None
    with pytest.raises(VsmatchError, match="NaN"):
        side_array(("ratio",), np.array([0.5, np.nan, 1.0]), m, 3)
    with pytest.raises(VsmatchError, match="missing"):
        side_array(("ratio",), None, m, 3)


def test_collate_appends_side_columns_consistently_with_the_subsample():
    n = 50
    it = {"xs": np.random.default_rng(0).random((n, 4), dtype=np.float32),
          "ys": np.arange(n, dtype=np.float32), "ratios": np.arange(n, dtype=np.float32) / n,
          "mutual": np.arange(n) % 2 == 0, "virt": np.zeros((400, 4), np.float32),
          "img0": np.zeros((3, 120, 160), np.float32), "img1": np.zeros((3, 120, 160), np.float32)}
    b = collate([it], 20, np.random.default_rng(1), ("ratio", "mutual"))
    x, y = b["x"][0, 0].numpy(), b["y"][0].numpy().astype(int)
    assert x.shape == (20, 6)
    np.testing.assert_array_equal(x[:, :4], it["xs"][y])
    np.testing.assert_allclose(x[:, 4], y / n, rtol=1e-6)
    np.testing.assert_array_equal(x[:, 5], (y % 2 == 0).astype(np.float32))
    assert collate([it], 20, np.random.default_rng(1))["x"].shape[-1] == 4


def test_pipeline_feeds_the_ratio_and_mutual_of_each_match(example_pair, tmp_path):
    """Weights with side inputs run end to end on a real pair; the pruner sees exactly the
    matches' ratio and mutual columns, and bare point lists are refused with one line."""
    wide = with_side_inputs(_net(), ("ratio", "mutual"))
    path = save_weights(wide, tmp_path / "side.safetensors")
    pruner = TorchPruner(str(path))
    assert pruner.side_inputs == ("ratio", "mutual")
    seen = {}
    real_call = pruner.__class__.__call__

    def spy(self, xn, i0, i1, side=None):
        seen["side"] = side
        return real_call(self, xn, i0, i1, side=side)

    est = TwoViewEstimator(method="vsformer+magsac", pruner=pruner)
    pruner.__class__.__call__ = spy
    try:
        res = est.estimate(example_pair / "image0.png", example_pair / "image1.png", example_pair / "K.txt")
    finally:
        pruner.__class__.__call__ = real_call
    np.testing.assert_array_equal(seen["side"][:, 0], res.ratios)
    np.testing.assert_array_equal(seen["side"][:, 1], res.mutual.astype(np.float32))
    pts = res.keypoints1[res.matches[:, 0]], res.keypoints2[res.matches[:, 1]]
    with pytest.raises(VsmatchError, match="side input"):
        est.estimate_points(*pts, example_pair / "K.txt", img1=example_pair / "image0.png",
                            img2=example_pair / "image1.png")
