"""Which arithmetic the network runs in on this CPU: float32, or bfloat16 matrix products.

``--precision`` (pair / batch / eval) and ``TorchPruner(precision=...)`` take

* ``fp32``: everything in float32 (the reference; what the fidelity tests check).
* ``bf16``: the network body under ``torch.autocast("cpu", dtype=torch.bfloat16)``: oneDNN runs
  the matrix products, convolutions and attention in bfloat16 (AMX tiles or AVX512_BF16 where
  the CPU has them).  What decides something discrete stays float32 or float64
  (``vsmatch.model.blocks.full_precision``): the kNN distances and top-k, the logit heads whose
  scores are sorted by the pruning, the eight-point weights and solve (float64), ``y_hat``.
* ``auto`` (the default) picks ``bf16`` only when both hold, otherwise ``fp32``:
  1. the CPU flags (``/proc/cpuinfo``) show ``amx_bf16`` or ``avx512_bf16``, and
  2. ``precision_checks.json`` (next to this file) records a *passed* accuracy check for the
     exact weights file (its SHA-256): the kept set >= 98 % equal to float32 on the held-out
     pairs and the held-out pose AUC@5 within 0.5 points of float32 (``bench/precision_check.py``
     writes the record).  New or retrained weights have no record, so they run in float32
     until the check is run for them.
  On CUDA ``auto`` is float32.

int8 (VNNI) is not offered for the PyTorch backend; see docs/benchmarks.md for what was measured.
"""
from __future__ import annotations

import contextlib
import functools
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vsmatch.errors import InputError, VsmatchError
from vsmatch.files import weights_digest

__all__ = ["PRECISIONS", "MIN_KEPT_AGREEMENT", "MAX_AUC5_DROP", "CHECKS_FILE", "PrecisionChoice",
           "cpu_flags", "bf16_hardware", "weights_digest", "recorded_check", "resolve_precision",
           "autocast_context", "kept_agreement", "check_passes", "cpu_description"]

PRECISIONS = ("auto", "fp32", "bf16")
MIN_KEPT_AGREEMENT = 0.98  # share of the float32 kept set that the reduced path keeps too
MAX_AUC5_DROP = 0.5  # AUC@5 points (percent) the reduced path may lose on the held-out split
CHECKS_FILE = Path(__file__).resolve().parent / "precision_checks.json"
BF16_FLAGS = ("amx_bf16", "avx512_bf16")


@dataclass(frozen=True)
class PrecisionChoice:
    """What ``resolve_precision`` decided: ``precision`` ("fp32" or "bf16") and why."""

    precision: str
    reason: str


@functools.lru_cache(maxsize=1)
def _cpuinfo() -> str:
    """/proc/cpuinfo, read once per process ("" where there is no such file)."""
    try:
        return Path("/proc/cpuinfo").read_text()
    except OSError:
        return ""


@functools.lru_cache(maxsize=1)
def cpu_flags() -> frozenset[str]:
    """The CPU feature flags of /proc/cpuinfo (empty where there is no such file)."""
    for line in _cpuinfo().splitlines():
        if line.startswith("flags"):
            return frozenset(line.split(":", 1)[1].split())
    return frozenset()


def cpu_identity(cpuinfo: str | None = None) -> tuple[str, int, int] | None:
    """(vendor_id, cpu family, model) of the first processor in /proc/cpuinfo, or None."""
    fields: dict[str, str] = {}
    for line in (_cpuinfo() if cpuinfo is None else cpuinfo).splitlines():
        if not line.strip():
            if fields:
                break  # the first processor's block is enough
            continue
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    try:
        return fields["vendor_id"], int(fields["cpu family"]), int(fields["model"])
    except (KeyError, ValueError):
        return None


def cpu_description() -> str:
    """'model name; flags relevant here' for reports and benches."""
    name = ""
    for line in _cpuinfo().splitlines():
        if line.startswith("model name"):
            name = line.split(":", 1)[1].strip()
            break
    wanted = ("avx2", "avx512f", "avx512_bf16", "avx512_vnni", "avx_vnni", "amx_bf16", "amx_int8", "amx_tile")
    have = [f for f in wanted if f in cpu_flags()]
    return f"{name or 'unknown CPU'}; {os.cpu_count()} CPUs; flags: {' '.join(have) or 'none of ' + ','.join(wanted)}"


def bf16_hardware(flags: frozenset[str] | None = None) -> bool:
    """True when the CPU has bfloat16 matrix instructions (AMX-BF16 or AVX512_BF16)."""
    flags = cpu_flags() if flags is None else flags
    return any(f in flags for f in BF16_FLAGS)


def _read_checks(path: Path = CHECKS_FILE) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def recorded_check(weights_file: str | Path | None, precision: str = "bf16",
                   checks_file: Path = CHECKS_FILE) -> dict | None:
    """The accuracy-check record of ``precision`` for this weights file, or None."""
    if weights_file is None or not Path(weights_file).is_file():
        return None
    entry = _read_checks(checks_file).get(weights_digest(weights_file), {})
    rec = entry.get(precision)
    return rec if isinstance(rec, dict) else None


def check_passes(kept_agreement_value: float, auc5_reference: float | None, auc5_candidate: float | None) -> bool:
    """The accuracy rule every reduced-precision path must meet (AUC@5 in percent)."""
    if not kept_agreement_value >= MIN_KEPT_AGREEMENT:
        return False
    if auc5_reference is None or auc5_candidate is None:
        return False
    return auc5_candidate >= auc5_reference - MAX_AUC5_DROP


def resolve_precision(requested: str = "auto", weights_file: str | Path | None = None,
                      device: str = "cpu", flags: frozenset[str] | None = None,
                      checks_file: Path = CHECKS_FILE) -> PrecisionChoice:
    """``requested`` ("auto", "fp32", "bf16") -> the precision to run and the reason.

    An explicit "bf16" is honoured on any CPU (slow emulation where it lacks the instructions).
    "auto" follows the rule of the module docstring.
    """
    if requested not in PRECISIONS:
        raise VsmatchError(f"unknown precision {requested!r}; choose from {', '.join(PRECISIONS)}")
    if requested == "fp32":
        return PrecisionChoice("fp32", "requested")
    if device != "cpu":
        if requested == "bf16":
            raise InputError("--precision bf16 is implemented for the CPU only")
        return PrecisionChoice("fp32", f"auto: float32 on {device}")
    if requested == "bf16":
        if not bf16_hardware(flags):  # emulated: slower than fp32 (docs/benchmarks.md, Precision)
            return PrecisionChoice("bf16", "requested (emulated: the CPU has neither AMX-BF16 nor "
                                           "AVX512_BF16, so slower than fp32)")
        return PrecisionChoice("bf16", "requested")
    if not bf16_hardware(flags):
        return PrecisionChoice("fp32", "auto: the CPU has neither AMX-BF16 nor AVX512_BF16")
    rec = recorded_check(weights_file, "bf16", checks_file)
    if rec is None:
        return PrecisionChoice("fp32", "auto: no bf16 accuracy check recorded for these weights")
    if not rec.get("passed"):
        return PrecisionChoice("fp32", "auto: the bf16 accuracy check failed for these weights")
    return PrecisionChoice("bf16", "auto: CPU has bf16 instructions and the accuracy check passed")


def autocast_context(precision: str, device: str = "cpu"):
    """The context the network's forward runs in for ``precision``."""
    if precision == "bf16":
        import torch

        return torch.autocast(device, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def kept_agreement(kept_reference: np.ndarray, kept_candidate: np.ndarray) -> float:
    """|reference ∩ candidate| / |reference| of two kept index sets (1.0 when both are empty)."""
    a = set(np.asarray(kept_reference).ravel().tolist())
    if not a:
        return 1.0
    b = set(np.asarray(kept_candidate).ravel().tolist())
    return len(a & b) / len(a)
