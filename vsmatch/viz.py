"""Match drawings: the two images side by side, inliers green, outliers red."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import cv2
import numpy as np

from vsmatch.errors import VsmatchError

GREEN = (0, 200, 0)  # RGB
RED = (230, 30, 30)


def draw_matches(
    img0: np.ndarray,
    img1: np.ndarray,
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    matches: np.ndarray,
    inliers: np.ndarray,
    max_height: int = 720,
    text: str | None = None,
    max_lines: int = 400,
) -> np.ndarray:
    """(H0, W0, 3) and (H1, W1, 3) uint8 RGB + matches (M, 2), inliers (M,) bool -> RGB canvas.

    Both images are scaled to a common height (at most ``max_height``) and placed side by
    side. Every matched keypoint gets a dot (green inlier, red outlier); lines join at most
    ``max_lines`` evenly spread matches of each kind, outlier lines faint and below the
    inlier lines, so that a pair with 90 % outliers still shows its inliers.
    """
    h = min(max_height, max(img0.shape[0], img1.shape[0]))
    s0, s1 = h / img0.shape[0], h / img1.shape[0]
    a = cv2.resize(img0, (round(img0.shape[1] * s0), h), interpolation=cv2.INTER_AREA)
    b = cv2.resize(img1, (round(img1.shape[1] * s1), h), interpolation=cv2.INTER_AREA)
    canvas = np.concatenate([a, b], axis=1).copy()
    off = a.shape[1]
    m = np.asarray(matches, np.int64).reshape(-1, 2)
    inl = np.asarray(inliers, bool).reshape(-1)
    p0 = np.asarray(kpts0, np.float64)[m[:, 0]] * s0
    p1 = np.asarray(kpts1, np.float64)[m[:, 1]] * s1 + [off, 0]
    shift = 4  # sub-pixel positions: cv2 draws with 4 fractional bits
    q0 = np.round(p0 * (1 << shift)).astype(np.int64)
    q1 = np.round(p1 * (1 << shift)).astype(np.int64)

    def spread(sel: np.ndarray) -> np.ndarray:
        idx = np.flatnonzero(sel)
        if len(idx) > max_lines:
            idx = idx[np.linspace(0, len(idx) - 1, max_lines).round().astype(int)]
        return idx

    faint = canvas.copy()
    for i in spread(~inl):
        cv2.line(faint, tuple(map(int, q0[i])), tuple(map(int, q1[i])), RED, 1, cv2.LINE_AA, shift)
    canvas = cv2.addWeighted(faint, 0.35, canvas, 0.65, 0.0)
    for i in spread(inl):
        cv2.line(canvas, tuple(map(int, q0[i])), tuple(map(int, q1[i])), GREEN, 1, cv2.LINE_AA,
                 shift)
    for sel, colour in ((~inl, RED), (inl, GREEN)):
        for u in np.concatenate([q0[sel], q1[sel]]):
            cv2.circle(canvas, (int(u[0]), int(u[1])), 2 << shift, colour, -1, cv2.LINE_AA, shift)
    if text:
        for i, line in enumerate(text.splitlines()):
            y = 24 + 24 * i
            cv2.putText(canvas, line, (10, y), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 3, cv2.LINE_AA)
            cv2.putText(canvas, line, (10, y), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1,
                        cv2.LINE_AA)
    return canvas


def save_image(path: str | os.PathLike, img_rgb: np.ndarray) -> None:
    """Write an RGB image atomically (encoded in memory, temp file in the same folder, rename)."""
    p = Path(path)
    ext = p.suffix.lower() or ".png"
    ok, buf = cv2.imencode(ext, cv2.cvtColor(np.ascontiguousarray(img_rgb), cv2.COLOR_RGB2BGR))
    if not ok:
        raise VsmatchError(f"cannot encode an image as {ext}: {p}")
    write_bytes_atomic(p, buf.tobytes())


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temp file in the same folder and os.replace."""
    p = Path(path)
    try:
        fd, tmp = tempfile.mkstemp(dir=p.parent if str(p.parent) else ".", prefix=f".{p.name}.",
                                   suffix=".tmp")
    except OSError as exc:
        raise VsmatchError(f"cannot write {p}: {exc.strerror or exc}") from None
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; outputs get normal permissions
        os.replace(tmp, p)
    except OSError as exc:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise VsmatchError(f"cannot write {p}: {exc.strerror or exc}") from None
