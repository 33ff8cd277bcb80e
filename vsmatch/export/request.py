"""What an export request must satisfy, checked before torch loads (``vsmatch export-onnx``
answers a bad argument without waiting for the import of torch)."""
from __future__ import annotations

from pathlib import Path

from vsmatch.errors import InputError
from vsmatch.files import check_output_file
from vsmatch.runtime.onnx_backend import MIN_POINTS

DEFAULT_OPSET = 18
OPSETS = range(18, 24)  # what torch 2.13's exporter writes and onnxruntime 1.32 runs


def check_request(out: str | Path, opset: int, check_sizes: tuple[int, ...]) -> None:
    """InputError for a bad ``out``, ``opset`` or ``check_sizes``, in one line (a missing
    weights file: ``vsmatch.model.load``, or before torch ``cli.options.check_network_files``)."""
    out = Path(out)
    if opset not in OPSETS:
        raise InputError(f"--opset {opset} is not supported; choose {OPSETS.start}..{OPSETS.stop - 1}")
    if out.suffix != ".onnx":
        raise InputError(f"output file must end in .onnx, got {out}")
    check_output_file(out)
    if not check_sizes:
        raise InputError("the export check needs at least one sample size")
    if min(check_sizes) < MIN_POINTS:
        raise InputError(f"check sizes must be >= {MIN_POINTS}")
