"""VSFormer, the whole network, and its configuration (loading weights: ``loading.py``).

Official ``VSFormer.forward`` (``models/vsformer.py:471-494``), layer by layer:

    x (B, 1, N, 4) normalised [x1, y1, x2, y2], img1, img2 (B, 3, 120, 160) RGB 0-255
    embed (Linear 4->C, BN, GELU) + encoder1 (4 ResBlocks)          f1 (B, N, C)
    context1 = ContextFormer(k=9)           -> w0_it1, w1_it1 (B, N), keep idx_prune1 (B, N1)
    x_it2 = x[idx_prune1], plus relu(tanh(w0_it1)), relu(tanh(w1_it1)) at the kept points
             (detached) -> reembed (Linear 6->C, BN, GELU)           spatial cues (B, N1, C)
    visual = VCExtractor(img1, img2)                                 visual cues (B, M, C)
    fusion = VSFusion(spatial, visual)                               (B, N1, C)
    encoder2 (ResBlock 2C->C with projection + 3 ResBlocks) on cat(spatial, fusion)
    context2 = ContextFormer(k=6, predict) -> w0_it2, w1_it2 (B, N1), keep idx_prune2 (B, N2),
             inlier predictor on the kept features -> w2 (B, 2, N2)
    e_hat = weighted eight-point on x[idx_prune2_orig] with w2        (B, 9)
    y_hat = symmetric epipolar distance of all N inputs under e_hat   (B, N)

N1 = N // 2, N2 = N1 // 2.  Any N >= 16 works (k = 9 needs N >= 9, k = 6 needs N1 >= 6).
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..errors import TooFewMatchesError, WeightsError
from ..geometry import symmetric_epipolar_distance, weighted_eight_point
from .blocks import FastModule, LinearBN, ResBlock, full_precision
from .context import ContextFormer, gather_points
from .fusion import VSFusion, VSFusionLight
from ..side import check_side_inputs
from .visual import VCExtractor

__all__ = ["VSFormerConfig", "VSFormer", "build_from_state_dict", "with_side_inputs", "MIN_POINTS",
           "INJECT_KEYS", "POINT_SCALES", "extent_scale", "unscale_essential"]

MIN_POINTS = 16
INJECT_KEYS = ("knn_it1", "idx_prune1", "knn_it2", "idx_prune2")
VARIANTS = ("default", "light")
POINT_SCALES = ("focal", "extent")


def extent_scale(x: Tensor) -> Tensor:
    """(B, N, 4) coordinates -> (B, 1, 1): 1 / the largest |coordinate| of each pair, the factor
    that makes its correspondences span [-1, 1] (``point_scale="extent"``)."""
    return 1.0 / x.abs().amax(dim=(1, 2), keepdim=True).clamp_min(1e-6)


def unscale_essential(e: Tensor, s: Tensor) -> Tensor:
    """e (B, 9) solved on coordinates multiplied by s (B, 1, 1) -> the matrix of the unscaled
    coordinates, S e S with S = diag(s, s, 1) (x2s^T e x1s = x2^T S e S x1), unit norm (B, 9)."""
    d = torch.cat([s[:, 0].expand(-1, 2), torch.ones_like(s[:, 0])], dim=1)  # (B, 3)
    E = d[:, :, None] * e.reshape(-1, 3, 3) * d[:, None, :]
    return (E / E.flatten(1).norm(dim=1)[:, None, None]).reshape(-1, 9)


@dataclass(frozen=True)
class VSFormerConfig:
    """Hyper-parameters; the defaults are the official ones (``config.py``, ``models/vsformer.py``).

    variant: "default" (VSFusion with pooling + transformer) or "light" (one cross-attention).
    channels: C, the width of every point feature (official ``net_channels``).
    image_size: (H, W) of the visual input; the M = (H/4)(W/4) CNN tokens are also the number of
        VSFusion pool clusters (official ``space_dim`` = 1200).
    k: neighbours of the kNN graph in iteration 1 and 2 (each divisible by 3: AnnularConv).
    keep_ratio: share kept by each pruning (0.5 -> ``n // 2``).
    heads: attention heads of every TransformerLayer (the cross-attentions have one).
    cnn_channels, visual_hidden: ResNet layer1 width and the visual MLP's hidden width.
    side_inputs: extra per-correspondence inputs of the first embedding (``vsmatch.side``:
        "ratio", "mutual"); () is the official network (4 inputs), and what official
        checkpoints load as.
    point_scale: the frame the network sees its coordinates in. "focal" (official, and what
        official checkpoints load as): as given, normalised with K, so a long lens gives a
        small spread (about +-0.09 on Middlebury dino, +-0.9 on KITTI). "extent": each pair's
        coordinates multiplied by one factor s = 1 / max |coordinate| (both views) so that they
        span [-1, 1] whatever the lens; the eight-point then solves in that frame and e_hat is
        mapped back, E = S E_s S with S = diag(s, s, 1), unit norm: every output stays in the
        caller's normalised coordinates.
    """

    variant: str = "default"
    channels: int = 128
    image_size: tuple[int, int] = (120, 160)
    k: tuple[int, int] = (9, 6)
    keep_ratio: float = 0.5
    heads: int = 4
    cnn_channels: int = 64
    visual_hidden: int = 96
    side_inputs: tuple[str, ...] = ()
    point_scale: str = "focal"

    def __post_init__(self) -> None:
        object.__setattr__(self, "side_inputs", check_side_inputs(self.side_inputs))
        if self.point_scale not in POINT_SCALES:
            raise ValueError(f"unknown point_scale {self.point_scale!r} (expected one of {POINT_SCALES})")
        if self.variant not in VARIANTS:
            raise ValueError(f"unknown VSFormer variant {self.variant!r} (expected one of {VARIANTS})")
        object.__setattr__(self, "image_size", tuple(int(v) for v in self.image_size))
        object.__setattr__(self, "k", tuple(int(v) for v in self.k))
        H, W = self.image_size
        if H % 4 or W % 4:
            raise ValueError("image_size must be divisible by 4")
        if any(kk % 3 or kk < 3 for kk in self.k) or len(self.k) != 2:
            raise ValueError("k must be two neighbour counts divisible by 3")

    @property
    def tokens(self) -> int:
        """M: visual tokens = pool clusters (1200 for 120x160)."""
        return (self.image_size[0] // 4) * (self.image_size[1] // 4)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "VSFormerConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown VSFormer config fields: {sorted(unknown)}")
        return cls(**d)

    @classmethod
    def light(cls, **kw: Any) -> "VSFormerConfig":
        return cls(variant="light", **kw)


class VSFormer(FastModule):
    """The VSFormer network (default or light variant).

    ``net(x, img1, img2, inject=None, intermediates=False)`` with
        x (B, 1, N, 4 + k) (or (B, N, 4 + k)) normalised correspondences [x1, y1, x2, y2]
            followed by the k = len(config.side_inputs) side columns (``vsmatch.side.side_array``; the
            official OANet/VSFormer loader's convention: side information concatenated to xs).
            Only the first embedding reads the side columns; k = 0 is the official network,
        img1, img2 (B, 3, H, W) (or the official (B, 1, 3, H, W)) raw RGB floats 0-255,
        inject: optional dict with any of ``knn_it1`` (B, N, 9), ``idx_prune1`` (B, N1),
            ``knn_it2`` (B, N1, 6), ``idx_prune2`` (B, N2) replacing the network's own discrete
            decisions (fidelity tests; the official fixtures' recorded indices).
    returns a dict:
        ``logits``: [w0_it1 (B, N), w1_it1 (B, N), w0_it2 (B, N1), w1_it2 (B, N1),
                     w2_mask (B, N2)] -- the five supervised logit sets, each in its stage's
                     order (iteration 2 in ``idx_prune1`` order, w2 in ``idx_prune2`` order),
        ``w2`` (B, 2, N2): both inlier-predictor channels (0: mask logit, 1: 8-point log-weight),
        ``idx_prune1`` (B, N1) into 0..N-1, ``idx_prune2`` (B, N2) into 0..N1-1,
        ``idx_prune2_orig`` (B, N2) into 0..N-1, ``knn_it1`` (B, N, 9), ``knn_it2`` (B, N1, 6),
        ``x_it2`` (B, N1, 4), ``x_final`` (B, N2, 4): the coordinates after each pruning,
        ``e_hat`` (B, 9): unit-norm row-major E (sign arbitrary, no rank-2 projection),
        ``y_hat`` (B, N): symmetric epipolar distance of every input under ``e_hat`` (no grad),
        with ``intermediates``: ``emb_it1`` (B, N, C), ``visual_cues`` (B, M, C),
        ``vsfusion_out`` (B, N1, C), ``emb_it2`` (B, N1, C).
    """

    #: eigen-solver of the weighted eight-point: "eigh" (LAPACK, inference) or "jacobi"
    #: (in-graph cyclic Jacobi, what ONNX export uses; ``geometry.smallest_eigenvector_jacobi``).
    eigen_solver: str = "eigh"

    def __init__(self, config: VSFormerConfig | None = None) -> None:
        super().__init__()
        cfg = config or VSFormerConfig()
        self.config = cfg
        C = cfg.channels
        self.embed = LinearBN(4 + len(cfg.side_inputs), C, act="gelu")  # official mlp0
        self.encoder1 = nn.ModuleList(ResBlock(C, C) for _ in range(4))  # resnet_blocks0
        self.context1 = ContextFormer(C, cfg.k[0], cfg.heads, cfg.keep_ratio, predict=False)  # iter0
        self.reembed = LinearBN(6, C, act="gelu")  # official mlp1
        self.visual = VCExtractor(cfg.cnn_channels, cfg.visual_hidden, C)  # vc_extractor
        if cfg.variant == "light":
            self.fusion: nn.Module = VSFusionLight(C)
        else:
            self.fusion = VSFusion(C, cfg.tokens, cfg.heads)
        self.encoder2 = nn.ModuleList(  # resnet_blocks1
            [ResBlock(2 * C, C, proj=True)] + [ResBlock(C, C) for _ in range(3)]
        )
        self.context2 = ContextFormer(C, cfg.k[1], cfg.heads, cfg.keep_ratio, predict=True)  # iter1

    # ------------------------------------------------------------------ helpers

    def set_fast(self, fast: bool = True) -> "VSFormer":
        """Fast fused eval path (True, default) or the plain eager reference path (False)."""
        for m in self.modules():
            if isinstance(m, FastModule):
                m.fast = fast
        return self

    @property
    def variant(self) -> str:
        return self.config.variant

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def _check_inputs(self, x: Tensor, img1: Tensor, img2: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        c = 4 + len(self.config.side_inputs)
        what = "" if c == 4 else f" (4 coordinates + side inputs {self.config.side_inputs})"
        if x.dim() == 4:
            if x.shape[1] != 1:
                raise ValueError(f"x must be (B, 1, N, {c}){what}, got {tuple(x.shape)}")
            x = x[:, 0]
        if x.dim() != 3 or x.shape[-1] != c:
            raise ValueError(f"x must be (B, 1, N, {c}) or (B, N, {c}){what}, got {tuple(x.shape)}")
        if x.shape[1] < MIN_POINTS:
            raise TooFewMatchesError(
                f"VSFormer needs at least {MIN_POINTS} correspondences, got {x.shape[1]}"
            )
        imgs = []
        H, W = self.config.image_size
        for img in (img1, img2):
            if img.dim() == 5 and img.shape[1] == 1:
                img = img[:, 0]
            if img.dim() != 4 or tuple(img.shape[1:]) != (3, H, W) or img.shape[0] != x.shape[0]:
                raise ValueError(f"images must be (B, 3, {H}, {W}) with B = {x.shape[0]}, got {tuple(img.shape)}")
            imgs.append(img.to(x.dtype))
        return x, imgs[0], imgs[1]

    # ------------------------------------------------------------------ forward

    def forward(
        self,
        x: Tensor,
        img1: Tensor,
        img2: Tensor,
        inject: dict[str, Tensor] | None = None,
        intermediates: bool = False,
    ) -> dict[str, Any]:
        x_in, img1, img2 = self._check_inputs(x, img1, img2)
        x = x_in[..., :4]  # coordinates; the side columns feed the first embedding only
        scale = extent_scale(x) if self.config.point_scale == "extent" else None
        if scale is not None:  # the network's frame; outputs go back to the caller's
            x_in = torch.cat([x * scale, x_in[..., 4:]], dim=-1)
        xn = x_in[..., :4]  # coordinates as the network sees them (x itself for "focal")
        inj = dict(inject or {})
        unknown = set(inj) - set(INJECT_KEYS)
        if unknown:
            raise ValueError(f"unknown inject keys {sorted(unknown)} (allowed: {INJECT_KEYS})")
        inj = {k: v.to(x.device, torch.long) for k, v in inj.items()}

        # Stage 0: correspondence embedding.
        f = self.embed(x_in)
        for blk in self.encoder1:
            f = blk(f)
        emb_it1 = f

        # Iteration 1.
        r1 = self.context1(f, xn, knn=inj.get("knn_it1"), keep=inj.get("idx_prune1"))
        idx1 = r1["idx"]
        x1 = gather_points(xn, idx1)  # (B, N1, 4)
        # Official: both logits gathered at the kept points, relu(tanh(.)), detached.
        w0_ds = torch.gather(r1["w0"], 1, idx1)
        w1_ds = torch.gather(r1["w1"], 1, idx1)
        extra = torch.stack([w0_ds, w1_ds], dim=-1).detach()
        spatial = self.reembed(torch.cat([x1, F.relu(torch.tanh(extra))], dim=-1))  # (B, N1, C)

        # Visual cues and fusion (iteration 2 only, as in the official code).
        visual = self.visual(img1, img2)  # (B, M, C)
        fused = self.fusion(spatial, visual)  # (B, N1, C)
        f2 = torch.cat([spatial, fused], dim=-1)
        for blk in self.encoder2:
            f2 = blk(f2)

        # Iteration 2 + inlier predictor.
        r2 = self.context2(f2, x1, knn=inj.get("knn_it2"), keep=inj.get("idx_prune2"))
        idx2 = r2["idx"]
        idx2_orig = torch.gather(idx1, 1, idx2)
        x2 = gather_points(x1, idx2)  # (B, N2, 4)
        w2 = r2["w2"]  # (B, 2, N2)
        # The eight-point solve and y_hat never run under autocast (full_precision).
        e_hat = full_precision(lambda a, b: weighted_eight_point(a, b, solver=self.eigen_solver), x2, w2)
        if scale is not None:
            e_hat = full_precision(unscale_essential, e_hat, scale)
            x1, x2 = gather_points(x, idx1), gather_points(x, idx2_orig)
        with torch.no_grad():
            y_hat = full_precision(lambda a, e: symmetric_epipolar_distance(a[..., :2], a[..., 2:], e),
                                   x, e_hat.detach())

        out: dict[str, Any] = {
            "logits": [r1["w0"], r1["w1"], r2["w0"], r2["w1"], w2[:, 0]],
            "w2": w2,
            "idx_prune1": idx1,
            "idx_prune2": idx2,
            "idx_prune2_orig": idx2_orig,
            "knn_it1": r1["knn"],
            "knn_it2": r2["knn"],
            "x_it2": x1,
            "x_final": x2,
            "e_hat": e_hat,
            "y_hat": y_hat,
        }
        if intermediates:
            out.update(emb_it1=emb_it1, visual_cues=visual, vsfusion_out=fused, emb_it2=f2)
        return out


# ----------------------------------------------------------------------------- weights


def build_from_state_dict(
    tensors: dict[str, Tensor], config: VSFormerConfig, path: Path | str = ""
) -> VSFormer:
    """VSFormer(config) with ``tensors`` loaded strictly; WeightsError names any mismatch.

    The modules are built on the meta device and the loaded tensors assigned into them: no
    random initialisation that the weights would overwrite (a third of the load time).
    """
    with torch.device("meta"):
        net = VSFormer(config)
    own = net.state_dict()
    missing = [k for k in own if k not in tensors]
    unexpected = [k for k in tensors if k not in own]
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing (e.g. {missing[0]})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected (e.g. {unexpected[0]})")
        raise WeightsError(f"weights {path} do not fit the {config.variant} VSFormer: " + ", ".join(parts))
    for k, v in own.items():
        if tensors[k].shape != v.shape:
            raise WeightsError(
                f"weights {path}: {k} has shape {tuple(tensors[k].shape)}, expected {tuple(v.shape)}"
            )
    net.load_state_dict({k: tensors[k].to(v.dtype).contiguous() for k, v in own.items()}, strict=True,
                        assign=True)
    return net


def with_side_inputs(net: VSFormer, side_inputs: tuple[str, ...] | list[str]) -> VSFormer:
    """A copy of ``net`` whose first embedding also reads ``side_inputs``, computing the same
    function: the new input columns of ``embed.linear`` start at zero, so the output does not
    depend on them until training moves them. Columns ``net`` already has keep their weights;
    dropping one is refused (it would change the function)."""
    names = check_side_inputs(side_inputs)
    have = net.config.side_inputs
    if names == have:
        return net
    missing = [n for n in have if n not in names]
    if missing:
        raise WeightsError(f"the weights use side inputs {list(have)}; dropping {missing} is not supported")
    new = VSFormer(dataclasses.replace(net.config, side_inputs=names)).to(
        next(net.parameters()).device)
    sd = net.state_dict()
    w = sd["embed.linear.weight"]  # (C, 4 + len(have))
    wide = w.new_zeros(w.shape[0], 4 + len(names))
    wide[:, :4] = w[:, :4]
    for j, n in enumerate(have):
        wide[:, 4 + names.index(n)] = w[:, 4 + j]
    sd["embed.linear.weight"] = wide
    new.load_state_dict(sd, strict=True)
    return new.train(net.training)
