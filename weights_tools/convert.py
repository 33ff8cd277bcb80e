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

__all__ = ["convert_file", "metadata_json", "key_map", "detect_variant", "read_official",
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


def _is_buffer(key: str) -> bool:
    return key.rsplit(".", 1)[-1] in ("running_mean", "running_var", "num_batches_tracked")


def metadata_json(meta: Mapping[str, str]) -> str:
    return json.dumps(dict(meta), indent=2, sort_keys=True)
