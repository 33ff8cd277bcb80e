"""Writing outputs atomically: a temp file in the destination's folder, then ``os.replace``.

Results (.npz, JSON), reports, drawings and COLMAP text files go through
:func:`write_bytes_atomic`, so a killed run never leaves a half-written file behind (the ONNX
export and the COLMAP database write their own temp files the same way). ``weights_digest``:
the SHA-256 that identifies a weights file (export metadata, conversions, precision records).
``check_image_path``: what can be said of an image file before decoding it (no OpenCV here, so
the CLI says it before anything heavy loads); ``check_output_file``: the same for a file to be
written, so that a long job (an export, an evaluation) does not fail only at its end.
"""
from __future__ import annotations

import hashlib
import os
import re
import tempfile
from pathlib import Path

from vsmatch.errors import FileSystemError, ImageError, InputError

__all__ = ["write_bytes_atomic", "current_umask", "user_cache_dir", "weights_digest", "check_image_path",
           "check_output_file", "check_output_folder"]


def check_image_path(path: str | os.PathLike) -> Path:
    """``path`` as a Path; ImageError unless it is a readable, non-empty file."""
    p = Path(path)
    if not p.exists():
        raise ImageError(f"image not found: {p}")
    if not p.is_file():
        raise ImageError(f"image path is not a file: {p}")
    if not os.access(p, os.R_OK):
        raise ImageError(f"image is not readable (permission denied): {p}")
    if p.stat().st_size == 0:
        raise ImageError(f"image file is empty: {p}")
    return p


def _unwritable(folder: Path) -> OSError | None:
    """Why no file can be created in ``folder`` or, when it does not exist yet, in the nearest
    folder above it (None: one can).  A temp file is made and removed at once: permission bits
    alone do not say it, e.g. for root or on a read-only or special file system.  InputError
    when a file stands where a folder would have to be created."""
    existing = folder
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise InputError(f"cannot create {folder}: {existing} is not a folder")
    try:
        fd, tmp = tempfile.mkstemp(dir=existing, prefix=".vsmatch.", suffix=".probe")
    except OSError as exc:
        return exc
    os.close(fd)
    os.unlink(tmp)
    return None


def check_output_file(path: str | os.PathLike, make_parents: bool = False) -> Path:
    """``path`` as a Path; InputError unless its folder exists (with ``make_parents``: unless it
    can be created), FileSystemError unless a file can be created there.  Nothing is created."""
    p = Path(path)
    folder = p.parent if str(p.parent) else Path(".")
    if not make_parents and not folder.is_dir():
        raise InputError(f"output folder does not exist: {folder}")
    exc = _unwritable(folder)
    if exc is not None:
        raise FileSystemError(f"cannot write {p}: {exc.strerror or exc}", exc.errno)
    return p


def check_output_folder(path: str | os.PathLike) -> Path:
    """``path`` as a Path; InputError unless it is a folder a file can be written in, or can
    be created as one (nothing is created)."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise InputError(f"--out exists and is not a folder: {p}")
    exc = _unwritable(p)
    if exc is not None:
        raise InputError(f"cannot {'write in' if p.is_dir() else 'create'} {p}: {exc.strerror or exc}")
    return p


def user_cache_dir(sub: str) -> Path | None:
    """vsmatch's per-user cache folder ``sub`` (optimised ONNX graphs, adapt's replay set):
    ``$VSMATCH_CACHE_DIR/sub`` when that is set (set empty: no cache, None), else
    ``$XDG_CACHE_HOME/vsmatch/sub``, else ``~/.cache/vsmatch/sub``."""
    root = os.environ.get("VSMATCH_CACHE_DIR")
    if root is not None:
        return Path(root) / sub if root else None
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "vsmatch" / sub


def current_umask() -> int:
    """The process umask, read without changing it where the OS allows.

    ``os.umask`` can only be read by setting it, and a file another thread creates in between
    would get the temporary mask; Linux shows it in /proc/self/status instead.
    """
    try:
        m = re.search(r"^Umask:\s*([0-7]+)", Path("/proc/self/status").read_text(), re.M)
        if m:
            return int(m.group(1), 8)
    except OSError:
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temp file in the same folder and os.replace.

    The file gets the permissions a plain ``open(path, "wb")`` would give (0666 less the
    umask; mkstemp alone makes 0600). FileSystemError (exit code 2, with the errno) names the
    path when it cannot be written.
    """
    p = Path(path)
    try:
        fd, tmp = tempfile.mkstemp(dir=p.parent if str(p.parent) else ".", prefix=f".{p.name}.",
                                   suffix=".tmp")
    except OSError as exc:
        raise FileSystemError(f"cannot write {p}: {exc.strerror or exc}", exc.errno) from None
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.chmod(tmp, 0o666 & ~current_umask())
        os.replace(tmp, p)
    except OSError as exc:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise FileSystemError(f"cannot write {p}: {exc.strerror or exc}", exc.errno) from None


def weights_digest(path) -> str:
    """SHA-256 (hex) of a weights file: what export metadata, conversion metadata and the
    precision check records identify weights by."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
