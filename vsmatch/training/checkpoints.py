"""What a training run writes and reads back: weights as vsmatch safetensors, the exact resume
state (``state.pt``, RNG states included) and the compact snapshot."""
from __future__ import annotations

import hashlib
import json
import os
import random
import subprocess
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vsmatch.errors import InputError

SNAPSHOT_FORMAT = "vsmatch.train-snapshot"


def _git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, cwd=Path(__file__).parent, timeout=5).stdout.strip()
    except Exception:  # noqa: BLE001 - metadata only
        return ""


def save_weights(net: torch.nn.Module, path: str | Path, extra: dict[str, Any] | None = None) -> Path:
    """The network as vsmatch safetensors (same format as ``weights_tools convert``), atomic."""
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sd = {k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()}
    meta = {
        "format": "vsmatch.vsformer",
        "format_version": "1",
        "variant": net.config.variant,
        "config": net.config.to_json(),
        "source": "trained with vsmatch train",
        "commit": _git_commit(),
        "num_parameters": str(sum(p.numel() for p in net.parameters())),
    }
    for k, v in (extra or {}).items():
        meta[k] = v if isinstance(v, str) else json.dumps(v)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    save_file(sd, str(tmp), metadata=meta)
    os.replace(tmp, path)
    return path


def rng_state() -> dict[str, Any]:
    np_state = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "numpy": {"key": torch.from_numpy(np_state[1].astype(np.int64)), "pos": int(np_state[2]),
                  "has_gauss": int(np_state[3]), "cached": float(np_state[4])},
        "python": [random.getstate()[0], list(random.getstate()[1]), random.getstate()[2]],
    }


def set_rng_state(s: dict[str, Any]) -> None:
    torch.set_rng_state(s["torch"])
    n = s["numpy"]
    np.random.set_state(("MT19937", n["key"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))
    p = s["python"]
    random.setstate((p[0], tuple(p[1]), p[2]))


def atomic_torch_save(obj: Any, path: Path) -> None:
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def load_state(path: str | Path) -> dict[str, Any]:
    """A training state file (plain tensors/dicts; ``torch.load(weights_only=True)``)."""
    try:
        return torch.load(Path(path), map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise InputError(f"training state not found: {path}") from None
    except Exception as exc:  # noqa: BLE001 - a corrupt state is a user-facing error
        raise InputError(f"cannot read training state {path}: {exc}".splitlines()[0]) from None


def save_snapshot(net: torch.nn.Module, path: str | Path, step: int, best: dict[str, float],
                  wall_s: float, cfg: Any) -> Path:
    """A compact resume point (the weights, step, best score; no optimiser moments, about a
    third of ``state.pt``): what the repository keeps of a run between sessions.
    ``--resume-from`` restarts from it with fresh Adam moments and ``cfg.lr_warmup`` steps of
    linear learning-rate warm-up. ``cfg``: the run's TrainConfig."""
    return save_weights(net, path, {"format": SNAPSHOT_FORMAT, "step": str(step),
                                    "best_auc5": f"{best['auc5']:.6f}", "best_step": str(best["step"]),
                                    "wall_s": f"{wall_s:.1f}", "train_config": asdict(cfg)})


def parameter_digest(net: torch.nn.Module) -> str:
    """sha256 over every parameter's bytes in name order (BatchNorm running statistics are
    excluded: under DDP each rank updates them from its own batch, as in the official script)."""
    h = hashlib.sha256()
    for name, p in sorted(net.named_parameters()):
        h.update(name.encode())
        h.update(p.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()
