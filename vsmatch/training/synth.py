"""Synthetic training pairs: textured planes at several depths, seen by two cameras.

Each scene has a large backdrop plane, optionally a ground plane, and 2-5 finite textured
rectangles at different depths and orientations (several planes, because the eight-point solve
is degenerate when every point lies on one plane). Two pinhole cameras look at it: camera 0 at
the origin (identity), camera 1 with a random rotation and translation (orbiting around a focus
point, or moving forward as in driving). Both images are ray cast exactly with numpy (per-pixel
ray/plane intersection, z-buffer by nearest positive depth) and textured with ``cv2.remap``
from a mip level matched to the pixel footprint, then get per-view lighting (gain, bias, gamma,
per-plane shading), blur and sensor noise. The textures are procedural (multi-octave value
noise, random colour mixing and random shapes); nothing is read from disk.

``style="hard"`` draws, per pair, one of the cases where the default mix and real photos differ
(``HARD_KINDS``): a scene dominated by one plane, an indoor room (floor, ceiling and walls, weak
and repeated textures) with boxes, a strong roll about the optical axis, a wide baseline with
little overlap (few inliers), each rendered at 640x480 or, one pair in four, at 1280x960.

``style="object"`` is an object on a turntable (Middlebury's dino and temple, product shots):
a cluster of textured boxes, often of low-contrast, plaster-like texture, standing on a dark
square in front of a near-black backdrop, seen by two cameras at the same height 8-45 degrees
apart around the turntable's axis. Most keypoints then fall on sensor noise in the dark, so
few NN matches are right, and those on the object crowd a small part of the image.

The front end is then exactly the one of inference (``vsmatch.features``: SIFT-2000, 1-NN,
``model_image``), and the ground truth is exact: x_cam1 = R x_cam0 + t.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vsmatch.camera import Camera, normalize_points
from vsmatch.features import detect, match_nn, model_image
from vsmatch.training.cache import PairRecord, make_record

__all__ = ["Plane", "Scene", "random_scene", "hard_scene", "object_scene", "render", "true_correspondences",
           "synth_pair", "STYLES", "HARD_KINDS"]

WIDTH, HEIGHT = 640, 480
STYLES = ("default", "hard", "object")
HARD_KINDS = ("plane", "room", "roll", "wide")


# ----------------------------------------------------------------------------- textures


def _value_noise(rng: np.random.Generator, size: int, octaves: int = 6) -> np.ndarray:
    """Multi-octave value noise in [0,1], (size,size) float32 (random grids, cubic upsampling)."""
    out = np.zeros((size, size), np.float32)
    amp_total = 0.0
    for o in range(octaves):
        cells = 2 ** (o + 2)
        amp = 0.6**o
        grid = rng.random((cells, cells)).astype(np.float32)
        out += amp * cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC)
        amp_total += amp
    out /= amp_total
    out -= out.min()
    return out / max(float(out.max()), 1e-6)


def weak_repeated_texture(rng: np.random.Generator, size: int = 512) -> np.ndarray:
    """An indoor-like texture: a small random tile repeated (tiles, bricks, wallpaper), at low
    contrast around a mid grey, with fine grain. (size,size,3) uint8 RGB. Repeated patterns
    make nearest-neighbour matches ambiguous, as on real walls and floors."""
    tile = int(rng.choice([32, 64, 128]))
    patch = random_texture(rng, tile).astype(np.float32)
    reps = size // tile
    img = np.tile(patch, (reps, reps, 1))
    if rng.random() < 0.5:  # brick offset: every other row of tiles shifted by half a tile
        for r in range(1, reps, 2):
            img[r * tile:(r + 1) * tile] = np.roll(img[r * tile:(r + 1) * tile], tile // 2, axis=1)
    contrast = rng.uniform(0.15, 0.6)
    img = 128.0 + rng.uniform(-40, 60) + (img - img.mean()) * contrast
    img += rng.normal(0, rng.uniform(1, 4), img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def random_texture(rng: np.random.Generator, size: int = 512) -> np.ndarray:
    """A natural-looking random texture, (size,size,3) uint8 RGB.

    Three noise channels mixed by a random colour matrix, then random filled/outlined shapes
    and strokes (corners and blobs for SIFT), then fine grain.
    """
    base = np.stack([_value_noise(rng, size) for _ in range(3)], -1)  # (s,s,3)
    mix = rng.uniform(0.0, 1.0, (3, 3)).astype(np.float32)
    img = base @ mix.T
    img = (img - img.min()) / max(float(np.ptp(img)), 1e-6)
    img = (img * rng.uniform(120, 255) + rng.uniform(0, 60)).clip(0, 255).astype(np.uint8)
    img = np.ascontiguousarray(img)
    for _ in range(int(rng.integers(20, 90))):
        colour = tuple(int(c) for c in rng.integers(0, 256, 3))
        kind = rng.integers(0, 4)
        c = tuple(int(v) for v in rng.integers(0, size, 2))
        r = int(rng.integers(3, size // 8))
        thick = -1 if rng.random() < 0.6 else int(rng.integers(1, 5))
        if kind == 0:
            cv2.circle(img, c, r, colour, thick, cv2.LINE_AA)
        elif kind == 1:
            c2 = (int(c[0] + rng.integers(-r, r + 1) * 2), int(c[1] + rng.integers(-r, r + 1) * 2))
            cv2.rectangle(img, c, c2, colour, thick, cv2.LINE_AA)
        elif kind == 2:
            c2 = tuple(int(v) for v in rng.integers(0, size, 2))
            cv2.line(img, c, c2, colour, int(rng.integers(1, 6)), cv2.LINE_AA)
        else:
            pts = (np.array(c) + rng.integers(-r, r + 1, (int(rng.integers(3, 7)), 2))).astype(
                np.int32
            )
            cv2.fillPoly(img, [pts], colour, cv2.LINE_AA)
    grain = rng.normal(0, rng.uniform(2, 10), img.shape)
    return (img + grain).clip(0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------- scene


@dataclass
class Plane:
    """A textured plane: points X = centre + a*u + b*v (u, v in metres along unit axes a, b).

    half: (2,) half extents in metres (inf for an unbounded plane, texture tiled);
    texel: metres per texel; pyramid: texture mip levels (level 0 = full resolution).
    """

    centre: np.ndarray
    a: np.ndarray
    b: np.ndarray
    half: np.ndarray
    texel: float
    pyramid: list[np.ndarray]

    @property
    def normal(self) -> np.ndarray:
        return np.cross(self.a, self.b)


@dataclass
class Scene:
    """Planes plus two cameras. Rk: world->camera rotation, Ck: camera centre (world)."""

    planes: list[Plane]
    K0: np.ndarray
    K1: np.ndarray
    R0: np.ndarray
    C0: np.ndarray
    R1: np.ndarray
    C1: np.ndarray
    size: tuple[int, int] = (WIDTH, HEIGHT)

    def relative_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """(R, t) with x_cam1 = R x_cam0 + t (metric t)."""
        R = self.R1 @ self.R0.T
        t = self.R1 @ (self.C0 - self.C1)
        return R, t


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    R, _ = cv2.Rodrigues((axis * angle).reshape(3, 1))
    return R


def _look_at(C: np.ndarray, target: np.ndarray, up: np.ndarray, roll: float) -> np.ndarray:
    """World->camera rotation of a camera at C looking at target (OpenCV axes: z forward, y down),
    its image upright: the camera's y axis is the projection of ``-up`` (world "down")."""
    z = target - C
    z /= np.linalg.norm(z)
    # x = down x z = z x up (up x z would turn the camera 180 degrees about its optical axis:
    # an upside-down image).
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(np.array([1.0, 0, 0]), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    Rc2w = np.stack([x, y, z], 1)
    return _rotation(np.array([0, 0, 1.0]), roll) @ Rc2w.T


def _random_K(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    f = rng.uniform(0.7, 1.3) * w
    return np.array(
        [
            [f * rng.uniform(0.98, 1.02), 0, (w - 1) / 2 + rng.uniform(-0.03, 0.03) * w],
            [0, f, (h - 1) / 2 + rng.uniform(-0.03, 0.03) * h],
            [0, 0, 1],
        ]
    )


def _make_plane(rng, centre, normal, half, texel, weak: bool = False) -> Plane:
    n = normal / np.linalg.norm(normal)
    helper = np.array([1.0, 0, 0]) if abs(n[0]) < 0.9 else np.array([0, 1.0, 0])
    a = np.cross(helper, n)
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    ang = rng.uniform(0, 2 * np.pi)  # random in-plane texture rotation
    a, b = np.cos(ang) * a + np.sin(ang) * b, -np.sin(ang) * a + np.cos(ang) * b
    tex = weak_repeated_texture(rng, 512) if weak else random_texture(rng, 512)
    return Plane(np.asarray(centre, float), a, b, np.asarray(half, float), float(texel), _mip_pyramid(tex))


def _mip_pyramid(tex: np.ndarray, levels: int = 6) -> list[np.ndarray]:
    """The texture and its pyrDown halvings (``render`` picks a level per pixel footprint)."""
    pyr = [tex]
    for _ in range(levels - 1):
        pyr.append(cv2.pyrDown(pyr[-1]))
    return pyr


def random_scene(rng: np.random.Generator, size: tuple[int, int] = (WIDTH, HEIGHT)) -> Scene:
    """A random multi-plane scene and camera pair (camera 0 = identity at the origin)."""
    w, h = size
    K0 = _random_K(rng, w, h)
    K1 = K0.copy() if rng.random() < 0.5 else _random_K(rng, w, h)
    planes: list[Plane] = []
    # Backdrop: far, roughly fronto-parallel, unbounded (tiled texture) so no pixel is empty.
    d_back = rng.uniform(9.0, 25.0)
    n_back = np.array([rng.uniform(-0.4, 0.4), rng.uniform(-0.3, 0.3), -1.0])
    planes.append(_make_plane(rng, [0, 0, d_back], n_back, [np.inf, np.inf], d_back / 700.0))
    if rng.random() < 0.5:  # ground plane below the cameras (driving / street scenes)
        hgt = rng.uniform(1.0, 2.5)
        planes.append(
            _make_plane(rng, [0, hgt, 8.0], [rng.uniform(-0.05, 0.05), -1.0, 0.0],
                        [np.inf, np.inf], rng.uniform(0.005, 0.02))
        )
    for _ in range(int(rng.integers(2, 6))):
        depth = rng.uniform(2.0, 0.8 * d_back)
        px = np.array([rng.uniform(0.1, 0.9) * w, rng.uniform(0.1, 0.9) * h, 1.0])
        ray = np.linalg.inv(K0) @ px
        centre = ray * depth
        # Facing camera 0 within ~60 degrees, so its texture stays visible in both views.
        normal = -centre / np.linalg.norm(centre) + rng.normal(0, 0.45, 3)
        ext = depth * rng.uniform(0.1, 0.45, 2)
        planes.append(_make_plane(rng, centre, normal, ext, float(2 * ext.max() / 512)))
    R0, C0 = np.eye(3), np.zeros(3)
    if rng.random() < 0.25:
        # Forward motion (KITTI-like): move along the optical axis with a little yaw.
        C1 = np.array([rng.normal(0, 0.1), rng.normal(0, 0.05), rng.uniform(0.4, 2.0)])
        R1 = _rotation(rng.normal(0, 1, 3) * [0.2, 1.0, 0.1], rng.uniform(0, np.deg2rad(8)))
    else:
        # Orbit around a focus point in front of camera 0.
        focus = np.array([rng.normal(0, 0.5), rng.normal(0, 0.3), rng.uniform(3.0, 9.0)])
        d = rng.normal(0, 1, 3)
        d[2] *= 0.4
        base = np.linalg.norm(focus) * rng.uniform(0.04, 0.45)
        C1 = d / np.linalg.norm(d) * base
        R1 = _look_at(C1, focus + rng.normal(0, 0.3, 3), np.array([0, -1.0, 0]),
                      rng.normal(0, np.deg2rad(6)))
    return Scene(planes, K0, K1, R0, C0, R1, C1, size)


def _orbit(rng, focus: np.ndarray, rel_base: tuple[float, float], roll_sd: float):
    """Camera 1 orbiting ``focus`` at a baseline of rel_base x |focus|; returns (R1, C1)."""
    d = rng.normal(0, 1, 3)
    d[2] *= 0.4
    C1 = d / np.linalg.norm(d) * np.linalg.norm(focus) * rng.uniform(*rel_base)
    R1 = _look_at(C1, focus + rng.normal(0, 0.2, 3), np.array([0, -1.0, 0]), rng.normal(0, roll_sd))
    return R1, C1


def hard_scene(rng: np.random.Generator, kind: str | None = None) -> Scene:
    """One scene of ``HARD_KINDS`` (random when ``kind`` is None), 640x480 or 1280x960."""
    kind = kind if kind is not None else str(rng.choice(HARD_KINDS))
    if kind not in HARD_KINDS:
        raise ValueError(f"unknown hard scene kind {kind!r} (expected one of {HARD_KINDS})")
    size = (1280, 960) if rng.random() < 0.25 else (WIDTH, HEIGHT)
    w, h = size
    if kind in ("roll", "wide"):
        scene = random_scene(rng, size)
        focus = np.array([rng.normal(0, 0.5), rng.normal(0, 0.3), rng.uniform(3.0, 9.0)])
        if kind == "roll":  # strong in-plane rotation (a phone turned, a drone yawing)
            R1, C1 = _orbit(rng, focus, (0.04, 0.3), 0.0)
            R1 = _rotation(np.array([0, 0, 1.0]), rng.uniform(np.deg2rad(30), np.pi) * rng.choice([-1, 1])) @ R1
        else:  # wide baseline: little overlap, so few of the NN matches are right
            R1, C1 = _orbit(rng, focus, (0.45, 0.9), np.deg2rad(10))
        scene.R1, scene.C1 = R1, C1
        return scene
    K0 = _random_K(rng, w, h)
    K1 = K0.copy() if rng.random() < 0.7 else _random_K(rng, w, h)
    planes: list[Plane] = []
    if kind == "plane":
        # One plane fills the view (a facade, a wall, a table top); one small object may stand
        # off it: nearly a homography, where the eight-point solve is close to degenerate.
        d = rng.uniform(3.0, 15.0)
        n = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), -1.0])
        planes.append(_make_plane(rng, [0, 0, d], n, [np.inf, np.inf], d / rng.uniform(300, 900),
                                  weak=rng.random() < 0.3))
        if rng.random() < 0.6:
            c = np.linalg.inv(K0) @ np.array([rng.uniform(0.2, 0.8) * w, rng.uniform(0.2, 0.8) * h, 1.0])
            c = c * d * rng.uniform(0.6, 0.9)
            ext = d * rng.uniform(0.05, 0.15, 2)
            planes.append(_make_plane(rng, c, -c / np.linalg.norm(c) + rng.normal(0, 0.3, 3), ext,
                                      float(2 * ext.max() / 512)))
        R1, C1 = _orbit(rng, np.array([0.0, 0.0, d]), (0.05, 0.4), np.deg2rad(8))
    else:  # room: the cameras inside a box, weak / repeated textures, a few boxes on the floor
        W_, H_, D_ = rng.uniform(3, 7), rng.uniform(2.4, 3.2), rng.uniform(4, 9)
        floor_y = rng.uniform(1.2, 1.7)  # camera height above the floor (y points down)
        walls = [  # (centre, normal towards the inside)
            ([0, floor_y, D_ / 2], [0, -1.0, 0]),  # floor
            ([0, floor_y - H_, D_ / 2], [0, 1.0, 0]),  # ceiling
            ([0, 0, D_], [0, 0, -1.0]),  # back wall
            ([-W_ / 2, 0, D_ / 2], [1.0, 0, 0]),  # left wall
            ([W_ / 2, 0, D_ / 2], [-1.0, 0, 0]),  # right wall
            ([0, 0, -1.5], [0, 0, 1.0]),  # wall behind the cameras
        ]
        for c, nrm in walls:
            planes.append(_make_plane(rng, c, nrm, [np.inf, np.inf], rng.uniform(0.004, 0.02),
                                      weak=rng.random() < 0.8))
        for _ in range(int(rng.integers(1, 4))):  # boxes: a front and a top face each
            bx, bz = rng.uniform(-W_ / 3, W_ / 3), rng.uniform(1.5, D_ - 0.5)
            s_ = rng.uniform(0.3, 0.9)
            planes.append(_make_plane(rng, [bx, floor_y - s_ / 2, bz - s_ / 2], [0, 0, -1.0],
                                      [s_ / 2, s_ / 2], s_ / 512, weak=rng.random() < 0.5))
            planes.append(_make_plane(rng, [bx, floor_y - s_, bz], [0, -1.0, 0],
                                      [s_ / 2, s_ / 2], s_ / 512, weak=rng.random() < 0.5))
        focus = np.array([rng.normal(0, 0.5), rng.normal(0, 0.3), rng.uniform(0.5, 0.9) * D_])
        _, C1 = _orbit(rng, focus, (0.05, 0.35), 0.0)
        # Keep camera 1 inside the room, then aim it at the focus point again.
        C1 = np.clip(C1, [-W_ / 2 + 0.3, floor_y - H_ + 0.3, -1.2], [W_ / 2 - 0.3, floor_y - 0.3, D_ - 1.0])
        R1 = _look_at(C1, focus + rng.normal(0, 0.2, 3), np.array([0, -1.0, 0]), rng.normal(0, np.deg2rad(5)))
    return Scene(planes, K0, K1, np.eye(3), np.zeros(3), R1, C1, size)


def _face(rng, centre, a, b, half, texel, contrast: float = 1.0, dark: float = 0.0) -> Plane:
    """A finite textured rectangle spanned by the unit axes a, b (a box face); contrast < 1
    squeezes the texture towards its mean (plaster, matte plastic), dark > 0 dims it."""
    tex = random_texture(rng, 512).astype(np.float32)
    tex = tex.mean() + (tex - tex.mean()) * contrast
    tex = np.clip(tex * (1.0 - dark), 0, 255).astype(np.uint8)
    return Plane(np.asarray(centre, float), np.asarray(a, float), np.asarray(b, float),
                 np.asarray(half, float), float(texel), _mip_pyramid(tex))


def object_scene(rng: np.random.Generator) -> Scene:
    """An object on a turntable: 2-5 boxes clustered on a dark square turntable before a
    near-black backdrop; camera 1 is camera 0 turned 8-45 degrees about the turntable's vertical
    axis (with a little jitter), as when the object turns in front of a fixed camera."""
    size = (1280, 960) if rng.random() < 0.25 else (WIDTH, HEIGHT)
    w, h = size
    K0 = _random_K(rng, w, h)
    K1 = K0.copy() if rng.random() < 0.8 else _random_K(rng, w, h)
    dist = rng.uniform(0.8, 2.5)  # camera to turntable axis, metres
    elev = np.deg2rad(rng.uniform(5, 35))  # cameras look down at the object
    scale = dist * rng.uniform(0.12, 0.25)  # object size: a third to two thirds of the view
    plaster = rng.random() < 0.6
    planes: list[Plane] = []
    for _ in range(int(rng.integers(2, 6))):  # boxes of random size, stacked around the axis
        sx, sy, sz = scale * rng.uniform(0.25, 0.8, 3)
        cx, cz = scale * rng.uniform(-0.35, 0.35, 2)
        base = -scale * rng.uniform(0.0, 0.5) if rng.random() < 0.4 else 0.0
        centre = np.array([cx, base - sy / 2, cz])
        yaw = rng.uniform(0, np.pi / 2)
        ex = np.array([np.cos(yaw), 0.0, np.sin(yaw)])
        ey = np.array([0.0, 1.0, 0.0])
        ez = np.cross(ex, ey)
        half = np.array([sx, sy, sz]) / 2
        contrast = rng.uniform(0.1, 0.4) if plaster else rng.uniform(0.6, 1.0)
        axes = (ex, ey, ez)
        for k, (i, j) in enumerate(((1, 2), (0, 2), (0, 1))):  # the two faces normal to axis k
            for sign in (1.0, -1.0):
                planes.append(_face(rng, centre + sign * half[k] * axes[k], axes[i], axes[j],
                                    [half[i], half[j]], 2 * max(half[i], half[j]) / 512, contrast))
    # The turntable (a dark square under the object) and the backdrop (near black, unbounded).
    # World frame: the turntable's axis is the y axis (pointing down), its top surface at y = 0.
    planes.append(_face(rng, [0, 0.002, 0], [1.0, 0, 0], [0, 0, 1.0],
                        [scale * 1.5, scale * 1.5], 3 * scale / 512, rng.uniform(0.1, 0.5),
                        dark=rng.uniform(0.6, 0.9)))
    back = _face(rng, [0, 0, 0], [1.0, 0, 0], [0, 1.0, 0], [np.inf, np.inf], dist / 300,
                 rng.uniform(0.02, 0.1), dark=rng.uniform(0.85, 0.97))
    planes.append(back)

    def camera(angle: float) -> tuple[np.ndarray, np.ndarray]:
        # Camera at (angle about the vertical axis, elevation above the turntable), aimed at
        # the object's middle; returns (world->camera R, centre C).
        C = dist * np.array([np.sin(angle) * np.cos(elev), -np.sin(elev), -np.cos(angle) * np.cos(elev)])
        target = np.array([0.0, -scale * 0.3, 0.0]) + rng.normal(0, 0.03 * scale, 3)
        return _look_at(C, target, np.array([0, -1.0, 0]), rng.normal(0, np.deg2rad(2))), C

    a0 = rng.uniform(0, 2 * np.pi)
    turn = np.deg2rad(rng.uniform(8, 45)) * rng.choice([-1, 1])
    R0, C0 = camera(a0)
    R1, C1 = camera(a0 + turn)
    # The backdrop: behind the object as seen from both cameras, facing them.
    mid = a0 + turn / 2
    towards = -np.array([np.sin(mid), 0.0, -np.cos(mid)])  # from the axis away from the cameras
    n_back = -towards
    back.centre = towards * dist * rng.uniform(1.5, 3.0)
    back.a = np.array([np.cos(mid), 0.0, np.sin(mid)])
    back.b = np.cross(n_back, back.a)
    return Scene(planes, K0, K1, R0, C0, R1, C1, size)


# ----------------------------------------------------------------------------- rendering


def _intersect(scene: Scene, K: np.ndarray, R: np.ndarray, C: np.ndarray):
    """Per-pixel nearest-plane hit. Returns depth (H,W), plane id (H,W) int (-1 none), and per
    plane the texture coordinates (u, v in metres) as (H,W) arrays."""
    w, h = scene.size
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays_cam = np.stack([xs, ys, np.ones_like(xs)], -1) @ np.linalg.inv(K).T  # z = 1
    rays = rays_cam @ R  # world directions (R^T d per pixel); depth along z_cam == lambda
    depth = np.full((h, w), np.inf)
    pid = np.full((h, w), -1, np.int32)
    uv: list[tuple[np.ndarray, np.ndarray]] = []
    for k, pl in enumerate(scene.planes):
        n = pl.normal
        denom = rays @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = ((pl.centre - C) @ n) / denom
        X = C + rays * lam[..., None]
        rel = X - pl.centre
        u, v = rel @ pl.a, rel @ pl.b
        ok = np.isfinite(lam) & (lam > 0.05) & (np.abs(u) <= pl.half[0]) & (np.abs(v) <= pl.half[1])
        closer = ok & (lam < depth)
        depth[closer] = lam[closer]
        pid[closer] = k
        uv.append((u, v))
    return depth, pid, uv


def render(
    scene: Scene,
    view: int,
    rng: np.random.Generator,
    photometric: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Ray cast one view. Returns (image (H,W,3) uint8 RGB, depth (H,W) float64, inf = empty)."""
    K, R, C = (scene.K0, scene.R0, scene.C0) if view == 0 else (scene.K1, scene.R1, scene.C1)
    depth, pid, uv = _intersect(scene, K, R, C)
    w, h = scene.size
    img = np.zeros((h, w, 3), np.float32)
    for k, pl in enumerate(scene.planes):
        m = pid == k
        if not m.any():
            continue
        u, v = uv[k]
        tex_u = (u / pl.texel).astype(np.float32)
        tex_v = (v / pl.texel).astype(np.float32)
        # Mip level from the texel footprint of one pixel (avoids aliasing without supersampling).
        du = np.hypot(np.diff(tex_u, axis=1), np.diff(tex_v, axis=1))[m[:, :-1] & m[:, 1:]]
        foot = float(np.median(du)) if du.size else 1.0
        level = int(np.clip(np.floor(np.log2(max(foot, 1e-6))), 0, len(pl.pyramid) - 1))
        tex = pl.pyramid[level]
        s = 2.0**level
        ts = tex.shape[0]
        size0 = pl.pyramid[0].shape[0]
        # Level-0 texel coordinates (finite planes: texture centred on the plane centre), then
        # level-l ones: level-l centre j sits at level-0 coordinate s*j + (s-1)/2, so both views
        # see the same surface point at the same place whatever level each one picks.
        u0, v0 = tex_u, tex_v
        if not np.isinf(pl.half[0]):
            u0, v0 = u0 + size0 / 2, v0 + size0 / 2
        mu, mv = (u0 - (s - 1) / 2) / s, (v0 - (s - 1) / 2) / s
        if np.isinf(pl.half[0]):
            mu, mv = np.mod(mu, ts), np.mod(mv, ts)  # tiled
        samp = cv2.remap(tex, mu.astype(np.float32), mv.astype(np.float32), cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_WRAP if np.isinf(pl.half[0]) else cv2.BORDER_REFLECT)
        shade = rng.uniform(0.75, 1.25) if photometric else 1.0
        img[m] = samp[m].astype(np.float32) * shade
    if photometric:
        gain, bias, gamma = rng.uniform(0.6, 1.4), rng.uniform(-25, 25), rng.uniform(0.8, 1.25)
        img = np.clip(img * gain + bias, 0, 255)
        img = 255.0 * (img / 255.0) ** gamma
        sigma = rng.uniform(0.0, 1.6)
        if sigma > 0.3:
            img = cv2.GaussianBlur(img, (0, 0), sigma)
        img = img + rng.normal(0, rng.uniform(0.5, 4.0), img.shape)
    return np.clip(img, 0, 255).astype(np.uint8), depth


# ----------------------------------------------------------------------------- ground truth


def true_correspondences(
    scene: Scene, depth0: np.ndarray, depth1: np.ndarray, n: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Exact correspondences: random pixels of view 0 back-projected with the rendered depth and
    projected into view 1, kept when visible there (in the image, in front, not occluded).

    Returns (pts0 (M,2), pts1 (M,2)) float64 pixels, M <= n.
    """
    w, h = scene.size
    px = np.stack([rng.uniform(0, w - 1, n), rng.uniform(0, h - 1, n)], 1)
    ix, iy = np.rint(px[:, 0]).astype(int), np.rint(px[:, 1]).astype(int)
    px = np.stack([ix, iy], 1).astype(np.float64)  # exact pixel centres: depth is per centre
    z = depth0[iy, ix]
    ok = np.isfinite(z)
    Xc0 = (np.concatenate([px, np.ones((n, 1))], 1) @ np.linalg.inv(scene.K0).T) * z[:, None]
    Xw = (Xc0 - 0.0) @ scene.R0 + scene.C0  # R0^T x + C0 per row
    Xc1 = (Xw - scene.C1) @ scene.R1.T
    with np.errstate(divide="ignore", invalid="ignore"):
        p1 = (Xc1 / Xc1[:, 2:3]) @ scene.K1.T
    ok &= Xc1[:, 2] > 0.05
    ok &= (p1[:, 0] >= 0) & (p1[:, 0] <= w - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= h - 1)
    jx = np.clip(np.rint(np.nan_to_num(p1[:, 0])).astype(int), 0, w - 1)
    jy = np.clip(np.rint(np.nan_to_num(p1[:, 1])).astype(int), 0, h - 1)
    ok &= np.abs(depth1[jy, jx] - Xc1[:, 2]) < 0.02 * Xc1[:, 2]  # not occluded in view 1
    return px[ok], p1[ok, :2]


def synth_pair(
    rng: np.random.Generator, index: int = 0, num_features: int = 2000, min_matches: int = 200,
    style: str = "default",
) -> tuple[PairRecord, Scene, tuple[np.ndarray, np.ndarray]] | None:
    """Render one scene (``random_scene``, ``hard_scene`` for style "hard", ``object_scene``
    for "object"), run the
    inference front end on it and label the NN matches.

    Returns (record, scene, (depth0, depth1)), or None when the pair is unusable (too few
    matches or too few geometric inliers among them, e.g. no overlap).
    """
    if style not in STYLES:
        raise ValueError(f"unknown synthetic style {style!r} (expected one of {STYLES})")
    scene = {"hard": hard_scene, "object": object_scene}.get(style, random_scene)(rng)
    img0, depth0 = render(scene, 0, rng)
    img1, depth1 = render(scene, 1, rng)
    f0, f1 = detect(img0, num_features), detect(img1, num_features)
    if len(f0.keypoints) < min_matches or len(f1.keypoints) < 8:
        return None
    m = match_nn(f0, f1)
    if len(m.matches) < min_matches:
        return None
    w, h = scene.size
    cam0 = Camera(scene.K0, None, w, h)
    cam1 = Camera(scene.K1, None, w, h)
    k0 = f0.keypoints[m.matches[:, 0]].astype(np.float64)
    k1 = f1.keypoints[m.matches[:, 1]].astype(np.float64)
    xs = np.concatenate([normalize_points(k0, cam0), normalize_points(k1, cam1)], 1)
    R, t = scene.relative_pose()
    rec = make_record(
        xs, R, t, scene.K0, scene.K1, model_image(img0), model_image(img1),
        name0=f"synth{'' if style == 'default' else '_' + style}{index:06d}_0",
        name1=f"synth{'' if style == 'default' else '_' + style}{index:06d}_1",
        ratios=m.ratios, mutual=m.mutual,
    )
    if int((rec.ys < 1e-4).sum()) < 20:
        return None
    return rec, scene, (depth0, depth1)
