"""Loading VSFormer weights: vsmatch safetensors files (variant and config in their metadata)
and official ``.pth`` checkpoints (converted in memory by :mod:`vsmatch.model.official`)."""
from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors import safe_open
from torch import Tensor

from vsmatch.errors import WeightsError
from vsmatch.model.official import load_official
from vsmatch.model.vsformer import VSFormer, VSFormerConfig, build_from_state_dict

__all__ = ["DEFAULT_WEIGHTS", "load", "read_safetensors", "config_from_metadata"]

DEFAULT_WEIGHTS = Path(__file__).resolve().parent.parent / "weights" / "vsformer_default.safetensors"


def read_safetensors(path: Path) -> tuple[dict[str, Tensor], dict[str, str]]:
    """Tensors and metadata of a vsmatch safetensors file; WeightsError when unreadable."""
    try:
        with safe_open(str(path), framework="pt", device="cpu") as fh:
            meta = fh.metadata() or {}
            tensors = {k: fh.get_tensor(k) for k in fh.keys()}
    except Exception as exc:  # safetensors raises several types for truncated/garbage files
        raise WeightsError(f"cannot read weights {path}: {exc}".splitlines()[0]) from None
    return tensors, meta


def config_from_metadata(meta: dict[str, str], path: Path | str = "") -> VSFormerConfig:
    try:
        if "config" in meta:
            return VSFormerConfig.from_dict(json.loads(meta["config"]))
        return VSFormerConfig(variant=meta.get("variant", "default"))
    except (ValueError, TypeError) as exc:
        raise WeightsError(f"bad config in weights metadata of {path}: {exc}") from None


def load(path: str | Path = "default", device: str | torch.device = "cpu") -> VSFormer:
    """The network with weights, in eval mode.

    path: "default" (``vsmatch/weights/vsformer_default.safetensors``), a vsmatch
    ``.safetensors`` file (variant and config from its metadata), or an official ``.pth``
    checkpoint (converted in memory by :mod:`vsmatch.model.official`, ``torch.load(weights_only=True)``).
    Raises WeightsError with a one-line message for a missing or unusable file.
    """
    if str(path) == "default":
        p = DEFAULT_WEIGHTS
        if not p.is_file():
            raise WeightsError(
                f"default VSFormer weights not found at {p}; train them (vsmatch train) or "
                "convert an official checkpoint (python -m weights_tools convert ...) and pass its path"
            )
    else:
        p = Path(path)
        if not p.is_file():
            raise WeightsError(f"weights file not found: {p}")
    if p.suffix in (".pth", ".pt", ".tar", ".ckpt"):
        net = load_official(p)
    else:
        tensors, meta = read_safetensors(p)
        net = build_from_state_dict(tensors, config_from_metadata(meta, p), p)
    return net.to(device).eval()
