"""Official VSFormer checkpoints read as vsmatch networks, with an explicit key map.

Every official state_dict key (``vsformer_state_dict.txt``: 677 keys for the default model, 632
for light) is either mapped to one vsmatch key, with the reshape a Linear-based layer needs, or
listed as dropped because the official model never runs it:

* the ``right`` conv of every ``pre=False`` ResNet block (18 in default, 16 in light), and
* the light variant's ``vsfusion.cross_attention.cat_linear`` (built, never called).

An official key outside the map, or a mapped key absent from the file, is an error naming it.
Checkpoints are read only with ``torch.load(..., weights_only=True)``. This is the library
half (``vsmatch.model.load`` reads ``.pth`` files through it); ``weights_tools`` (convert,
inspect, verify) builds on it and is never imported by the library.
"""
from __future__ import annotations

import pickle
import re
from collections.abc import Callable, Mapping
from pathlib import Path

import torch
from torch import Tensor

from vsmatch.errors import WeightsError
from vsmatch.model.vsformer import VSFormer, VSFormerConfig, build_from_state_dict
from vsmatch.files import weights_digest

__all__ = [
    "key_map",
    "detect_variant",
    "read_official",
    "convert_state_dict",
    "load_official",
    "file_sha256",
    "OFFICIAL_PARAMS",
]

Transform = Callable[[Tensor], Tensor]

#: parameters of the official state_dicts, including the never-used convs (verified counts)
OFFICIAL_PARAMS = {"default": 2_568_991, "light": 2_191_551}


def _same(t: Tensor) -> Tensor:
    return t


def _conv1x1(t: Tensor) -> Tensor:
    """Conv1d (out, in, 1) / Conv2d (out, in, 1, 1) weight -> Linear (out, in)."""
    if t.dim() not in (3, 4) or any(s != 1 for s in t.shape[2:]):
        raise WeightsError(f"expected a 1x1 conv weight, got shape {tuple(t.shape)}")
    return t.reshape(t.shape[0], t.shape[1])


def _annular(t: Tensor) -> Tensor:
    """Conv2d (out, in, 1, s) over neighbour slots -> Linear (out, s * in), slot-major."""
    if t.dim() != 4 or t.shape[2] != 1:
        raise WeightsError(f"expected a (out, in, 1, s) conv weight, got shape {tuple(t.shape)}")
    return t[:, :, 0, :].permute(0, 2, 1).reshape(t.shape[0], -1)


class _Map:
    """Builder of {official key: (vsmatch key, transform)} plus the set of dropped keys."""

    def __init__(self) -> None:
        self.map: dict[str, tuple[str, Transform]] = {}
        self.dropped: set[str] = set()

    def put(self, off: str, ours: str, fn: Transform = _same) -> None:
        assert off not in self.map and off not in self.dropped, off
        self.map[off] = (ours, fn)

    def drop(self, off: str) -> None:
        self.dropped.add(off)

    def bn(self, off: str, ours: str) -> None:
        for s in ("weight", "bias", "running_mean", "running_var", "num_batches_tracked"):
            self.put(f"{off}.{s}", f"{ours}.{s}")

    def ln(self, off: str, ours: str) -> None:
        for s in ("weight", "bias"):
            self.put(f"{off}.{s}", f"{ours}.{s}")

    def lin(self, off: str, ours: str, fn: Transform = _conv1x1) -> None:
        self.put(f"{off}.weight", f"{ours}.weight", fn)
        self.put(f"{off}.bias", f"{ours}.bias")

    def linbn(self, conv: str, bn: str, ours: str, fn: Transform = _conv1x1) -> None:
        """Official conv + BN pair -> vsmatch LinearBN (``linear``, ``bn``)."""
        self.lin(conv, f"{ours}.linear", fn)
        self.bn(bn, f"{ours}.bn")

    def resblock(self, off: str, ours: str, proj: bool) -> None:
        self.lin(f"{off}.left.0", f"{ours}.conv1")
        self.bn(f"{off}.left.2", f"{ours}.bn1")
        self.lin(f"{off}.left.4", f"{ours}.conv2")
        self.bn(f"{off}.left.6", f"{ours}.bn2")
        if proj:
            self.lin(f"{off}.right.0", f"{ours}.shortcut")
        else:  # built by the official pre=False block, never used
            self.drop(f"{off}.right.0.weight")
            self.drop(f"{off}.right.0.bias")

    def transformer(self, off: str, ours: str) -> None:
        for p in ("q", "k", "v"):
            self.lin(f"{off}.attention.attention.proj_{p}", f"{ours}.{p}_proj", _same)
        self.lin(f"{off}.attention.linear", f"{ours}.out_proj", _same)
        self.ln(f"{off}.attention.norm", f"{ours}.norm1")
        self.lin(f"{off}.output.expand", f"{ours}.ffn1", _same)
        self.lin(f"{off}.output.squeeze", f"{ours}.ffn2", _same)
        self.ln(f"{off}.output.norm", f"{ours}.norm2")

    def conv2d(self, off: str, ours: str) -> None:  # bias-free 3x3 / 7x7 convs of the CNN
        self.put(f"{off}.weight", f"{ours}.weight")

    def context(self, off: str, ours: str, predict: bool) -> None:
        g, h = f"{off}.gab", f"{ours}.gab"
        self.lin(f"{g}.embed.0", f"{h}.embed")
        self.bn(f"{g}.embed.2", f"{h}.embed_bn")
        for pc in ("pointcn1", "pointcn2"):
            self.bn(f"{g}.{pc}.1", f"{h}.{pc}.bn1")
            self.lin(f"{g}.{pc}.3", f"{h}.{pc}.conv1")
            self.bn(f"{g}.{pc}.5", f"{h}.{pc}.bn2")
            self.lin(f"{g}.{pc}.7", f"{h}.{pc}.conv2")
        for gate in ("spatial_att", "neighbor_att", "channel_att"):
            self.linbn(f"{g}.{gate}.0", f"{g}.{gate}.1", f"{h}.{gate}.fc1")
            self.linbn(f"{g}.{gate}.3", f"{g}.{gate}.4", f"{h}.{gate}.fc2")
        for c in ("conv1", "conv2"):
            self.linbn(f"{off}.aggregator.{c}.0", f"{off}.aggregator.{c}.1", f"{ours}.aggregator.{c}", _annular)
        for i in range(4):
            self.resblock(f"{off}.encoder.{i}", f"{ours}.encoder.{i}", proj=False)
        self.lin(f"{off}.linear_0", f"{ours}.local_head")
        self.transformer(f"{off}.transformer", f"{ours}.transformer")
        self.resblock(f"{off}.resnet_block", f"{ours}.fuse", proj=True)
        self.lin(f"{off}.linear_1", f"{ours}.global_head")
        if predict:
            self.resblock(f"{off}.inlier_predictor.0", f"{ours}.inlier_predictor.block", proj=False)
            self.lin(f"{off}.inlier_predictor.1", f"{ours}.inlier_predictor.head")


def key_map(variant: str) -> tuple[dict[str, tuple[str, Transform]], set[str]]:
    """The complete official -> vsmatch key map of a variant, and the official keys dropped."""
    m = _Map()
    m.linbn("mlp0.0", "mlp0.1", "embed")
    m.linbn("mlp1.0", "mlp1.1", "reembed")
    for i in range(4):
        m.resblock(f"resnet_blocks0.{i}", f"encoder1.{i}", proj=False)
    m.resblock("resnet_blocks1.0", "encoder2.0", proj=True)
    for i in range(1, 4):
        m.resblock(f"resnet_blocks1.{i}", f"encoder2.{i}", proj=False)

    cnn, our_cnn = "vc_extractor.cnn", "visual.cnn"
    m.conv2d(f"{cnn}.conv1", f"{our_cnn}.conv1")
    m.bn(f"{cnn}.bn1", f"{our_cnn}.bn1")
    for i in range(3):
        for c in ("conv1", "conv2"):
            m.conv2d(f"{cnn}.layer1.{i}.{c}", f"{our_cnn}.layer1.{i}.{c}")
        for b in ("bn1", "bn2"):
            m.bn(f"{cnn}.layer1.{i}.{b}", f"{our_cnn}.layer1.{i}.{b}")
    ca = "vc_extractor.cross_attention"
    for p in ("q_proj", "k_proj", "v_proj"):
        m.lin(f"{ca}.{p}", f"visual.cross.{p}")
    m.lin(f"{ca}.linear", "visual.cross.out")
    m.linbn(f"{ca}.cat_linear.0", f"{ca}.cat_linear.1", "visual.cross.merge1")
    m.lin(f"{ca}.cat_linear.3", "visual.cross.merge2")
    m.linbn("vc_extractor.mlp.0", "vc_extractor.mlp.1", "visual.mlp1")
    m.linbn("vc_extractor.mlp.3", "vc_extractor.mlp.4", "visual.mlp2")

    if variant == "default":
        m.transformer("vsfusion.transformer", "fusion.transformer")
        for off, ours in (("diff_pool", "pool"), ("diff_unpool", "unpool")):
            m.bn(f"vsfusion.{off}.conv.1", f"fusion.{ours}.bn")
            m.lin(f"vsfusion.{off}.conv.3", f"fusion.{ours}.conv")
        m.resblock("vsfusion.encoder_spatial", "fusion.encoder_spatial", proj=False)
        m.resblock("vsfusion.encoder_visual", "fusion.encoder_visual", proj=False)
    elif variant == "light":
        fa = "vsfusion.cross_attention"
        for p in ("q_proj", "k_proj", "v_proj"):
            m.lin(f"{fa}.{p}", f"fusion.cross.{p}")
        m.lin(f"{fa}.linear", "fusion.cross.out")
        # VSFusion_Light returns before cat_linear (vs_flag=True): built, saved, never run.
        for s in ("0.weight", "0.bias", "3.weight", "3.bias"):
            m.drop(f"{fa}.cat_linear.{s}")
        for s in ("weight", "bias", "running_mean", "running_var", "num_batches_tracked"):
            m.drop(f"{fa}.cat_linear.1.{s}")
    else:
        raise ValueError(f"unknown variant {variant!r}")

    m.context("iter0", "context1", predict=False)
    m.context("iter1", "context2", predict=True)
    return m.map, m.dropped


_MARKERS = {
    "default": "vsfusion.transformer.attention.attention.proj_q.weight",
    "light": "vsfusion.cross_attention.q_proj.weight",
}


def detect_variant(keys: set[str] | Mapping[str, object]) -> str:
    """'default' or 'light' from the official keys; WeightsError if neither fits."""
    found = [v for v, marker in _MARKERS.items() if marker in keys]
    if len(found) != 1:
        raise WeightsError(
            "not an official VSFormer state_dict: found neither the VSFusion transformer "
            "(default) nor the VSFusion cross-attention (light) keys"
            if not found
            else "official state_dict has the keys of both the default and the light VSFusion"
        )
    return found[0]


def file_sha256(path: str | Path) -> str:
    """SHA-256 (hex) of a file (``vsmatch.files.weights_digest``)."""
    return weights_digest(path)


def read_official(path: str | Path) -> dict[str, Tensor]:
    """The official state_dict from a checkpoint: ``{'state_dict': ...}`` (extra keys such as
    'epoch', 'best_auc', 'optimizer' ignored) or a bare state_dict; ``module.`` prefixes
    stripped.  Only ``torch.load(weights_only=True)``; anything else is a WeightsError."""
    p = Path(path)
    if not p.is_file():
        raise WeightsError(f"checkpoint not found: {p}")
    try:
        obj = torch.load(p, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        m = re.search(r"Unsupported global: GLOBAL (\S+)", str(exc))
        if m is None:
            raise WeightsError(f"cannot read checkpoint {p}: not a PyTorch checkpoint") from None
        raise WeightsError(
            f"checkpoint {p} is not a plain tensor checkpoint: it pickles {m.group(1)}, "
            "which torch.load(weights_only=True) refuses"
        ) from None
    except Exception as exc:  # truncated zip, not a torch file at all ...
        text = str(exc)
        if "central directory" in text or "zip archive" in text or isinstance(exc, EOFError):
            raise WeightsError(f"cannot read checkpoint {p}: truncated or corrupt file") from None
        first = (text.strip().splitlines() or [type(exc).__name__])[0]
        raise WeightsError(f"cannot read checkpoint {p}: {first[:200]}") from None
    if isinstance(obj, Mapping) and "state_dict" in obj:
        obj = obj["state_dict"]
    elif isinstance(obj, Mapping) and "model" in obj and isinstance(obj["model"], Mapping):
        obj = obj["model"]
    if not isinstance(obj, Mapping) or not obj:
        raise WeightsError(f"checkpoint {p} holds no state_dict (a dict of tensors)")
    sd: dict[str, Tensor] = {}
    for k, v in obj.items():
        if not isinstance(k, str) or not isinstance(v, Tensor):
            raise WeightsError(f"checkpoint {p} is not a plain tensor dict (entry {k!r} is {type(v).__name__})")
        key = k[len("module."):] if k.startswith("module.") else k
        if key in sd:
            raise WeightsError(f"checkpoint {p} has the key {key!r} both with and without 'module.'")
        sd[key] = v
    return sd


def convert_state_dict(
    sd: Mapping[str, Tensor], variant: str | None = None, source: str = "checkpoint"
) -> tuple[dict[str, Tensor], VSFormerConfig]:
    """Official state_dict -> (vsmatch state_dict, config).  ``variant`` None auto-detects;
    a given variant that does not match the keys is an error."""
    detected = detect_variant(sd)
    if variant is not None and variant != detected:
        raise WeightsError(f"{source} is an official {detected!r} VSFormer checkpoint, not {variant!r}")
    mapping, dropped = key_map(detected)
    unknown = sorted(k for k in sd if k not in mapping and k not in dropped)
    if unknown:
        more = f" (and {len(unknown) - 1} more)" if len(unknown) > 1 else ""
        raise WeightsError(f"{source}: unknown key {unknown[0]!r}{more} for the {detected} VSFormer")
    missing = sorted(k for k in list(mapping) + sorted(dropped) if k not in sd)
    if missing:
        more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
        raise WeightsError(f"{source}: missing key {missing[0]!r}{more} for the {detected} VSFormer")
    config = VSFormerConfig(variant=detected)
    own = VSFormer(config).state_dict()
    out: dict[str, Tensor] = {}
    for off, (ours, fn) in mapping.items():
        t = fn(sd[off]).contiguous()
        if ours not in own:  # a bug in the map, not in the file
            raise AssertionError(f"key map names {ours!r}, which the model does not have")
        if tuple(t.shape) != tuple(own[ours].shape):
            raise WeightsError(
                f"{source}: {off} has shape {tuple(sd[off].shape)}, which does not fit {ours} {tuple(own[ours].shape)}"
            )
        if t.dtype != own[ours].dtype:
            if not (t.is_floating_point() and own[ours].is_floating_point()) and own[ours].dtype != torch.long:
                raise WeightsError(f"{source}: {off} has dtype {t.dtype}, expected {own[ours].dtype}")
            t = t.to(own[ours].dtype)
        out[ours] = t
    not_filled = sorted(set(own) - set(out))
    if not_filled:
        raise AssertionError(f"key map leaves {not_filled[0]!r} unset")
    for k, v in out.items():
        if v.is_floating_point() and not torch.isfinite(v).all():
            raise WeightsError(f"{source}: {k} holds NaN or infinite values")
    return out, config


def load_official(path: str | Path, variant: str | None = None) -> VSFormer:
    """An official checkpoint as a VSFormer (eval mode), converted in memory."""
    sd, config = convert_state_dict(read_official(path), variant, source=str(path))
    return build_from_state_dict(sd, config, path).eval()
