"""VCExtractor: visual cues from the two images (paper: "visual cues extractor").

Official ``VCExtractor`` (``models/vsformer.py:384-407``) and its truncated ResNet-34
(``models/resnet34.py``): stem + layer1 only, not pretrained, no torchvision.

    img1, img2 (B, 3, 120, 160) raw RGB 0-255
      -> cnn (shared, run on each image separately)      (B, 64, 30, 40) each
      -> tokens, row-major h*40 + w                        (B, 1200, 64) each
      -> CrossAttention: image 1 queries image 2, 1 head   (B, 1200, 64)
      -> MLP 64 -> 96 -> 128 (BN, ReLU)                    (B, 1200, 128) = visual cues F_v
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .blocks import FastModule, LinearBN

__all__ = ["BasicBlock", "ResNetStem", "CrossAttention", "VCExtractor"]


def _conv_bn(block: FastModule, x: Tensor, conv: nn.Conv2d, bn: nn.BatchNorm2d) -> Tensor:
    """conv (no bias) + BatchNorm2d; eval/fast folds the BN into the conv weights."""
    if block.fused:
        scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
        w = conv.weight * scale[:, None, None, None]
        return F.conv2d(x, w, bn.bias - bn.running_mean * scale, conv.stride, conv.padding)
    return bn(conv(x))


class BasicBlock(FastModule):
    """ResNet BasicBlock, 64 channels, stride 1, no downsample: ReLU(x + BN(conv(ReLU(BN(conv(x))))))."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(channels)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(channels)

    def forward(self, x: Tensor) -> Tensor:  # (B, C, H, W) -> (B, C, H, W)
        h = F.relu(_conv_bn(self, x, self.conv1, self.bn1))
        return F.relu(_conv_bn(self, h, self.conv2, self.bn2) + x)


class ResNetStem(FastModule):
    """ResNet-34 stem + layer1: conv7x7/2 (no bias), BN, ReLU, maxpool 3/2, 3 BasicBlocks.

    (B, 3, H, W) -> (B, 64, H/4, W/4); 120x160 -> 30x40.
    """

    def __init__(self, channels: int = 64) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, channels, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(channels)
        self.layer1 = nn.Sequential(*[BasicBlock(channels) for _ in range(3)])

    def forward(self, img: Tensor) -> Tensor:
        x = F.relu(_conv_bn(self, img, self.conv1, self.bn1))
        x = F.max_pool2d(x, 3, stride=2, padding=1)
        return self.layer1(x)


class CrossAttention(FastModule):
    """Official ``Cross_Attention`` with one head: tokens ``a`` attend to tokens ``b``.

    a: (B, m, C) queries, b: (B, n, C) keys/values.
        att = softmax(q k^T / sqrt(C)) v, projected by ``out`` (official ``linear``).
    ``merge=True`` (VCExtractor): returns a + merge(cat(a, att)), merge = Linear 2C->2C, BN,
    ReLU, Linear 2C->C (official ``cat_linear``).  ``merge=False`` (light VSFusion, official
    ``vs_flag=True``): returns ``out(att)`` alone; the official light model still builds a
    ``cat_linear`` there that never runs, which is dropped here.
    """

    def __init__(self, channels: int, merge: bool = True) -> None:
        super().__init__()
        self.q_proj = nn.Linear(channels, channels)
        self.k_proj = nn.Linear(channels, channels)
        self.v_proj = nn.Linear(channels, channels)
        self.out = nn.Linear(channels, channels)
        if merge:
            self.merge1 = LinearBN(2 * channels, 2 * channels, act="relu")
            self.merge2 = nn.Linear(2 * channels, channels)
        else:
            self.merge1 = self.merge2 = None

    def forward(self, a: Tensor, b: Tensor) -> Tensor:
        q = self.q_proj(a)
        if self.fast:
            C = b.shape[-1]
            w = torch.cat([self.k_proj.weight, self.v_proj.weight])
            bias = torch.cat([self.k_proj.bias, self.v_proj.bias])
            k, v = F.linear(b, w, bias).split(C, dim=-1)
            att = F.scaled_dot_product_attention(q, k, v)
        else:
            k, v = self.k_proj(b), self.v_proj(b)
            scores = q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1])
            att = torch.softmax(scores, dim=-1) @ v
        att = self.out(att)
        if self.merge1 is None:
            return att
        return a + self.merge2(self.merge1(torch.cat([a, att], dim=-1)))


class VCExtractor(FastModule):
    """Visual cues: img1, img2 (B, 3, H, W) float 0-255 -> (B, H/4 * W/4, out_channels).

    The CNN is called once per image, as the official code does: in training each call's
    BatchNorms use that image's batch statistics and update the running stats (image 1 first).
    Image 1 queries image 2, so the result is not symmetric in the two images (official).
    """

    def __init__(self, cnn_channels: int = 64, hidden: int = 96, out_channels: int = 128) -> None:
        super().__init__()
        self.cnn = ResNetStem(cnn_channels)
        self.cross = CrossAttention(cnn_channels, merge=True)
        self.mlp1 = LinearBN(cnn_channels, hidden, act="relu")
        self.mlp2 = LinearBN(hidden, out_channels, act="relu")

    @staticmethod
    def _tokens(fmap: Tensor) -> Tensor:  # (B, C, h, w) -> (B, h*w, C), index h*w_dim + w
        return fmap.flatten(2).transpose(1, 2)

    def forward(self, img1: Tensor, img2: Tensor) -> Tensor:
        if self.fused and img1.shape == img2.shape:
            # Eval: BatchNorm is per-sample affine, so one batched call gives identical maps.
            f1, f2 = self.cnn(torch.cat([img1, img2])).chunk(2)
        else:
            f1, f2 = self.cnn(img1), self.cnn(img2)
        t1, t2 = self._tokens(f1), self._tokens(f2)
        return self.mlp2(self.mlp1(self.cross(t1, t2)))
