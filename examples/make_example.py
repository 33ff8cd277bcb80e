"""Render the README's example pair: a textured room corner with boxes, seen by two cameras.

Uses only numpy and OpenCV: every pixel's ray is intersected with a set of textured planar
quads (walls, floor, box faces, a tilted panel); the nearest hit samples that quad's
procedural texture (random flat-coloured rectangles, polygons, discs and glyphs: plenty of
corners for SIFT, little PNG entropy). Rendered at 2x and area-downsampled to 640×480.

Writes examples/pair/{image0.png, image1.png, K.txt, pose_gt.txt}; pose_gt.txt is the 4×4
T_0to1 with x_cam1 = R x_cam0 + t (scene units, cv2.recoverPose's convention).

    python examples/make_example.py [--out examples/pair]
"""
from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

import cv2
import numpy as np

W, H = 640, 480
SS = 2  # supersampling factor
K = np.array([[525.0, 0.0, 319.5], [0.0, 525.0, 239.5], [0.0, 0.0, 1.0]])
PPU = 110.0  # texture pixels per scene unit
SEED = 7


def rot(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """Rotation (3, 3) from yaw (about y), pitch (about x), roll (about z), in degrees."""
    y, p, r = np.radians([yaw_deg, pitch_deg, roll_deg])
    Ry = np.array([[np.cos(y), 0, np.sin(y)], [0, 1, 0], [-np.sin(y), 0, np.cos(y)]])
    Rx = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
    Rz = np.array([[np.cos(r), -np.sin(r), 0], [np.sin(r), np.cos(r), 0], [0, 0, 1]])
    return Rz @ Rx @ Ry


def texture(width_units: float, height_units: float, rng: np.random.Generator) -> np.ndarray:
    """A procedural RGB texture covering a quad of the given size (uint8, PPU px per unit)."""
    w = max(16, int(round(width_units * PPU)))
    h = max(16, int(round(height_units * PPU)))
    base = rng.integers(60, 200, 3)
    img = np.empty((h, w, 3), np.uint8)
    img[:] = base
    n = int(w * h / 900)  # density: roughly one shape per 30x30 texture pixels
    for _ in range(n):
        colour = tuple(int(c) for c in rng.integers(0, 256, 3))
        kind = rng.integers(0, 5)
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        s = int(rng.integers(4, 40))
        if kind == 0:
            cv2.rectangle(img, (x, y), (x + s, y + int(rng.integers(4, 40))), colour, -1)
        elif kind == 1:
            pts = np.stack([x + rng.integers(-s, s, 5), y + rng.integers(-s, s, 5)], 1)
            cv2.fillPoly(img, [pts.astype(np.int32)], colour)
        elif kind == 2:
            cv2.circle(img, (x, y), max(2, s // 2), colour, -1)
        elif kind == 3:
            ch = chr(int(rng.integers(65, 91)))
            cv2.putText(img, ch, (x, y), cv2.FONT_HERSHEY_SIMPLEX, s / 25, colour,
                        max(1, s // 10))
        else:
            cv2.line(img, (x, y), (x + int(rng.integers(-60, 60)), y + int(rng.integers(-60, 60))),
                     colour, max(1, s // 12))
    return img


def box_faces(centre, size, yaw_deg):
    """Five quads (no bottom) of an axis-aligned box turned by yaw about the vertical axis."""
    c = np.asarray(centre, float)
    hx, hy, hz = np.asarray(size, float) / 2
    R = rot(yaw_deg, 0, 0)
    ex, ey, ez = R[:, 0], R[:, 1], R[:, 2]
    quads = [
        (c - hx * ex - hy * ey - hz * ez, 2 * hx * ex, 2 * hy * ey),  # front (-z)
        (c + hx * ex - hy * ey + hz * ez, -2 * hx * ex, 2 * hy * ey),  # back (+z)
        (c - hx * ex - hy * ey + hz * ez, -2 * hz * ez, 2 * hy * ey),  # left (-x)
        (c + hx * ex - hy * ey - hz * ez, 2 * hz * ez, 2 * hy * ey),  # right (+x)
        (c - hx * ex - hy * ey + hz * ez, 2 * hx * ex, -2 * hz * ez),  # top (-y, y is down)
    ]
    return quads


def scene(rng: np.random.Generator):
    """List of (origin, edge_u, edge_v, texture, brightness); y points down, floor at y = 1.6."""
    quads = [
        (np.array([-4.0, -4.4, 7.0]), np.array([8.0, 0, 0]), np.array([0, 6.0, 0])),  # back wall
        (np.array([-4.0, -4.4, 0.5]), np.array([0, 0, 6.5]), np.array([0, 6.0, 0])),  # left wall
        (np.array([4.0, -4.4, 7.0]), np.array([0, 0, -6.5]), np.array([0, 6.0, 0])),  # right wall
        (np.array([-4.0, 1.6, 0.5]), np.array([8.0, 0, 0]), np.array([0, 0, 6.5])),  # floor
    ]
    quads += box_faces([1.2, 1.0, 4.2], [1.3, 1.2, 1.3], 30)
    quads += box_faces([-1.6, 1.15, 3.3], [0.9, 0.9, 0.9], -25)
    quads += box_faces([0.0, 1.3, 5.6], [1.6, 0.6, 0.8], 10)
    # a tilted panel hanging in front of the back wall
    Rp = rot(-35, 20, 0)
    quads.append((np.array([-0.9, -1.6, 5.0]), 1.5 * Rp[:, 0], 1.0 * Rp[:, 1]))
    out = []
    for o, a, b in quads:
        tex = texture(np.linalg.norm(a), np.linalg.norm(b), rng)
        out.append((o, a, b, tex, float(rng.uniform(0.75, 1.0))))
    return out


def render(quads, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """RGB uint8 (H, W, 3) seen by a camera with x_cam = R x_world + t and intrinsics K."""
    Ks = K.copy()
    Ks[:2] *= SS
    Ks[0, 2] = (K[0, 2] + 0.5) * SS - 0.5  # keep pixel centres consistent when downsampling
    Ks[1, 2] = (K[1, 2] + 0.5) * SS - 0.5
    w, h = W * SS, H * SS
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(Ks).T @ R  # world directions
    centre = -R.T @ t
    depth = np.full((h, w), np.inf)
    which = np.full((h, w), -1, np.int32)
    tu = np.zeros((h, w), np.float32)
    tv = np.zeros((h, w), np.float32)
    for i, (o, a, b, tex, _) in enumerate(quads):
        n = np.cross(a, b)
        den = rays @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            s = ((o - centre) @ n) / den
        p = centre + rays * s[..., None] - o
        pu = (p @ a) / (a @ a)
        pv = (p @ b) / (b @ b)
        hit = (s > 0) & (s < depth) & (pu >= 0) & (pu <= 1) & (pv >= 0) & (pv <= 1)
        depth[hit] = s[hit]
        which[hit] = i
        tu[hit] = (pu[hit] * (tex.shape[1] - 1)).astype(np.float32)
        tv[hit] = (pv[hit] * (tex.shape[0] - 1)).astype(np.float32)
    img = np.zeros((h, w, 3), np.float32)
    for i, (_, _, _, tex, shade) in enumerate(quads):
        sel = which == i
        if sel.any():
            samp = cv2.remap(tex, tu, tv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
            img[sel] = samp[sel].astype(np.float32) * shade
    small = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA)
    return np.clip(np.rint(small), 0, 255).astype(np.uint8)


def _write_atomic(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file normal permissions
    os.replace(tmp, path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "pair"))
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(SEED)
    quads = scene(rng)
    # Both cameras look slightly down (more floor and box faces: depth variety keeps the
    # translation well conditioned); camera 1 sits 0.8 units to the right of camera 0, a
    # little up and forward, turned left towards the scene.
    R0, C0 = rot(0.0, 16.0, 0.0), np.array([0.0, -0.2, 0.0])
    R1, C1 = rot(-11.0, 13.0, 2.0), np.array([0.8, -0.3, 0.35])
    t0, t1 = -R0 @ C0, -R1 @ C1
    for name, (R, t) in (("image0.png", (R0, t0)), ("image1.png", (R1, t1))):
        img = render(quads, R, t)
        ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR),
                               [cv2.IMWRITE_PNG_COMPRESSION, 9])
        assert ok
        _write_atomic(out / name, buf.tobytes())
    # x_cam1 = R1 (R0^T (x_cam0 - t0)) + t1
    T = np.eye(4)
    T[:3, :3] = R1 @ R0.T
    T[:3, 3] = t1 - R1 @ R0.T @ t0
    _write_atomic(out / "K.txt", "".join(" ".join(f"{v:.6f}" for v in row) + "\n"
                                         for row in K).encode())
    _write_atomic(out / "pose_gt.txt",
                  ("# T_0to1: x_cam1 = R x_cam0 + t (scene units)\n"
                   + "".join(" ".join(f"{v:.12f}" for v in row) + "\n" for row in T)).encode())
    print(f"wrote {out}/image0.png image1.png K.txt pose_gt.txt")


if __name__ == "__main__":
    main()
