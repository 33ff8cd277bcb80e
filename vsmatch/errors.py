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


class PartialFailure(VsmatchError):
    """A batch run finished, but some of its pairs failed (each reason is in its summary)."""

    exit_code = 4


class Interrupted(VsmatchError):
    """Ctrl-C (or SIGTERM) stopped a resumable command after saving its state; rerun it."""

    exit_code = 130  # the shell's code for a process ended by SIGINT


class FileSystemError(VsmatchError):
    """The operating system refused a read or write (disk full, permission denied, ...).

    ``errno``: the OSError's errno when known (kept across processes)."""

    exit_code = 2

    def __init__(self, message: str, errno: int | None = None) -> None:
        super().__init__(message)
        self.errno = errno

    def __reduce__(self):
        return type(self), (str(self), self.errno)


def out_of_space(exc: BaseException) -> bool:
    """Whether ``exc`` is a full disk or quota (ENOSPC, EDQUOT): never a problem of one input,
    so a batch stops on it instead of recording a pair as failed, and resumes once there is room."""
    import errno

    return getattr(exc, "errno", None) in (errno.ENOSPC, errno.EDQUOT)


def one_line(exc: BaseException) -> str:
    """The message of ``exc`` on one line (whitespace collapsed); its class name when empty."""
    return " ".join(str(exc).split()) or type(exc).__name__


def as_known(exc: BaseException) -> VsmatchError | None:
    """The VsmatchError that ``exc`` stands for, or None when it is a bug.

    The single place that decides which failures are expected: every command (through the CLI's
    one handler) and every batch/eval failure record go through it. Besides VsmatchError, an
    OSError that carries an errno (ENOSPC, EACCES, EROFS, ...) is the environment refusing a
    file operation, which the user fixes, so it is reported as one line too.
    """
    if isinstance(exc, VsmatchError):
        return exc
    if isinstance(exc, OSError) and exc.errno is not None:
        what = exc.strerror or one_line(exc)
        where = f": {exc.filename}" if exc.filename else ""
        return FileSystemError(f"{what}{where}", exc.errno)
    return None
