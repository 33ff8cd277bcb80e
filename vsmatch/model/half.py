"""float16 storage of VSFormer weights: what the shipped file and ``vsmatch adapt`` write.

The loader (:func:`vsmatch.model.vsformer.build_from_state_dict`) casts every tensor back to
float32, so inference runs in float32 on the rounded weights (error at most 2**-11 of a value above
6.1e-5, float16's smallest normal number, and under 3e-8 below it). BatchNorm's running statistics
stay float32 (some running means are ~1e-8, below float16's smallest normal value), and so do
the parameters under ``FLOAT32_PREFIXES``: the first stage (the embedding that reads the raw
coordinates and side inputs, and the four blocks after it) moved the kept set about as much
when rounded alone as everything together (docs/training.md has the measurement), at 6 % of
the parameters. ``python -m weights_tools half`` is the command-line face of this module.
"""
from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor

from vsmatch.errors import WeightsError

FLOAT32_PREFIXES = ("embed.", "encoder1.")
_BUFFER_NAMES = ("running_mean", "running_var", "num_batches_tracked")


def is_buffer(key: str) -> bool:
    """Whether a state-dict key is a BatchNorm buffer (not a parameter)."""
    return key.rsplit(".", 1)[-1] in _BUFFER_NAMES


def stored_dtype_note(keep_float32: tuple[str, ...] = FLOAT32_PREFIXES) -> str:
    """The ``stored_dtype`` metadata value of a halved file."""
    kept = ", ".join(keep_float32)
    return ("float16 (parameters; BatchNorm buffers float32"
            + (f"; parameters under {kept} float32)" if kept else ")"))


def half_tensors(tensors: Mapping[str, Tensor], keep_float32: tuple[str, ...] = FLOAT32_PREFIXES,
                 where: str = "weights") -> dict[str, Tensor]:
    """``tensors`` with every float32 parameter not under ``keep_float32`` as float16
    (contiguous, on the CPU). WeightsError when a value lies beyond float16's range."""
    out = {}
    for k, v in tensors.items():
        v = v.detach().cpu()
        if v.dtype == torch.float32 and not is_buffer(k) and not k.startswith(tuple(keep_float32)):
            peak = float(v.abs().max()) if v.numel() else 0.0
            if peak > torch.finfo(torch.float16).max:
                raise WeightsError(f"{where}: {k} has values beyond float16's range ({peak:.3g})")
            v = v.half()
        out[k] = v.contiguous()
    return out
