"""VSFusion: fusing spatial cues (correspondences) with visual cues (paper: "visual-spatial fusion").

Official ``VSFusion`` (``models/vsformer.py:410-437``), with the OANet-style ``diff_pool`` /
``diff_unpool`` (``:237-267``), and ``VSFusion_Light`` (``models/vsformer_light.py``).

Default variant, N1 correspondences, M = 1200 visual tokens = M pool clusters:

    spatial (B, N1, C) --pool: S = softmax_N1(Linear(ReLU(BN(IN(spatial)))))--> (B, M, C)
    cat(pooled, visual) over tokens                                         (B, 2M, C)
    TransformerLayer, plain softmax self-attention over the 2M tokens        (B, 2M, C)
    spatial' = pooled + first M tokens, visual' = visual + last M tokens
    fused = ResBlock_s(spatial') + ResBlock_v(visual')                       (B, M, C)
    unpool: S' = softmax_M(Linear(GELU(BN(IN(spatial))))), out = S' fused    (B, N1, C)

Light variant: one cross-attention, spatial cues query the visual cues (B, N1, C).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .blocks import BatchNorm, FastModule, ResBlock, TransformerLayer, instance_norm
from .visual import CrossAttention

__all__ = ["SoftAssignment", "VSFusion", "VSFusionLight"]


class SoftAssignment(FastModule):
    """Assignment logits of diff_pool / diff_unpool: IN(1e-3), BN, act, Linear C -> M.

    x: (B, N1, C) -> (B, N1, M) logits (the caller takes the softmax over the axis it needs).
    The official pool uses ReLU, the unpool GELU.
    """

    def __init__(self, channels: int, clusters: int, act: str) -> None:
        super().__init__()
        self.bn = BatchNorm(channels)
        self.conv = nn.Linear(channels, clusters)
        self.act = F.relu if act == "relu" else F.gelu

    def forward(self, x: Tensor) -> Tensor:
        if self.fused:
            h = instance_norm(x, (1,), 1e-3, *self.bn.folded())
        else:
            h = self.bn(instance_norm(x, (1,), 1e-3))
        return self.conv(self.act(h))


class VSFusion(FastModule):
    """Default VSFusion.  spatial (B, N1, C), visual (B, M, C) -> (B, N1, C)."""

    def __init__(self, channels: int = 128, clusters: int = 1200, heads: int = 4) -> None:
        super().__init__()
        self.clusters = clusters
        self.pool = SoftAssignment(channels, clusters, act="relu")
        self.transformer = TransformerLayer(channels, heads)
        self.encoder_spatial = ResBlock(channels, channels)
        self.encoder_visual = ResBlock(channels, channels)
        self.unpool = SoftAssignment(channels, clusters, act="gelu")

    def forward(self, spatial: Tensor, visual: Tensor) -> Tensor:
        M = self.clusters
        # Each cluster is a convex combination of correspondences (softmax over N1); the pooled
        # values are the raw spatial cues, the norm/act chain only makes the weights (§10.7).
        s = torch.softmax(self.pool(spatial), dim=1)  # (B, N1, M)
        pooled = s.transpose(1, 2) @ spatial  # (B, M, C)
        t = self.transformer(torch.cat([pooled, visual], dim=1))  # (B, 2M, C)
        sp = pooled + t[:, :M]
        vi = visual + t[:, M:]
        fused = self.encoder_spatial(sp) + self.encoder_visual(vi)  # (B, M, C)
        s2 = torch.softmax(self.unpool(spatial), dim=2)  # (B, N1, M), over the clusters
        return s2 @ fused


class VSFusionLight(FastModule):
    """Light VSFusion: one single-head cross-attention, spatial (B, N1, C) queries visual (B, M, C)."""

    def __init__(self, channels: int = 128) -> None:
        super().__init__()
        self.cross = CrossAttention(channels, merge=False)

    def forward(self, spatial: Tensor, visual: Tensor) -> Tensor:
        return self.cross(spatial, visual)
