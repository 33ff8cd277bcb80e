"""VSFormerConfig.point_scale = "extent": the network sees each pair scaled to span [-1, 1].

The official frame ("focal") stays the default and what official and shipped weights load as
(their fidelity is tests/test_model_fidelity.py); "extent" is the same network on rescaled
coordinates with its E mapped back, so it does not depend on the lens.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from vsmatch.training.cache import epipolar_distance_np, essential_from_Rt
from vsmatch.model import VSFormer, VSFormerConfig, load
from vsmatch.model.vsformer import extent_scale, unscale_essential
from vsmatch.training.train import TrainConfig, save_weights, train


def _pair(n: int = 256, seed: int = 0, spread: float = 0.1):
    """n correspondences of a random rigid scene seen through a narrow lens (normalised
    coordinates within about +-spread), 60 % exact, the rest shuffled; and the true E."""
    rng = np.random.default_rng(seed)
    R = _small_rotation(rng)
    t = np.array([1.0, 0.2, 0.1]) + 0.1 * rng.normal(size=3)
    X = np.c_[rng.uniform(-spread * 10, spread * 10, (n, 2)), rng.uniform(9, 11, n)]
    X2 = X @ R.T + t
    x1, x2 = X[:, :2] / X[:, 2:], X2[:, :2] / X2[:, 2:]
    k = int(0.6 * n)
    x2[k:] = x2[k:][rng.permutation(n - k)]
    return np.c_[x1, x2].astype(np.float32), essential_from_Rt(R, t)


def _small_rotation(rng) -> np.ndarray:
    w = rng.normal(size=3) * 0.05
    th = np.linalg.norm(w)
    k = w / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def _images():
    rng = np.random.default_rng(1)
    img = torch.from_numpy((rng.random((1, 3, 120, 160)) * 255).astype(np.float32))
    return img, img.flip(-1)


def _nets():
    torch.manual_seed(0)
    focal = VSFormer(VSFormerConfig()).eval()
    extent = VSFormer(VSFormerConfig(point_scale="extent")).eval()
    extent.load_state_dict(focal.state_dict())
    return focal, extent


def test_extent_is_the_network_on_rescaled_points_with_its_e_mapped_back():
    """Same weights: the extent network's logits and kept indices are the focal network's on
    x * s, its e_hat that network's mapped back by S E S (unit norm), its y_hat the distances of
    the caller's points under it, and x_final the caller's coordinates."""
    focal, extent = _nets()
    x, _ = _pair()
    xt = torch.from_numpy(x)[None]
    s = extent_scale(xt)
    assert float(s) == pytest.approx(1.0 / np.abs(x).max(), rel=1e-6)
    i0, i1 = _images()
    with torch.no_grad():
        a = extent(xt, i0, i1)
        b = focal(xt * s, i0, i1)
    for la, lb in zip(a["logits"], b["logits"]):
        torch.testing.assert_close(la, lb, rtol=1e-5, atol=1e-5)
    assert torch.equal(a["idx_prune2_orig"], b["idx_prune2_orig"])
    E = unscale_essential(b["e_hat"], s)
    torch.testing.assert_close(a["e_hat"], E)
    assert float(a["e_hat"].norm()) == pytest.approx(1.0, abs=1e-6)
    Ea = a["e_hat"][0].double().numpy().reshape(3, 3)
    np.testing.assert_allclose(a["y_hat"][0].double().numpy(), epipolar_distance_np(x, Ea), rtol=1e-3, atol=1e-12)
    torch.testing.assert_close(a["x_final"], xt[0][a["idx_prune2_orig"][0]][None])


def test_unscale_essential_maps_a_scaled_frames_geometry_to_the_callers():
    """An E in the caller's frame, expressed in the scaled frame (S^-1 E S^-1) and mapped back,
    is that E again, and the scaled-frame matrix holds for the scaled exact points."""
    x, E = _pair()
    s = 7.5
    Es = np.diag([1 / s, 1 / s, 1.0]) @ E @ np.diag([1 / s, 1 / s, 1.0])
    good = x[:150].astype(np.float64)
    assert epipolar_distance_np(good * s, Es).max() < 1e-10
    back = unscale_essential(torch.from_numpy(Es.reshape(1, 9)), torch.full((1, 1, 1), s, dtype=torch.float64))
    back = back.numpy().reshape(3, 3)
    np.testing.assert_allclose(back * np.sign(back[0, 1] * E[0, 1]), E / np.linalg.norm(E), atol=1e-12)


def test_extent_decisions_do_not_depend_on_the_lens():
    """A longer lens (all coordinates times c) changes nothing the extent network decides; the
    official frame does change (that is what the option is for)."""
    focal, extent = _nets()
    x, _ = _pair()
    xt = torch.from_numpy(x)[None]
    i0, i1 = _images()
    with torch.no_grad():
        a, b = extent(xt, i0, i1), extent(xt * 0.25, i0, i1)
        fa, fb = focal(xt, i0, i1), focal(xt * 0.25, i0, i1)
    torch.testing.assert_close(a["logits"][-1], b["logits"][-1], rtol=1e-4, atol=1e-4)
    assert torch.equal(a["idx_prune2_orig"], b["idx_prune2_orig"])
    assert (fa["logits"][-1] - fb["logits"][-1]).abs().max() > 1e-3


def test_point_scale_round_trips_through_weights_and_training(tmp_path):
    """vsmatch train --point-scale extent writes weights that load as extent; official-frame
    weights (no point_scale in their metadata) load as focal; a bad name is refused."""
    focal, extent = _nets()
    w = save_weights(extent, tmp_path / "e.safetensors")
    assert load(w).config.point_scale == "extent"
    assert load("default").config.point_scale == "focal"
    with pytest.raises(ValueError, match="point_scale"):
        VSFormerConfig(point_scale="image")
    assert dataclasses.replace(focal.config, point_scale="extent") == extent.config
    from vsmatch.training.build import synth_one
    from vsmatch.training.cache import make_record, write_cache

    recs = []
    for i in range(2):
        r = synth_one(11, i)
        recs.append(make_record(r.xs[:96], r.R, r.t, r.K0, r.K1, r.img0, r.img1, r.name0, r.name1,
                                r.ratios[:96], r.mutual[:96]))
    cache = write_cache(tmp_path / "tiny.h5", recs, source="test")
    out = tmp_path / "run"
    train(TrainConfig(data=[str(cache)], out=str(out), steps=2, batch=2, save_every=100, threads=1,
                      essential_warmup=0, log_every=100, point_scale="extent", init="default"))
    assert load(out / "last.safetensors").config.point_scale == "extent"
    from vsmatch.errors import InputError
    from vsmatch.training.train import Trainer

    with pytest.raises(InputError, match="unknown point scale 'image'"):
        Trainer(TrainConfig(data=[str(cache)], out=str(tmp_path / "bad"), point_scale="image"))


@pytest.mark.slow
def test_extent_network_exports_to_onnx_and_matches_pytorch(tmp_path):
    """The scaling and the mapping back are in the graph: the export's own check (onnxruntime
    against PyTorch, decisions replayed) passes for extent weights (a full export, minutes)."""
    from conftest import run_cli

    torch.manual_seed(3)
    w = save_weights(VSFormer(VSFormerConfig(point_scale="extent")).eval(), tmp_path / "e.safetensors")
    p = run_cli("export-onnx", "--weights", w, "--out", tmp_path / "e.onnx", "--check-sizes", "600", timeout=1200)
    assert p.returncode == 0, p.stderr
    assert "check passed" in p.stdout + p.stderr
