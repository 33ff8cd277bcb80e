"""``python -m weights_tools convert``: official VSFormer checkpoints -> vsmatch safetensors.

The key map and the reading of official checkpoints live in :mod:`vsmatch.model.official`
(the library loads ``.pth`` files with it); this module writes the converted file.
"""
from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

from vsmatch.model.half import FLOAT32_PREFIXES, is_buffer  # the library's rounding (adapt uses it too)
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


def half_file(src: str | Path, dst: str | Path,
              keep_float32: tuple[str, ...] = FLOAT32_PREFIXES) -> dict[str, str]:
    """A vsmatch safetensors file with its float32 parameters stored as float16: half the bytes
    (what a repository with a size budget can afford to commit); the rounding is
    :func:`vsmatch.model.half.half_tensors` (BatchNorm buffers and the parameters under
    ``keep_float32`` stay float32). Written atomically; returns the metadata written."""
    from safetensors.torch import save

    from vsmatch.errors import WeightsError
    from vsmatch.files import write_bytes_atomic
    from vsmatch.model.half import half_tensors, stored_dtype_note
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
    half = half_tensors(tensors, tuple(keep_float32), where=str(src))
    meta = dict(meta, stored_dtype=stored_dtype_note(tuple(keep_float32)),
                halved_from_sha256=file_sha256(src))
    dst.parent.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(dst, save(half, metadata=meta))
    return meta


def _is_buffer(key: str) -> bool:
    return is_buffer(key)


def metadata_json(meta: Mapping[str, str]) -> str:
    return json.dumps(dict(meta), indent=2, sort_keys=True)
