"""What decides a batch run's results: ``BatchSettings`` (stored in OUT/run.json)."""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import Any

from vsmatch.errors import InputError
from vsmatch.features import DEFAULT_MAX_SIZE, SIFT_NUM_FEATURES
from vsmatch.pipeline import DEFAULT_METHOD, is_vsformer, parse_method


@dataclass
class BatchSettings:
    """Everything that decides a pair's result; stored in OUT/run.json and compared on resume."""

    method: str = ""
    weights: str = "default"
    backend: str = "auto"
    device: str = "cpu"
    onnx: str | None = None
    threshold: float = 1.0
    prob: float = 0.999
    max_iters: int = 10000
    num_features: int = SIFT_NUM_FEATURES
    max_size: int = DEFAULT_MAX_SIZE
    precision: str = "auto"  # the network's arithmetic (vsmatch.runtime.precision)

    def fingerprint(self) -> dict[str, Any]:
        """The settings that change results (device and worker count do not)."""
        d = asdict(self)
        d.pop("device")

        if not is_vsformer(self.method):  # the network settings only matter with the network
            d.update(weights=None, backend=None, onnx=None, precision=None)
        return d


def checked_settings(settings: BatchSettings | None) -> BatchSettings:
    """A validated copy (the caller's object is not changed), method defaulted and normalised."""
    s = replace(settings or BatchSettings())
    s.method = str(s.method or DEFAULT_METHOD).strip().lower()
    parse_method(s.method)
    if not (s.threshold > 0 and math.isfinite(s.threshold)):
        raise InputError(f"--threshold must be a positive number of pixels, got {s.threshold}")
    return s
