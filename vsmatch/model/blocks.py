"""Building blocks shared by every VSFormer component.

Layout: the official code keeps point features as (B, C, N, 1) and writes every MLP as a 1x1
``Conv2d``.  Here features are (B, N, C) (or (B, n, k, C) for kNN graphs), every 1x1 conv is an
``nn.Linear`` and normalisations reduce over the point axes.  That is the same arithmetic, but a
1x1 conv becomes one GEMM over contiguous rows and LayerNorm runs on its natural axis.

Every block has two eval-mode paths, chosen by the module attribute ``fast``
(:meth:`vsmatch.model.VSFormer.set_fast` flips it for the whole network):

* ``fast = True`` (default): eval-mode BatchNorm is folded into the neighbouring op (into the
  preceding Linear, or into the affine step of the preceding InstanceNorm), the Linear bias in
  front of an InstanceNorm is skipped (the norm subtracts it again), and attention goes through
  ``scaled_dot_product_attention`` or a query-chunked kernel.
* ``fast = False``: the straightforward eager chain, layer by layer as in the official code.
  It is the reference the fast path is tested and benchmarked against.

In training mode both paths use real BatchNorm (batch statistics, running-stat updates), so
training is exact.  InstanceNorm never has parameters or running statistics (official code): it
is always per-sample.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "FastModule",
    "BatchNorm",
    "LinearBN",
    "ResBlock",
    "PointCN",
    "TransformerLayer",
    "instance_norm",
    "length_similarity",
    "attention",
    "full_precision",
]


def full_precision(fn, *tensors: Tensor):
    """``fn(*tensors)`` outside any autocast region, with bfloat16/float16 inputs cast up to float32.

    The reduced-precision path (``vsmatch.runtime.precision``) runs the network body under
    ``torch.autocast``; what decides something discrete (the kNN graph, the pruning scores, the
    eight-point weights) goes through here so it is computed in float32 (float64 stays float64).
    """
    ups = [t.float() if t.dtype in (torch.bfloat16, torch.float16) else t for t in tensors]
    if not torch.is_autocast_enabled(ups[0].device.type):
        return fn(*ups)
    with torch.autocast(ups[0].device.type, enabled=False):
        return fn(*ups)


class FastModule(nn.Module):
    """Base of the blocks with a fused eval path; ``fast`` selects it (see module docstring)."""

    fast: bool = True

    @property
    def fused(self) -> bool:
        """True when the folded eval-mode arithmetic may be used."""
        return self.fast and not self.training


class BatchNorm(nn.BatchNorm1d):
    """BatchNorm over the last (channel) axis of a (..., C) tensor.

    Statistics are taken over every other axis together, which is what ``BatchNorm2d`` does on
    the official (B, C, N, 1) / (B, C, n, k) tensors (same running-stat update, same unbiased
    running variance), so state_dicts and training behaviour carry over one to one.
    """

    def forward(self, x: Tensor) -> Tensor:  # (..., C) -> (..., C)
        return super().forward(x.reshape(-1, x.shape[-1])).view(x.shape)

    def folded(self) -> tuple[Tensor, Tensor]:
        """Eval-mode BN as ``x * scale + shift`` (each (C,))."""
        scale = self.weight * torch.rsqrt(self.running_var + self.eps)
        return scale, self.bias - self.running_mean * scale


def instance_norm(
    x: Tensor,
    dims: tuple[int, ...],
    eps: float,
    scale: Tensor | None = None,
    shift: Tensor | None = None,
) -> Tensor:
    """InstanceNorm (no affine, biased variance) over ``dims``, optionally followed by a
    per-channel affine ``* scale + shift`` applied in the same pass (a folded eval BatchNorm).

    x: (B, ..., C); dims: the point axes, e.g. (1,) for (B, N, C) or (1, 2) for (B, n, k, C).

    Two passes (mean, then the mean square of the centred values), which is as accurate as
    ``torch.var_mean`` but ~20x faster here: var_mean's Welford kernel is slow when the reduced
    axes are not the innermost one, and in the (B, N, C) layout they never are.
    """
    d = x - x.mean(dim=dims, keepdim=True)
    a = torch.rsqrt(d.square().mean(dim=dims, keepdim=True) + eps)
    if scale is not None:
        a = a * scale
    if not torch.is_grad_enabled() or not d.requires_grad:
        # d is our own temporary: reuse its memory; one fused pass for the affine step.
        return d.mul_(a) if shift is None else torch.addcmul(shift, d, a, out=d)
    return d * a if shift is None else torch.addcmul(shift, d, a)


def _norm_bn(block: FastModule, x: Tensor, bn: BatchNorm, dims: tuple[int, ...], eps: float) -> Tensor:
    """InstanceNorm followed by BatchNorm, fused when the block allows it."""
    if block.fused:
        return instance_norm(x, dims, eps, *bn.folded())
    return bn(instance_norm(x, dims, eps))


class LinearBN(FastModule):
    """1x1 conv + BatchNorm [+ activation]: official ``[Conv, BN, act]`` Sequentials.

    (..., Cin) -> (..., Cout).  Eval/fast: BN folded into the Linear weights (one GEMM).
    """

    def __init__(self, cin: int, cout: int, act: str | None = "gelu") -> None:
        super().__init__()
        self.linear = nn.Linear(cin, cout)
        self.bn = BatchNorm(cout)
        self.act = act

    def _activate(self, x: Tensor) -> Tensor:
        if self.act == "gelu":
            return F.gelu(x)
        if self.act == "relu":
            return F.relu(x)
        return x

    def forward(self, x: Tensor) -> Tensor:
        if self.fused:
            s, t = self.bn.folded()
            y = F.linear(x, self.linear.weight * s[:, None], self.linear.bias * s + t)
        else:
            y = self.bn(self.linear(x))
        return self._activate(y)


class ResBlock(FastModule):
    """Official ``ResNet_Block``: GELU(left(x) + shortcut(x)), with
    left = Linear, IN(1e-5), BN, GELU, Linear, IN(1e-5), BN.

    x: (B, N, Cin) (InstanceNorm over N) or any (B, ..., Cin) with ``dims`` naming the point
    axes -> (B, N, Cout).  ``proj=True`` is the official ``pre=True`` block, whose shortcut is a
    Linear.  With ``pre=False`` the official block still builds a ``right`` conv that never runs;
    it is dropped here (weights_tools discards it when converting).
    """

    def __init__(self, cin: int, cout: int, proj: bool = False) -> None:
        super().__init__()
        if not proj and cin != cout:
            raise ValueError("an identity shortcut needs cin == cout")
        self.conv1 = nn.Linear(cin, cout)
        self.bn1 = BatchNorm(cout)
        self.conv2 = nn.Linear(cout, cout)
        self.bn2 = BatchNorm(cout)
        self.shortcut = nn.Linear(cin, cout) if proj else None

    def forward(self, x: Tensor, dims: tuple[int, ...] = (1,)) -> Tensor:
        if self.fused:
            # The conv biases are dropped: the InstanceNorm right after removes them exactly.
            h = F.gelu(instance_norm(F.linear(x, self.conv1.weight), dims, 1e-5, *self.bn1.folded()))
            h = instance_norm(F.linear(h, self.conv2.weight), dims, 1e-5, *self.bn2.folded())
        else:
            h = F.gelu(_norm_bn(self, self.conv1(x), self.bn1, dims, 1e-5))
            h = _norm_bn(self, self.conv2(h), self.bn2, dims, 1e-5)
        skip = x if self.shortcut is None else self.shortcut(x)
        return F.gelu(h + skip)


class PointCN(FastModule):
    """Pre-activation PointCN of the GAB: IN(1e-3), BN, GELU, Linear, IN(1e-3), BN, GELU, Linear.

    x: (B, n, k, C) kNN-graph features; both InstanceNorms reduce over (n, k) -> (B, n, k, C).
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.bn1 = BatchNorm(channels)
        self.conv1 = nn.Linear(channels, channels)
        self.bn2 = BatchNorm(channels)
        self.conv2 = nn.Linear(channels, channels)

    def forward(self, x: Tensor, dims: tuple[int, ...] = (1, 2)) -> Tensor:
        h = F.gelu(_norm_bn(self, x, self.bn1, dims, 1e-3))
        # conv1's bias is cancelled by the following InstanceNorm; skip it when fused.
        h = F.linear(h, self.conv1.weight) if self.fused else self.conv1(h)
        h = F.gelu(_norm_bn(self, h, self.bn2, dims, 1e-3))
        return self.conv2(h)


# ----------------------------------------------------------------------------- attention


def length_similarity(pts_q: Tensor, pts_k: Tensor) -> Tensor:
    """Official length-similarity: ||p_i - p_j|| - ||q_i - q_j|| in normalised coordinates.

    pts_q: (B, m, 4), pts_k: (B, n, 4) = [x1, y1, x2, y2]  ->  (B, m, n), raw signed
    difference (no abs, no exp; the diagonal is exactly 0).  Computed from coordinate
    differences, not the inner-product expansion, so near points keep their precision.
    """
    # One (B, m, n) difference per coordinate rather than a (B, m, n, 2) tensor summed over its
    # last axis: bit-identical (dx*dx + dy*dy is that sum), and ONNX Runtime's broadcast Sub /
    # ReduceSum on a size-2 inner axis was ~5x slower than plain (m, n) ops.
    def dist(a: Tensor, b: Tensor) -> Tensor:
        dx = a[:, :, None, 0] - b[:, None, :, 0]
        dy = a[:, :, None, 1] - b[:, None, :, 1]
        return (dx * dx + dy * dy).sqrt()

    return dist(pts_q[..., 0:2], pts_k[..., 0:2]) - dist(pts_q[..., 2:4], pts_k[..., 2:4])


def _length_similarity_t(cq: Tensor, ck: Tensor) -> Tensor:
    """:func:`length_similarity` from coordinate-major inputs, cq: (B, 4, m), ck: (B, 4, n).

    The same differences, but every operand is a contiguous (B, m, n) plane and ``hypot``
    fuses square, sum and root (equal to within an ulp): 2.5x faster in eager PyTorch.
    """
    d1 = torch.hypot(cq[:, 0, :, None] - ck[:, 0, None, :], cq[:, 1, :, None] - ck[:, 1, None, :])
    d2 = torch.hypot(cq[:, 2, :, None] - ck[:, 2, None, :], cq[:, 3, :, None] - ck[:, 3, None, :])
    return d1.sub_(d2)


def attention(
    q: Tensor,
    k: Tensor,
    v: Tensor,
    pts: Tensor | None = None,
    fast: bool = True,
    chunk_elems: int = 1 << 21,
    query_slices: int | None = None,
) -> Tensor:
    """Multi-head attention, with the official length-similarity modulation when ``pts`` is given.

    q: (B, h, m, d), k, v: (B, h, n, d); pts: (B, n, 4) point coordinates of the (self-)
    attention tokens (m == n) or None.  Returns (B, h, m, d).

    Without ``pts``: softmax(q k^T / sqrt(d)) v (plain softmax) -- ``F.scaled_dot_product_attention``.
    With ``pts``: softmax_j(L_ij * (q_i . k_j) / sqrt(d)) v, L = :func:`length_similarity` shared
    by all heads.  The modulation multiplies the logits, so it is not an additive SDPA mask; the
    fast path computes it in query chunks of about ``chunk_elems`` scores, so memory stays
    O(chunk) and L is never stored whole (N = 4000 would need 256 MB per head in float32).
    ``query_slices`` (the plain path, for the ONNX export): the same in that many query slices
    with bounds ``i * m // query_slices``, which stay symbolic in m when traced, so one graph
    serves every N.
    """
    scale = 1.0 / math.sqrt(q.shape[-1])
    if pts is None:
        if fast:
            return F.scaled_dot_product_attention(q, k, v)
        return torch.softmax(q @ k.transpose(-1, -2) * scale, dim=-1) @ v
    if not fast:
        m = q.shape[2]
        outs = []
        for i in range(query_slices or 1):
            a, b = (i * m // query_slices, (i + 1) * m // query_slices) if query_slices else (0, m)
            scores = q[:, :, a:b] @ k.transpose(-1, -2) * scale
            scores = length_similarity(pts[:, a:b], pts)[:, None] * scores
            outs.append(torch.softmax(scores, dim=-1) @ v)
        return outs[0] if len(outs) == 1 else torch.cat(outs, dim=2)
    B, h, m, _ = q.shape
    n = k.shape[2]
    step = max(1, min(m, chunk_elems // max(1, B * h * n)))
    kt = k.transpose(-1, -2)
    coords = pts.transpose(1, 2).contiguous()  # (B, 4, n)
    outs = []
    inplace = not torch.is_grad_enabled() or not (q.requires_grad or k.requires_grad)
    for s in range(0, m, step):
        e = min(m, s + step)
        scores = q[:, :, s:e] @ kt  # (B, h, c, n)
        lsim = _length_similarity_t(coords[:, :, s:e], coords).mul_(scale)[:, None]  # (B, 1, c, n)
        if inplace:
            scores.mul_(lsim)
            scores = torch.softmax(scores, dim=-1)
        else:
            scores = torch.softmax(scores * lsim, dim=-1)
        outs.append(scores @ v)
    return outs[0] if len(outs) == 1 else torch.cat(outs, dim=2)


class TransformerLayer(FastModule):
    """Official ``TransformerLayer`` (post-norm, FFN width 2C, no dropout, no positional code).

    x: (B, n, C) -> (B, n, C):
        h = LayerNorm(out_proj(MHA(x, x)) + x);  out = LayerNorm(h + ffn2(GELU(ffn1(h)))).
    Heads split channels as ``(h c)``: head i uses channels i*C/h ... (i+1)*C/h - 1.
    ``pts`` (B, n, 4) switches on the length-similarity modulation (ContextFormer); without it
    the attention is plain softmax (VSFusion).
    """

    #: query slices of the plain path's length-similarity attention (``attention``); the ONNX
    #: export sets it, so the graph never holds the whole (h, N, N) score tensor.
    query_slices: int | None = None

    def __init__(self, channels: int, heads: int) -> None:
        super().__init__()
        if channels % heads:
            raise ValueError("channels must be divisible by heads")
        self.heads = heads
        self.q_proj = nn.Linear(channels, channels)
        self.k_proj = nn.Linear(channels, channels)
        self.v_proj = nn.Linear(channels, channels)
        self.out_proj = nn.Linear(channels, channels)
        self.norm1 = nn.LayerNorm(channels)
        self.ffn1 = nn.Linear(channels, 2 * channels)
        self.ffn2 = nn.Linear(2 * channels, channels)
        self.norm2 = nn.LayerNorm(channels)

    def _split(self, t: Tensor) -> Tensor:  # (B, n, C) -> (B, h, n, C/h)
        B, n, C = t.shape
        return t.view(B, n, self.heads, C // self.heads).transpose(1, 2)

    def forward(self, x: Tensor, pts: Tensor | None = None) -> Tensor:
        B, n, C = x.shape
        if self.fast:
            # One GEMM for q, k and v.
            w = torch.cat([self.q_proj.weight, self.k_proj.weight, self.v_proj.weight])
            b = torch.cat([self.q_proj.bias, self.k_proj.bias, self.v_proj.bias])
            q, k, v = F.linear(x, w, b).split(C, dim=-1)
        else:
            q, k, v = self.q_proj(x), self.k_proj(x), self.v_proj(x)
        ctx = attention(self._split(q), self._split(k), self._split(v), pts, fast=self.fast,
                        query_slices=self.query_slices)
        ctx = ctx.transpose(1, 2).reshape(B, n, C)
        h = self.norm1(self.out_proj(ctx) + x)
        return self.norm2(h + self.ffn2(F.gelu(self.ffn1(h))))
