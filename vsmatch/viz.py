"""Match drawings: the two images side by side, inliers coloured by the network's confidence
(SuperGlue's style), outliers on request, a legend with the method, inliers and errors."""
from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from vsmatch.errors import VsmatchError
from vsmatch.files import write_bytes_atomic

RED = (230, 30, 30)  # RGB


def confidence_colours(conf: np.ndarray) -> np.ndarray:
    """(M,) confidences in [0, 1] -> (M, 3) uint8 RGB on the jet colour map (blue low, red
    high), as SuperGlue's match plots colour matches by their confidence."""
    c = np.clip(np.nan_to_num(np.asarray(conf, np.float64), nan=0.0), 0.0, 1.0)
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_JET)[:, 0, ::-1]
    return lut[np.round(c * 255).astype(np.int64)]


def _put_text(canvas: np.ndarray, line: str, org: tuple[int, int], scale: float = 0.6) -> None:
    """White text with a black outline: legible on any photo."""
    cv2.putText(canvas, line, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(canvas, line, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)


def _colour_bar(canvas: np.ndarray) -> None:
    """A small jet bar with its end labels in the bottom-right corner: the confidence scale."""
    h, w = canvas.shape[:2]
    bw, bh = min(160, w // 4), 10
    x0, y0 = w - bw - 40, h - bh - 12
    bar = confidence_colours(np.linspace(0, 1, bw))[None].repeat(bh, 0)
    canvas[y0:y0 + bh, x0:x0 + bw] = bar
    _put_text(canvas, "0", (x0 - 16, y0 + bh), 0.45)
    _put_text(canvas, "1", (x0 + bw + 6, y0 + bh), 0.45)
    _put_text(canvas, "confidence", (x0, y0 - 6), 0.45)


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
    scores: np.ndarray | None = None,
    show_outliers: bool = False,
) -> np.ndarray:
    """(H0, W0, 3) and (H1, W1, 3) uint8 RGB + matches (M, 2), inliers (M,) bool -> RGB canvas.

    Both images are scaled to a common height (at most ``max_height``) and placed side by
    side. The inliers are drawn as lines coloured by ``scores`` (M,) in [0, 1], the network's
    confidence, on the jet map with a colour bar (plain green without scores), at most
    ``max_lines`` evenly spread ones, the most confident on top. Outliers are drawn only with
    ``show_outliers``: faint red lines below the inliers. ``text``: legend lines, top left.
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

    def segment(img: np.ndarray, i: int, colour) -> None:
        cv2.line(img, tuple(map(int, q0[i])), tuple(map(int, q1[i])), colour, 1, cv2.LINE_AA, shift)

    if show_outliers:
        faint = canvas.copy()
        for i in spread(~inl):
            segment(faint, i, RED)
            for q in (q0[i], q1[i]):
                cv2.circle(faint, (int(q[0]), int(q[1])), 2 << shift, RED, -1, cv2.LINE_AA, shift)
        canvas = cv2.addWeighted(faint, 0.35, canvas, 0.65, 0.0)
    idx = spread(inl)
    conf = None if scores is None else np.asarray(scores, np.float64).reshape(-1)
    if conf is not None:
        idx = idx[np.argsort(conf[idx], kind="stable")]  # most confident drawn last, on top
        colours = confidence_colours(conf[idx])
    else:
        colours = np.tile(np.array([0, 200, 0], np.uint8), (len(idx), 1))
    for i, c in zip(idx, colours):
        col = tuple(int(v) for v in c)
        segment(canvas, i, col)
        for q in (q0[i], q1[i]):
            cv2.circle(canvas, (int(q[0]), int(q[1])), 2 << shift, col, -1, cv2.LINE_AA, shift)
    if conf is not None:
        _colour_bar(canvas)
    for k, line in enumerate((text or "").splitlines()):
        _put_text(canvas, line, (10, 24 + 24 * k))
    return canvas


def legend(method: str, num_inliers: int, num_matches: int, errors: dict | None = None,
           shown: int | None = None) -> str:
    """The legend line(s) of a match drawing: method, inliers, and the errors when known."""
    line = f"{method}: {num_inliers} inliers / {num_matches} matches"
    if shown is not None and shown < num_inliers:
        line += f" ({shown} drawn)"
    if errors:
        line += (f"\nrotation error {errors['rotation_error_deg']:.2f} deg, "
                 f"translation error {errors['translation_error_deg']:.2f} deg")
    return line


def save_image(path: str | os.PathLike, img_rgb: np.ndarray) -> None:
    """Write an RGB image atomically (encoded in memory, temp file in the same folder, rename)."""
    p = Path(path)
    ext = p.suffix.lower() or ".png"
    ok, buf = cv2.imencode(ext, cv2.cvtColor(np.ascontiguousarray(img_rgb), cv2.COLOR_RGB2BGR))
    if not ok:
        raise VsmatchError(f"cannot encode an image as {ext}: {p}")
    write_bytes_atomic(p, buf.tobytes())
