"""``python -m weights_tools convert``: official VSFormer checkpoints -> vsmatch safetensors.

The key map and the reading of official checkpoints live in :mod:`vsmatch.model.official`
(the library loads ``.pth`` files with it); this module writes the converted file.
"""
from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

from vsmatch.model.official import (  # noqa: F401 - the tools' public names
    OFFICIAL_PARAMS,
    convert_state_dict,
    detect_variant,
    file_sha256,
    key_map,
    load_official,
    read_official,
)

__all__ = ["convert_file", "half_file", "metadata_json", "key_map", "detect_variant", "read_official",
           "convert_state_dict", "load_official", "file_sha256", "OFFICIAL_PARAMS"]


def convert_file(src: str | Path, dst: str | Path, variant: str | None = None) -> dict[str, str]:
    """Convert an official checkpoint to safetensors; returns the metadata written."""
    from safetensors.torch import save_file

    src, dst = Path(src), Path(dst)
    sd, config = convert_state_dict(read_official(src), variant, source=str(src))
    meta = {
        "format": "vsmatch.vsformer",
        "format_version": "1",
        "variant": config.variant,
        "config": config.to_json(),
        "source": "official VSFormer checkpoint (github.com/sugar-fly/VSFormer)",
        "source_file": src.name,
        "source_sha256": file_sha256(src),
        "converted_by": "python -m weights_tools convert",
        "num_parameters": str(sum(v.numel() for k, v in sd.items() if not _is_buffer(k))),
    }
    dst.parent.mkdir(parents=True, exist_ok=True)
    save_file(sd, str(dst), metadata=meta)
    return meta


# The first stage (the embedding that reads the raw coordinates and side inputs, and the four
# blocks after it) stays float32 by default: rounding it alone moved the kept set about as much
# as rounding everything (docs/training.md has the measurement), at 6 % of the parameters.
FLOAT32_PREFIXES = ("embed.", "encoder1.")


def half_file(src: str | Path, dst: str | Path,
              keep_float32: tuple[str, ...] = FLOAT32_PREFIXES) -> dict[str, str]:
    """A vsmatch safetensors file with its float32 parameters stored as float16: half the bytes
    (what a repository with a size budget can afford to commit). BatchNorm's running statistics
    stay float32: some running means are ~1e-8, below float16's smallest normal value. The
    loader casts every tensor back to float32, so inference runs in float32 on the rounded
    weights (error at most 2**-11 of a value above 6.1e-5, float16's smallest normal number,
    and under 3e-8 below it). Parameters whose names start with one of ``keep_float32`` stay
    float32 too. Written atomically; returns the metadata written."""
    import torch
    from safetensors.torch import save

    from vsmatch.errors import WeightsError
    from vsmatch.files import write_bytes_atomic
    from vsmatch.model.loading import config_from_metadata, read_safetensors
    from vsmatch.model.vsformer import build_from_state_dict
    from vsmatch.training.train import SNAPSHOT_FORMAT

    src, dst = Path(src), Path(dst)
    if not src.is_file():
        raise WeightsError(f"weights file not found: {src}")
    tensors, meta = read_safetensors(src)
    # A training snapshot stays one (its step and config kept): halved, it is still a
    # resume point for ``vsmatch train --resume-from`` as well as a weights file.
    if meta.get("format") not in ("vsmatch.vsformer", SNAPSHOT_FORMAT):
        raise WeightsError(f"{src} is not a vsmatch weights file or training snapshot (format metadata: {meta.get('format')!r})")
    build_from_state_dict(tensors, config_from_metadata(meta, src), src)  # refuses a file that does not fit
    halved = {k for k, v in tensors.items()
              if v.dtype == torch.float32 and not _is_buffer(k) and not k.startswith(tuple(keep_float32))}
    for k in halved:
        peak = float(tensors[k].abs().max())
        if peak > torch.finfo(torch.float16).max:
            raise WeightsError(f"{src}: {k} has values beyond float16's range ({peak:.3g})")
    half = {k: (v.half() if k in halved else v).contiguous() for k, v in tensors.items()}
    kept = ", ".join(keep_float32)
    meta = dict(meta, stored_dtype="float16 (parameters; BatchNorm buffers float32"
                + (f"; parameters under {kept} float32)" if kept else ")"),
                halved_from_sha256=file_sha256(src))
    dst.parent.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(dst, save(half, metadata=meta))
    return meta


def _is_buffer(key: str) -> bool:
    return key.rsplit(".", 1)[-1] in ("running_mean", "running_var", "num_batches_tracked")


def metadata_json(meta: Mapping[str, str]) -> str:
    return json.dumps(dict(meta), indent=2, sort_keys=True)
