"""ContextFormer: local graph context + global length-similarity attention + pruning.

Official ``ContextFormer`` (``models/vsformer.py:270-349``) with ``knn`` /
``get_graph_feature`` (``:79-110``), ``GAB`` (``:113-201``) and ``AnnularConv`` (``:204-234``).
One iteration on n correspondences with features f (B, n, C) and coordinates x (B, n, 4):

    kNN in feature space (k = 9 or 6, self included)                    idx (B, n, k)
    GAB: edge embedding of cat(f_i, f_i - f_j), three gates, PointCNs    (B, n, k, C)
    AnnularConv: neighbour slots in groups of 3, then all groups -> 1    (B, n, C)
    encoder: 4 ResBlocks                                                 (B, n, C) -> w0 (B, n)
    TransformerLayer with length-similarity attention                   (B, n, C)
    ResBlock(cat(local, global)) -> w1 (B, n)                           pruning score
    prune: keep the n // 2 best by w1, in descending-w1 order            (B, n // 2)
    predict (iteration 2): inlier predictor on the kept features -> w2 (B, 2, n // 2)
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .blocks import (BatchNorm, FastModule, LinearBN, PointCN, ResBlock, TransformerLayer, full_precision,
                     instance_norm)

__all__ = [
    "knn_indices",
    "gather_points",
    "GraphAttentionBlock",
    "AnnularConv",
    "ContextFormer",
    "InlierPredictor",
]


def knn_indices(f: Tensor, k: int) -> Tensor:
    """k nearest neighbours in feature space, exactly as the official ``knn``.

    f: (B, n, C) -> (B, n, k) int64, nearest first.  The score is the negative squared distance
    in the official expression order, (-|f_j|^2 + 2 f_i.f_j) - |f_i|^2, and ``topk`` runs over
    the full row including i itself, so self is first unless a duplicate ties it (§10.2).
    """
    xx = f.square().sum(-1, keepdim=True)  # (B, n, 1)
    # Official: inner = -2 f f^T; score = -xx^T - inner - xx.  (-a) - (-2m) rounds exactly
    # like 2m - a, and the scaling by 2 is exact, so this in-place form is bit-identical.
    score = torch.bmm(f, f.transpose(1, 2)).mul_(2).sub_(xx.transpose(1, 2)).sub_(xx)  # (B, n, n)
    return score.topk(k, dim=-1)[1]


def gather_points(t: Tensor, idx: Tensor) -> Tensor:
    """Rows of t at idx, per sample.  t: (B, n, ...), idx: (B, *S) int64 -> (B, *S, ...)."""
    B = t.shape[0]
    flat = idx.reshape(B, -1)
    out = t[torch.arange(B, device=t.device)[:, None], flat]  # (B, prod(S), ...)
    return out.reshape(*idx.shape, *t.shape[2:])


class _Gate(FastModule):
    """Attention MLP of the GAB: Linear, BN, GELU, Linear, BN, sigmoid (official ``*_att``).

    (..., C) -> (..., C).  The hidden width is C // 4 for the neighbour/channel gates and a
    hard-coded 3 for the spatial gate (k -> 3 -> k).
    """

    def __init__(self, channels: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = LinearBN(channels, hidden, act="gelu")
        self.fc2 = LinearBN(hidden, channels, act=None)

    def forward(self, x: Tensor) -> Tensor:
        return torch.sigmoid(self.fc2(self.fc1(x)))


def _mean_max(x: Tensor, dim: int) -> Tensor:
    """The pooling of every GAB gate: mean + max over ``dim`` (summed, one shared MLP)."""
    return x.mean(dim, keepdim=True) + x.amax(dim, keepdim=True)


class GraphAttentionBlock(FastModule):
    """GAB: f (B, n, C), idx (B, n, k) -> G (B, n, k, C).

    1. G = BN(IN(Linear(cat(f_i, f_i - f_j))))  (IN eps 1e-5 over (n, k), no activation).
    2. spatial_att: pool over channels -> (B, n, k); MLP over the k slots; G = G * a + G.
    3. neighbor_att: H = pointcn1(G); pool over points -> (B, 1, k, C); G = H * a + G.
    4. channel_att: H = pointcn2(G); pool over neighbours -> (B, n, 1, C); G = H * a + G.
    Names follow the official code; how they map to the paper's three attentions is unconfirmed.

    Fast path: W [f_i; f_i - f_j] = (W_a + W_b) f_i - W_b f_j, so the 2C -> C embedding is
    projected per point and gathered, never building the (B, n, k, 2C) edge tensor.
    """

    def __init__(self, channels: int, k: int) -> None:
        super().__init__()
        self.k = k
        self.embed = nn.Linear(2 * channels, channels)
        self.embed_bn = BatchNorm(channels)
        self.spatial_att = _Gate(k, 3)
        self.neighbor_att = _Gate(channels, channels // 4)
        self.channel_att = _Gate(channels, channels // 4)
        self.pointcn1 = PointCN(channels)
        self.pointcn2 = PointCN(channels)

    def edge_embedding(self, f: Tensor, idx: Tensor) -> Tensor:
        """Linear(cat(f_i, f_i - f_j)) before the norms: (B, n, C), (B, n, k) -> (B, n, k, C)."""
        C = f.shape[-1]
        if self.fast:
            w_a, w_b = self.embed.weight[:, :C], self.embed.weight[:, C:]
            # The bias is kept outside eval: the InstanceNorm removes it, but training is exact.
            center = F.linear(f, w_a + w_b, None if self.fused else self.embed.bias)  # (B, n, C)
            nbr = gather_points(F.linear(f, w_b), idx)  # (B, n, k, C)
            return center[:, :, None] - nbr
        fj = gather_points(f, idx)  # (B, n, k, C)
        fi = f[:, :, None].expand_as(fj)
        return self.embed(torch.cat([fi, fi - fj], dim=-1))

    def forward(self, f: Tensor, idx: Tensor) -> Tensor:
        g = self.edge_embedding(f, idx)
        if self.fused:
            g = instance_norm(g, (1, 2), 1e-5, *self.embed_bn.folded())
        else:
            g = self.embed_bn(instance_norm(g, (1, 2), 1e-5))
        a = self.spatial_att(_mean_max(g, -1).squeeze(-1))  # (B, n, k)
        g = g * (a[..., None] + 1)  # G * a + G
        h = self.pointcn1(g)
        g = h * self.neighbor_att(_mean_max(h, 1)) + g
        h = self.pointcn2(g)
        return h * self.channel_att(_mean_max(h, 2)) + g


class AnnularConv(FastModule):
    """Annular aggregation of the k neighbour slots: (B, n, k, C) -> (B, n, C).

    conv1 = official Conv2d(C, C, (1, 3), stride (1, 3)) + BN + GELU: slots 0-2, 3-5, 6-8 (k = 9)
    or 0-2, 3-5 (k = 6) are each mixed into one; conv2 = Conv2d(C, C, (1, k/3)) + BN + GELU mixes
    the k/3 rings into one.  Written as Linear layers over the slot-major concatenation
    (slot s, channel c -> s * C + c).  The order of the slots matters (nearest first).
    """

    def __init__(self, channels: int, k: int) -> None:
        super().__init__()
        if k % 3:
            raise ValueError("AnnularConv needs k divisible by 3")
        self.rings = k // 3
        self.conv1 = LinearBN(3 * channels, channels, act="gelu")
        self.conv2 = LinearBN(self.rings * channels, channels, act="gelu")

    def forward(self, g: Tensor) -> Tensor:
        B, n, k, C = g.shape
        h = self.conv1(g.reshape(B, n, self.rings, 3 * C))  # (B, n, k/3, C)
        return self.conv2(h.reshape(B, n, self.rings * C))


class InlierPredictor(FastModule):
    """ResBlock + Linear C -> 2: (B, n2, C) -> (B, n2, 2); channel 0 the inlier logit,
    channel 1 the log-weight of the eight-point solve."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.block = ResBlock(channels, channels)
        self.head = nn.Linear(channels, 2)

    def forward(self, f: Tensor) -> Tensor:
        # The head in float32 under autocast: channel 1 is the eight-point log-weight.
        return full_precision(self.head, self.block(f))


def keep_count(n: int, ratio: float) -> int:
    """Number of correspondences a pruning keeps: ``n // 2`` for the official ratio 0.5.

    The official ``int(n * 0.5)`` is the same number, but integer division keeps the size a
    symbolic function of n when the graph is traced or exported.
    """
    if ratio == 0.5:
        return n // 2
    return max(1, int(n * ratio))


class ContextFormer(FastModule):
    """One ContextFormer iteration.

    forward(f (B, n, C), x (B, n, 4), knn=None, keep=None) -> dict with
        ``knn`` (B, n, k), ``w0`` (B, n) local logit, ``w1`` (B, n) global logit,
        ``idx`` (B, n1) kept positions (descending w1; n1 = n // 2), ``features`` (B, n, C)
        (the input of the w1 head); with ``predict``: ``w2`` (B, 2, n1) on the kept points.
    ``knn`` / ``keep`` inject the discrete decisions (float32 fidelity tests).
    """

    def __init__(
        self,
        channels: int = 128,
        k: int = 9,
        heads: int = 4,
        keep_ratio: float = 0.5,
        predict: bool = False,
    ) -> None:
        super().__init__()
        self.k = k
        self.keep_ratio = keep_ratio
        self.gab = GraphAttentionBlock(channels, k)
        self.aggregator = AnnularConv(channels, k)
        self.encoder = nn.ModuleList(ResBlock(channels, channels) for _ in range(4))
        self.local_head = nn.Linear(channels, 1)  # official linear_0 -> w0
        self.transformer = TransformerLayer(channels, heads)
        self.fuse = ResBlock(2 * channels, channels, proj=True)  # official resnet_block
        self.global_head = nn.Linear(channels, 1)  # official linear_1 -> w1
        self.inlier_predictor = InlierPredictor(channels) if predict else None

    def forward(
        self,
        f: Tensor,
        x: Tensor,
        knn: Tensor | None = None,
        keep: Tensor | None = None,
    ) -> dict[str, Tensor]:
        n = f.shape[1]
        if knn is None:
            # Discrete decision: no gradient flows through the kNN selection.
            with torch.no_grad():
                knn = full_precision(lambda t: knn_indices(t, self.k), f.detach())
        out = self.aggregator(self.gab(f, knn))  # (B, n, C)
        for blk in self.encoder:
            out = blk(out)
        # Both logit heads in float32 (full_precision): w1 decides the pruning.
        w0 = full_precision(self.local_head, out).squeeze(-1)
        glob = self.transformer(out, pts=x[..., :4])
        out = self.fuse(torch.cat([out, glob], dim=-1))
        w1 = full_precision(self.global_head, out).squeeze(-1)
        if keep is None:
            # Official: full descending torch.sort, first n // 2; topk(sorted) is the same
            # selection and order whenever the scores have no ties.
            keep = w1.detach().topk(keep_count(n, self.keep_ratio), dim=-1, sorted=True)[1]
        res = {"knn": knn, "w0": w0, "w1": w1, "idx": keep, "features": out}
        if self.inlier_predictor is not None:
            w2 = self.inlier_predictor(gather_points(out, keep))  # (B, n1, 2)
            res["w2"] = w2.transpose(1, 2)
        return res
