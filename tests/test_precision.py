"""Reduced-precision network path (vsmatch.runtime.precision): the 'auto' rule, the float32
guards of the discrete decisions under autocast, and the accuracy guard of the default path."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from conftest import network_input, prune, run_cli
from vsmatch.errors import VsmatchError
from vsmatch.model import DEFAULT_WEIGHTS, VSFormer
from vsmatch.runtime import get_pruner
from vsmatch.runtime.precision import (MIN_KEPT_AGREEMENT, bf16_hardware, check_passes, kept_agreement,
                                       resolve_precision, weights_digest)
from vsmatch.runtime.torch_backend import TorchPruner

AMX = frozenset({"avx512f", "amx_bf16", "amx_tile"})
PLAIN = frozenset({"avx2", "fma"})


def _record(tmp_path, weights, passed: bool):
    checks = tmp_path / "checks.json"
    checks.write_text(json.dumps({weights_digest(weights): {"bf16": {"passed": passed}}}))
    return checks


def test_auto_rule(tmp_path):
    w = tmp_path / "w.safetensors"
    w.write_bytes(b"weights")
    other = tmp_path / "other.safetensors"
    other.write_bytes(b"retrained")
    passed, failed = _record(tmp_path, w, True), tmp_path / "failed.json"
    failed.write_text(json.dumps({weights_digest(w): {"bf16": {"passed": False}}}))
    assert resolve_precision("auto", w, flags=AMX, checks_file=passed).precision == "bf16"
    # any missing condition gives float32, with the reason
    assert resolve_precision("auto", w, flags=PLAIN, checks_file=passed).precision == "fp32"
    assert "AMX" in resolve_precision("auto", w, flags=PLAIN, checks_file=passed).reason
    assert resolve_precision("auto", w, flags=AMX, checks_file=failed).reason.endswith("failed for these weights")
    assert resolve_precision("auto", other, flags=AMX, checks_file=passed).precision == "fp32"
    assert resolve_precision("auto", None, flags=AMX, checks_file=passed).precision == "fp32"
    assert resolve_precision("auto", w, device="cuda", flags=AMX, checks_file=passed).precision == "fp32"
    # explicit choices are honoured on the CPU
    assert resolve_precision("fp32", w, flags=AMX, checks_file=passed).precision == "fp32"
    assert resolve_precision("bf16", w, flags=PLAIN, checks_file=failed).precision == "bf16"
    assert "emulated" in resolve_precision("bf16", w, flags=PLAIN, checks_file=failed).reason
    assert resolve_precision("bf16", w, flags=AMX, checks_file=failed).reason == "requested"
    with pytest.raises(VsmatchError):
        resolve_precision("int4", w)
    assert bf16_hardware(frozenset({"avx512_bf16"})) and not bf16_hardware(PLAIN)


def test_accuracy_rule():
    assert kept_agreement(np.arange(100), np.arange(1, 101)) == pytest.approx(0.99)
    assert kept_agreement(np.array([], np.int64), np.array([3])) == 1.0
    assert check_passes(0.99, 70.0, 69.6)
    assert not check_passes(0.97, 70.0, 70.0)  # kept set too different
    assert not check_passes(0.99, 70.0, 69.4)  # AUC@5 lost more than 0.5 points
    assert not check_passes(0.99, None, 70.0)  # no AUC measured: not passed


def test_discrete_decisions_stay_float32_under_autocast():
    torch.manual_seed(0)
    net = VSFormer().eval()
    x = torch.rand(1, 1, 300, 4) - 0.5
    img = (torch.rand(2, 3, 120, 160) * 255).round()
    with torch.inference_mode():
        ref = net(x, img[:1], img[1:])
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = net(x, img[:1], img[1:])
    # the body ran in bfloat16 (the intermediate features differ) ...
    assert not torch.equal(out["logits"][0], ref["logits"][0])
    # ... but every score that is sorted or solved on is float32, E and y_hat float32/64
    for t in out["logits"] + [out["w2"], out["e_hat"], out["y_hat"]]:
        assert t.dtype == torch.float32
    # the kNN under autocast is the float32 kNN of the (upcast) features, not a bf16 product
    from vsmatch.model.blocks import full_precision
    from vsmatch.model.context import knn_indices

    f = torch.randn(1, 400, 128).bfloat16()
    with torch.inference_mode():
        exact = knn_indices(f.float(), 9)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            guarded = full_precision(lambda t: knn_indices(t, 9), f)
            unguarded = knn_indices(f.float(), 9)
    assert torch.equal(guarded, exact)
    assert not torch.equal(unguarded, exact)  # what the guard prevents


def test_onnx_refuses_bf16():
    with pytest.raises(VsmatchError, match="bf16"):
        get_pruner(backend="onnx", onnx="missing.onnx", precision="bf16")
    with pytest.raises(VsmatchError, match="unknown precision"):
        get_pruner(precision="fp16")


def test_default_path_passes_the_accuracy_guard(shared_data):
    """Whatever 'auto' picks for the shipped weights on this CPU must pass the kept-set check
    on real pairs; when it picks float32 it says why (and the bf16 path is still runnable)."""
    auto = TorchPruner("default")
    fp32 = TorchPruner(auto.net, precision="fp32")
    bf16 = TorchPruner(auto.net, precision="bf16")
    assert bf16.precision == "bf16" and fp32.precision == "fp32"
    choice = resolve_precision("auto", DEFAULT_WEIGHTS)
    assert auto.precision == choice.precision and auto.precision_reason == choice.reason
    agreements = []
    for index in (0, 5):
        x, i0, i1 = network_input(shared_data / "strecha", index, auto.side_inputs)
        ref = prune(fp32, x, i0, i1)
        cand = prune(bf16, x, i0, i1)
        assert cand.scores.dtype == np.float32 and cand.E.dtype == np.float64
        agreements.append(kept_agreement(ref.kept, cand.kept))
        if auto.precision == "bf16":
            out = prune(auto, x, i0, i1)
            assert kept_agreement(ref.kept, out.kept) >= MIN_KEPT_AGREEMENT
    assert all(0.5 < a <= 1.0 for a in agreements)
    if auto.precision == "fp32":
        assert choice.reason.startswith(("requested", "auto:"))


def test_cli_precision_option(shared_data, tmp_path):
    from conftest import read_gt_pair

    p = read_gt_pair(shared_data / "strecha", 0)
    k = tmp_path / "K.txt"
    np.savetxt(k, np.asarray(p["K0"]).reshape(3, 3))
    out = tmp_path / "r.json"
    r = run_cli("pair", str(p["image0"]), str(p["image1"]), "--K", str(k), "--precision", "fp32",
                "--json", str(out), "-q")
    assert r.returncode == 0, r.stderr
    assert json.loads(out.read_text())["num_matches"] > 0
    r = run_cli("pair", str(p["image0"]), str(p["image1"]), "--K", str(k), "--precision", "bf16",
                "--backend", "onnx", "--onnx", str(tmp_path / "none.onnx"), "-q")
    assert r.returncode != 0 and "Traceback" not in r.stderr
    assert len([line for line in r.stderr.splitlines() if line.strip()]) == 1
