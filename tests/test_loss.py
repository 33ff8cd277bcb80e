"""The training loss against values computed by hand from reference §4."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from vsmatch.errors import IntrinsicsError
from vsmatch.training.loss import (
    LossConfig,
    MatchLoss,
    classification_term,
    essential_term,
    label_threshold,
    stage_labels,
)


def _sig(z: float) -> float:
    return 1.0 / (1.0 + math.exp(-z))


def _bce(z: float, label: float, pw: float) -> float:
    """BCE-with-logits of one element with pos_weight pw (PyTorch's definition)."""
    return -(pw * label * math.log(_sig(z)) + (1 - label) * math.log(1 - _sig(z)))


def test_classification_term_hand_values_balanced():
    # d: positive deep inside (0), negative (2e-4), positive at 5e-5. 2 pos, 1 neg -> pw = 1.
    logit = torch.tensor([[2.0, -1.0, 0.5]], dtype=torch.float64)
    d = torch.tensor([[0.0, 2e-4, 5e-5]], dtype=torch.float64)
    tau = [math.exp(-1.0), 1.0, math.exp(-0.5)]  # exp(-|d - 1e-4| / 1e-4) for positives
    want = (_bce(tau[0] * 2.0, 1, 1) + _bce(-1.0, 0, 1) + _bce(tau[2] * 0.5, 1, 1)) / 3
    got = classification_term(logit, d).item()
    assert got == pytest.approx(want, rel=1e-12)


def test_classification_term_hand_values_pos_weight_and_rows():
    # Row 0: 1 pos, 3 neg -> pw 3. Row 1: no positive at all -> pos count clamped to 1, pw = 4.
    logit = torch.tensor([[1.0, 0.0, -2.0, 3.0], [0.5, -0.5, 1.5, -1.5]], dtype=torch.float64)
    d = torch.tensor([[1e-5, 2e-4, 3e-4, 5e-4], [1.0, 2.0, 3.0, 4.0]], dtype=torch.float64)
    t0 = math.exp(-abs(1e-5 - 1e-4) / 1e-4)
    terms = [_bce(t0 * 1.0, 1, 3), _bce(0.0, 0, 3), _bce(-2.0, 0, 3), _bce(3.0, 0, 3)]
    terms += [_bce(z, 0, 4) for z in (0.5, -0.5, 1.5, -1.5)]
    assert classification_term(logit, d).item() == pytest.approx(sum(terms) / 8, rel=1e-12)


def test_essential_term_hand_values_and_clamp():
    # R = I, t = x: E = [t]x. x1 = (0,0): x2 = (0,0.1) gives 0.1^2 * (1 + 1) = 0.02; x2 = (0,0.5)
    # gives 0.5 -> clamped to 0.1. Mean 0.06. E's scale and sign do not matter.
    E = torch.tensor([[0, 0, 0, 0, 0, -1, 0, 1, 0]], dtype=torch.float64) * -3.0
    vp = torch.tensor([[[0.0, 0.0, 0.0, 0.1], [0.0, 0.0, 0.0, 0.5]]], dtype=torch.float64)
    assert essential_term(E, vp).item() == pytest.approx(0.06, rel=1e-12)


def _fake_out(B: int = 2, N: int = 8, seed: int = 0) -> tuple[dict, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    N1, N2 = N // 2, N // 4
    idx1 = torch.stack([torch.randperm(N, generator=g)[:N1] for _ in range(B)])
    idx2 = torch.stack([torch.randperm(N1, generator=g)[:N2] for _ in range(B)])
    out = {
        "logits": [torch.randn(B, n, generator=g, dtype=torch.float64, requires_grad=True)
                   for n in (N, N, N1, N1, N2)],
        "idx_prune1": idx1,
        "idx_prune2_orig": torch.gather(idx1, 1, idx2),
        "e_hat": torch.randn(B, 9, generator=g, dtype=torch.float64, requires_grad=True),
    }
    y = torch.rand(B, N, generator=g, dtype=torch.float64) * 3e-4
    vp = torch.randn(B, 400, 4, generator=g, dtype=torch.float64) * 0.3
    return out, y, vp


def test_stage_labels_gather_y_with_the_pruning_indices():
    out, y, _ = _fake_out()
    labels = stage_labels(out, y)
    assert [tuple(t.shape) for t in labels] == [(2, 8), (2, 8), (2, 4), (2, 4), (2, 2)]
    for b in range(2):
        for j, i in enumerate(out["idx_prune1"][b].tolist()):
            assert labels[2][b, j] == y[b, i] and labels[3][b, j] == y[b, i]
        for j, i in enumerate(out["idx_prune2_orig"][b].tolist()):
            assert labels[4][b, j] == y[b, i]


def test_match_loss_sums_five_sets_and_switches_essential_on_at_warmup():
    out, y, vp = _fake_out()
    loss = MatchLoss(LossConfig(essential_warmup=100))
    labels = stage_labels(out, y)
    cls = sum(classification_term(l, d).item() for l, d in zip(out["logits"], labels))
    ess = essential_term(out["e_hat"], vp).item()
    before, tb = loss(out, y, vp, step=99)
    after, ta = loss(out, y, vp, step=100)
    assert before.item() == pytest.approx(cls, rel=1e-12)
    assert after.item() == pytest.approx(cls + 0.5 * ess, rel=1e-12)
    assert tb["ess_on"] == 0.0 and ta["ess_on"] == 1.0
    assert tb["ess"] == pytest.approx(ess) and ta["cls"] == pytest.approx(cls)
    assert [tb[f"cls{i}"] for i in range(5)] == pytest.approx(
        [classification_term(l, d).item() for l, d in zip(out["logits"], labels)])


def test_gradients_flow_to_logits_and_e_hat_only_when_on():
    out, y, vp = _fake_out()
    loss = MatchLoss(LossConfig(essential_warmup=1))
    total, _ = loss(out, y, vp, step=0)
    total.backward()
    assert all(l.grad is not None and l.grad.abs().sum() > 0 for l in out["logits"])
    assert out["e_hat"].grad is None  # essential term off: no gradient into the 8-point path
    out2, y2, vp2 = _fake_out()
    loss(out2, y2, vp2, step=1)[0].backward()
    assert out2["e_hat"].grad is not None and out2["e_hat"].grad.abs().sum() > 0


def test_label_threshold_in_pixels_is_the_official_term_at_that_threshold():
    # (P / f)^2 at the mean focal length of both cameras.
    K0 = [[1000.0, 0, 320], [0, 1000.0, 240], [0, 0, 1]]
    K1 = [[3000.0, 0, 320], [0, 3000.0, 240], [0, 0, 1]]
    assert label_threshold(K0, K1, 2.0) == pytest.approx((2.0 / 2000.0) ** 2, rel=1e-12)
    with pytest.raises(IntrinsicsError, match="focal"):
        label_threshold(np.zeros((3, 3)), np.zeros((3, 3)), 2.0)
    # A per-sample threshold th equals the official term on d scaled by 1e-4 / th, row by row:
    # the labels, the class balance and the temperature all follow the threshold.
    out, y, vp = _fake_out(B=2, N=8)
    th = torch.tensor([4e-6, 2.5e-4], dtype=torch.float64)
    labels = stage_labels(out, y)
    for logit, d in zip(out["logits"], labels):
        got = classification_term(logit, d, th[:, None]).item()
        rows = [classification_term(logit[b:b + 1], d[b:b + 1] * (1e-4 / th[b])).item() for b in range(2)]
        assert got == pytest.approx(sum(rows) / 2, rel=1e-9)
    loss = MatchLoss(LossConfig(essential_warmup=100))
    _, t_th = loss(out, y, vp, step=0, th=th)
    _, t_off = loss(out, y, vp, step=0)
    assert t_th["cls0"] == pytest.approx(classification_term(out["logits"][0], y, th[:, None]).item())
    assert t_th["cls0"] != pytest.approx(t_off["cls0"])  # the threshold reaches the loss
    assert MatchLoss()(out, y, vp, step=0, th=torch.full((2,), 1e-4, dtype=torch.float64))[1]["cls"] == \
        pytest.approx(t_off["cls"], rel=1e-12)  # 1e-4 per sample is the official loss
