"""The VSFormer network itself: contract, shapes, dtypes, fast vs reference path, training."""
from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from vsmatch.errors import TooFewMatchesError, WeightsError
from vsmatch.model import VSFormer, VSFormerConfig, load
from vsmatch.model import loading as loading_module
from vsmatch.model.blocks import BatchNorm

@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """One intra-op thread: on this shared 2-core machine two OpenMP threads competing with
    other processes spin-wait and run up to 30x slower; results do not depend on it."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


CONTRACT_KEYS = {
    "logits", "w2", "idx_prune1", "idx_prune2", "idx_prune2_orig", "knn_it1", "knn_it2", "e_hat", "y_hat",
}


def _perturb(net: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    """Non-trivial BatchNorm/LayerNorm statistics, so that folding is actually exercised."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, (BatchNorm, torch.nn.BatchNorm2d)):
                n = m.num_features
                m.running_mean.copy_(torch.randn(n, generator=g) * 0.1)
                m.running_var.copy_(torch.rand(n, generator=g) + 0.5)
                m.weight.copy_(torch.rand(n, generator=g) * 0.4 + 0.8)
                m.bias.copy_(torch.randn(n, generator=g) * 0.05)
            elif isinstance(m, torch.nn.LayerNorm):
                m.weight.copy_(torch.rand(m.weight.shape, generator=g) * 0.4 + 0.8)
                m.bias.copy_(torch.randn(m.bias.shape, generator=g) * 0.05)
    return net


def _inputs(B: int, N: int, dtype=torch.float32, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    x = (torch.rand(B, 1, N, 4, generator=g, dtype=torch.float64) - 0.5).to(dtype)
    i1 = (torch.rand(B, 3, 120, 160, generator=g, dtype=torch.float64) * 255).round().to(dtype)
    i2 = (torch.rand(B, 3, 120, 160, generator=g, dtype=torch.float64) * 255).round().to(dtype)
    return x, i1, i2


@pytest.fixture(scope="module", params=["default", "light"])
def net(request):
    torch.manual_seed(0)
    return _perturb(VSFormer(VSFormerConfig(variant=request.param))).eval()


def test_parameter_counts():
    assert VSFormer().num_parameters() == 2_271_775
    assert VSFormer(VSFormerConfig.light()).num_parameters() == 1_828_159


@pytest.mark.parametrize("B,N", [(1, 16), (2, 17), (1, 101)])
def test_output_contract(net, B, N):
    x, i1, i2 = _inputs(B, N)
    with torch.inference_mode():
        out = net(x, i1, i2)
    assert CONTRACT_KEYS <= set(out)
    N1, N2 = N // 2, N // 2 // 2
    shapes = [o.shape for o in out["logits"]]
    assert shapes == [(B, N), (B, N), (B, N1), (B, N1), (B, N2)]
    assert out["w2"].shape == (B, 2, N2)
    assert out["idx_prune1"].shape == (B, N1) and out["idx_prune2"].shape == (B, N2)
    assert out["knn_it1"].shape == (B, N, 9) and out["knn_it2"].shape == (B, N1, 6)
    assert out["e_hat"].shape == (B, 9) and out["y_hat"].shape == (B, N)
    torch.testing.assert_close(out["e_hat"].norm(dim=1), torch.ones(B))
    for b in range(B):
        assert len(set(out["idx_prune1"][b].tolist())) == N1
        assert torch.equal(out["idx_prune2_orig"][b], out["idx_prune1"][b][out["idx_prune2"][b]])
        # kept order is descending w1
        w1 = out["logits"][1][b][out["idx_prune1"][b]]
        assert torch.all(w1[:-1] >= w1[1:])
    torch.testing.assert_close(out["logits"][4], out["w2"][:, 0])


def test_official_input_layouts_accepted(net):
    x, i1, i2 = _inputs(1, 40)
    with torch.inference_mode():
        a = net(x, i1, i2)
        b = net(x[:, 0], i1[:, None], i2[:, None])  # (B, N, 4) and official (B, 1, 3, H, W)
    assert torch.equal(a["e_hat"], b["e_hat"])


def test_too_few_points_and_bad_inputs(net):
    x, i1, i2 = _inputs(1, 15)
    with pytest.raises(TooFewMatchesError):
        net(x, i1, i2)
    x, i1, i2 = _inputs(1, 32)
    with pytest.raises(ValueError):
        net(x, i1[:, :, :100], i2)
    with pytest.raises(ValueError):
        net(x, i1, i2, inject={"knn": torch.zeros(1)})


def test_float64_and_batch_independence(net):
    net64 = copy.deepcopy(net).double()
    x, i1, i2 = _inputs(2, 64, torch.float64)
    with torch.no_grad():
        both = net64(x, i1, i2)
        one = net64(x[1:], i1[1:], i2[1:])
    assert both["e_hat"].dtype == torch.float64
    for k in ("knn_it1", "idx_prune1", "knn_it2", "idx_prune2"):
        assert torch.equal(both[k][1], one[k][0]), k
    torch.testing.assert_close(both["w2"][1], one["w2"][0], rtol=1e-10, atol=1e-12)


def test_fast_path_equals_reference_path_eval(net):
    fast = copy.deepcopy(net).double()
    ref = copy.deepcopy(net).double().set_fast(False)
    x, i1, i2 = _inputs(2, 150, torch.float64, seed=3)
    with torch.no_grad():
        a = fast(x, i1, i2, intermediates=True)
        b = ref(x, i1, i2, intermediates=True)
    for k in ("knn_it1", "idx_prune1", "knn_it2", "idx_prune2"):
        assert torch.equal(a[k], b[k]), k
    for la, lb in zip(a["logits"], b["logits"]):
        torch.testing.assert_close(la, lb, rtol=1e-9, atol=1e-10)
    for k in ("emb_it1", "visual_cues", "vsfusion_out", "emb_it2", "w2", "y_hat"):
        torch.testing.assert_close(a[k], b[k], rtol=1e-9, atol=1e-10)


@pytest.mark.parametrize("n", [1003, 16])
def test_query_slices_give_the_whole_attention(n):
    """The export's sliced length-similarity attention (bounds i * n // 8, any n) is the
    unsliced plain path up to the float32 rounding of differently blocked products."""
    from vsmatch.model.blocks import attention

    g = torch.Generator().manual_seed(n)
    q, k, v = (torch.randn(1, 4, n, 32, generator=g) for _ in range(3))
    pts = torch.rand(1, n, 4, generator=g)
    whole = attention(q, k, v, pts, fast=False)
    torch.testing.assert_close(attention(q, k, v, pts, fast=False, query_slices=8), whole,
                               rtol=1e-5, atol=1e-6)


def test_injecting_own_decisions_changes_nothing(net):
    x, i1, i2 = _inputs(1, 80, seed=5)
    with torch.inference_mode():
        a = net(x, i1, i2)
        inj = {k: a[k] for k in ("knn_it1", "idx_prune1", "knn_it2", "idx_prune2")}
        b = net(x, i1, i2, inject=inj)
    for la, lb in zip(a["logits"], b["logits"]):
        assert torch.equal(la, lb)
    assert torch.equal(a["e_hat"], b["e_hat"])


def test_training_fast_equals_reference_and_gradients():
    """Train mode: real BatchNorm in both paths; same loss and gradients; CNN BN per image."""
    torch.manual_seed(1)
    fast = _perturb(VSFormer()).double().train()
    ref = copy.deepcopy(fast).set_fast(False)
    x, i1, i2 = _inputs(2, 48, torch.float64, seed=7)

    def loss(o):
        return sum(l.square().mean() for l in o["logits"]) + o["e_hat"][:, :4].square().sum() + o["w2"][:, 1].mean()

    oa, ob = fast(x, i1, i2), ref(x, i1, i2)
    la, lb = loss(oa), loss(ob)
    la.backward()
    lb.backward()
    torch.testing.assert_close(la, lb, rtol=1e-10, atol=1e-12)
    gmax = max(p.grad.abs().max().item() for p in ref.parameters())
    for (name, pa), (_, pb) in zip(fast.named_parameters(), ref.named_parameters()):
        assert pa.grad is not None, f"{name} got no gradient"
        # biases in front of an Instance/BatchNorm have a (numerically noisy) zero gradient
        torch.testing.assert_close(pa.grad, pb.grad, rtol=1e-7, atol=1e-10 * gmax, msg=name)
    for (name, ba), (_, bb) in zip(fast.named_buffers(), ref.named_buffers()):
        torch.testing.assert_close(ba, bb, rtol=1e-9, atol=1e-12, msg=name)
    # the CNN runs once per image, so its BatchNorms saw two batches; the rest one
    assert int(fast.visual.cnn.bn1.num_batches_tracked) == 2
    assert int(fast.embed.bn.num_batches_tracked) == 1
    assert not torch.equal(fast.embed.bn.running_mean, ref.embed.bn.running_mean * 0)


def test_training_gradient_paths():
    """As in the official code: iteration 2 sees iteration 1 only through detached scores and
    the pruning, and e_hat is differentiable through the eigen-solve."""
    torch.manual_seed(2)
    net = VSFormer().train()
    x, i1, i2 = _inputs(2, 40, seed=9)
    out = net(x, i1, i2)
    (out["logits"][2].sum() + out["logits"][4].sum()).backward()
    assert net.context1.global_head.weight.grad is None
    assert net.encoder1[0].conv1.weight.grad is None
    assert net.encoder2[0].conv1.weight.grad is not None
    net.zero_grad(set_to_none=True)
    out = net(x, i1, i2)
    out["e_hat"][:, 0].sum().backward()
    g = net.context2.inlier_predictor.head.weight.grad
    assert g is not None and torch.isfinite(g).all() and g.abs().sum() > 0
    assert not out["y_hat"].requires_grad


def test_load_errors(tmp_path, monkeypatch):
    monkeypatch.setattr(loading_module, "DEFAULT_WEIGHTS", tmp_path / "absent.safetensors")
    with pytest.raises(WeightsError, match="default VSFormer weights not found"):
        load("default")
    with pytest.raises(WeightsError, match="not found"):
        load(tmp_path / "nope.safetensors")
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\x08\x00\x00\x00\x00\x00\x00\x00{}")
    with pytest.raises(WeightsError):
        load(bad)


def test_safetensors_roundtrip(tmp_path, net):
    from safetensors.torch import save_file

    path = tmp_path / "w.safetensors"
    save_file(
        {k: v.contiguous() for k, v in net.state_dict().items()}, str(path),
        metadata={"variant": net.variant, "config": net.config.to_json()},
    )
    back = load(path)
    assert not back.training and back.variant == net.variant
    x, i1, i2 = _inputs(1, 64, seed=11)
    with torch.inference_mode():
        assert torch.equal(back(x, i1, i2)["e_hat"], net(x, i1, i2)["e_hat"])
    wrong = tmp_path / "wrong.safetensors"
    other = "light" if net.variant == "default" else "default"
    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(wrong), metadata={"variant": other})
    with pytest.raises(WeightsError, match="do not fit"):
        load(wrong)


def test_torch_pruner_contract(net):
    from vsmatch.runtime.torch_backend import TorchPruner

    pruner = TorchPruner(net)
    rng = np.random.default_rng(0)
    N = 120
    xn = rng.uniform(-0.5, 0.5, (N, 4)).astype(np.float32)
    img = rng.uniform(0, 255, (3, 120, 160)).astype(np.float32)
    out = pruner(xn, img, img[:, ::-1].copy())
    assert out.scores.shape == (N,) and out.scores.dtype == np.float32
    assert np.all((out.scores >= 0) & (out.scores <= 1))
    assert out.E.shape == (3, 3) and out.E.dtype == np.float64
    assert out.kept.dtype == np.int64 and out.kept.shape == (N // 4,)
    assert np.all(np.diff(out.scores[out.kept]) <= 0)
    assert out.epi.shape == (N,) and out.epi.dtype == np.float64


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu(net):
    x, i1, i2 = _inputs(2, 300, torch.float64, seed=13)
    cpu = copy.deepcopy(net).double()
    gpu = copy.deepcopy(net).double().cuda()
    with torch.no_grad():
        a = cpu(x, i1, i2)
        b = gpu(x.cuda(), i1.cuda(), i2.cuda())
    assert torch.equal(a["idx_prune2_orig"], b["idx_prune2_orig"].cpu())
    torch.testing.assert_close(a["w2"], b["w2"].cpu(), rtol=1e-8, atol=1e-9)
    with torch.inference_mode():
        o = copy.deepcopy(net).cuda()(x.float().cuda(), i1.float().cuda(), i2.float().cuda())
    assert o["e_hat"].is_cuda and torch.isfinite(o["e_hat"]).all()


@pytest.mark.slow
def test_model_speed_bench_runs(repo_root):
    """bench/model_speed.py end to end on a tiny N (figures not asserted: wall time is noise)."""
    import json
    import subprocess
    import sys

    r = subprocess.run(
        [sys.executable, str(repo_root / "bench" / "model_speed.py"), "--sizes", "64", "--repeats", "1",
         "--floor"],
        capture_output=True, text=True, timeout=600, cwd=str(repo_root),
    )
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    row = summary["rows"][0]
    assert row["N"] == 64 and row["wall_ms"]["fp32"] > 0 and row["cpu_ratio_vs_fp32"]["fp32"] == 1.0
    assert row["floor"]["ops"] > 0 and row["floor"]["gemm_gflop"] > 0 and row["floor"]["floor_ms"] > 0


def test_gemm_floor_counts_and_replays_every_product(repo_root):
    """bench/model_speed.py --floor: the products of a forward are found with their shapes
    (FLOPs as counted by hand) and replayed alone; other operations are left out."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("model_speed", repo_root / "bench" / "model_speed.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    a, b, c = torch.randn(64, 32), torch.randn(32, 16), torch.randn(3, 8, 5)
    fl = bench.gemm_floor_ms(lambda: (torch.mm(a, b).relu(), torch.bmm(c, c.transpose(1, 2))), repeats=3)
    assert fl["ops"] == 2
    assert fl["gemm_gflop"] == pytest.approx((2 * 64 * 32 * 16 + 2 * 3 * 8 * 5 * 8) / 1e9)
    assert fl["conv_ms"] == 0 and fl["floor_ms"] == pytest.approx(fl["gemm_ms"]) and fl["gemm_ms"] > 0
    assert fl["peak_gflops_per_s"] > 0
    assert fl["floor_at_peak_ms"] == pytest.approx(1e3 * fl["gemm_gflop"] / fl["peak_gflops_per_s"])
