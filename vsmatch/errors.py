"""The known failures of vsmatch, each with a one-line message and an exit code.

Every command turns a :class:`VsmatchError` into ``error: <message>`` on stderr and its
``exit_code``; anything else is a bug and keeps its traceback.
"""
from __future__ import annotations


class VsmatchError(Exception):
    """Base of every expected failure (bad input, degenerate geometry, bad weights)."""

    exit_code = 1

    @property
    def message(self) -> str:
        return str(self)


class InputError(VsmatchError):
    """A file that is missing, unreadable or malformed (images, intrinsics, pairs files)."""

    exit_code = 2


class ImageError(InputError):
    """An image that is missing, empty, truncated or not an image at all."""


class IntrinsicsError(InputError):
    """Intrinsics that do not parse or make no sense (zero or negative focal length, ...)."""


class WeightsError(InputError):
    """A weights file (safetensors, official .pth, ONNX graph) that cannot be used."""


class EstimationError(VsmatchError):
    """The input was read, but no pose can be estimated from it."""

    exit_code = 3


class TooFewMatchesError(EstimationError):
    """Fewer correspondences than the estimator needs."""


class DegenerateGeometryError(EstimationError):
    """No baseline (identical images), all points on a line, or no solution passes cheirality."""
