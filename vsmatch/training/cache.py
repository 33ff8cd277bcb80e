"""The training cache: one HDF5 file per dataset, read whole into memory.

Every dataset builder (real pairs with ground truth, the synthetic generator, the official HDF5
dump converter) writes the same layout, and :class:`PairCache` reads it. Pairs are stored
concatenated (ragged per-pair arrays share one big array and an ``offsets`` index), so a cache
of 1000 pairs is a handful of contiguous datasets that load in well under a second.

File layout (P pairs, S = total correspondences = offsets[-1]):

=================  ==================  =========  ===============================================
key                shape               dtype      meaning
=================  ==================  =========  ===============================================
``offsets``        (P+1,)              int64      pair i owns rows offsets[i]:offsets[i+1]
``xs``             (S, 4)              float32    normalised [x1, y1, x2, y2] (K^-1 x, undistorted)
``ys``             (S,)                float32    GT squared symmetric epipolar distance (episym)
``ratios``         (S,)                float32    NN distance ratio d1/d2 (side information)
``mutual``         (S,)                bool       mutual-NN flag (side information)
``virt``           (P, 400, 4)         float32    virtual correspondences of the essential loss
``E``              (P, 3, 3)           float64    GT essential [t]x R, unit Frobenius norm
``R``              (P, 3, 3)           float64    GT rotation, x_cam1 = R x_cam0 + t
``t``              (P, 3)              float64    GT translation direction, unit length
``K0``, ``K1``     (P, 3, 3)           float64    pinhole intrinsics of the (undistorted) images
``img0``, ``img1`` (P, 3, 120, 160)    uint8      model images (RGB; cv2.resize INTER_LINEAR of
                                                  uint8, so uint8 storage is lossless)
``name0/name1``    (P,)                str        image names (relative to the source root)
=================  ==================  =========  ===============================================

File attributes: ``format`` = "vsmatch-train-cache", ``version`` = 1, ``source`` (free text:
how it was built), ``num_pairs``.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import h5py
import numpy as np

from vsmatch.errors import InputError

FORMAT = "vsmatch-train-cache"
VERSION = 1
NUM_VIRTUAL = 400

__all__ = [
    "PairRecord",
    "PairCache",
    "ConcatCache",
    "write_cache",
    "essential_from_Rt",
    "epipolar_distance_np",
    "virtual_points",
    "matches_extent",
    "make_record",
]


@dataclass
class PairRecord:
    """One training pair. xs (N,4) float32, ys (N,) float32, virt (400,4) float32,
    E/R (3,3), t (3,) unit, K0/K1 (3,3), img0/img1 (3,120,160) uint8, ratios (N,), mutual (N,)."""

    xs: np.ndarray
    ys: np.ndarray
    virt: np.ndarray
    E: np.ndarray
    R: np.ndarray
    t: np.ndarray
    K0: np.ndarray
    K1: np.ndarray
    img0: np.ndarray
    img1: np.ndarray
    name0: str = ""
    name1: str = ""
    ratios: np.ndarray | None = None
    mutual: np.ndarray | None = None


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def essential_from_Rt(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """E = [t/|t|]x R / |.|_F, (3,3) float64 (the official dump's normalisation, §4.2)."""
    t = np.asarray(t, np.float64).reshape(3)
    n = np.linalg.norm(t)
    if not np.isfinite(n) or n < 1e-12:
        raise InputError("ground-truth translation is zero: no epipolar geometry")
    E = _skew(t / n) @ np.asarray(R, np.float64)
    return E / np.linalg.norm(E)


def epipolar_distance_np(xs: np.ndarray, E: np.ndarray) -> np.ndarray:
    """Squared symmetric epipolar distance, numpy float64 twin of ``batch_episym``.

    xs: (N,4) [x1,y1,x2,y2] normalised; E: (3,3)  ->  (N,) float64.
    """
    xs = np.asarray(xs, np.float64)
    h1 = np.concatenate([xs[:, :2], np.ones((len(xs), 1))], 1)
    h2 = np.concatenate([xs[:, 2:], np.ones((len(xs), 1))], 1)
    Ex1 = h1 @ E.T
    Etx2 = h2 @ E
    num = np.sum(h2 * Ex1, 1) ** 2
    return num * (
        1.0 / (Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + 1e-15)
        + 1.0 / (Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2 + 1e-15)
    )


def virtual_points(E: np.ndarray, extent: tuple[float, float, float, float] | None = None) -> np.ndarray:
    """The 400 virtual correspondences of the essential loss (reference §4.2, §10.9).

    A 20x20 grid ``meshgrid(arange(-1, 1, 0.1), arange(-1, 1, 0.1))`` flattened with x varying
    fastest, float32, moved onto the ground-truth geometry with ``cv2.correctMatches(E, g, g)``.
    ``extent`` (x0, y0, x1, y1) in normalised units puts the same 20x20 grid over that box
    instead (``x0 + (x1 - x0) * k / 20``; (-1, -1, 1, 1) is the official grid up to rounding).
    Returns (400, 4) float32 [x1, y1, x2, y2].
    """
    if extent is None:
        step = 0.1
        xx, yy = np.meshgrid(np.arange(-1, 1, step), np.arange(-1, 1, step))
    else:
        x0, y0, x1, y1 = (float(v) for v in extent)
        k = np.arange(20) / 20.0
        xx, yy = np.meshgrid(x0 + (x1 - x0) * k, y0 + (y1 - y0) * k)
    grid = np.stack([xx.ravel(), yy.ravel()], axis=1).astype(np.float32)[None]  # (1,400,2)
    p1, p2 = cv2.correctMatches(np.asarray(E, np.float64).reshape(3, 3), grid, grid)
    return np.concatenate([p1[0], p2[0]], axis=1).astype(np.float32)


def matches_extent(xs: np.ndarray) -> tuple[float, float, float, float]:
    """The box (x0, y0, x1, y1) around both views' correspondences xs (N,4), normalised units:
    where a pair's matches, hence its image, lie (a narrow lens makes it small: about +-0.09 on
    Middlebury dino, against the official grid's +-1)."""
    pts = np.asarray(xs, np.float64).reshape(-1, 4)
    both = np.concatenate([pts[:, :2], pts[:, 2:]], axis=0)
    lo, hi = both.min(axis=0), both.max(axis=0)
    return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


def make_record(
    xs: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    K0: np.ndarray,
    K1: np.ndarray,
    img0: np.ndarray,
    img1: np.ndarray,
    name0: str = "",
    name1: str = "",
    ratios: np.ndarray | None = None,
    mutual: np.ndarray | None = None,
) -> PairRecord:
    """Label one pair's correspondences with its ground truth.

    xs: (N,4) normalised correspondences; R (3,3), t (3,) with x_cam1 = R x_cam0 + t (any
    scale); img0/img1: (3,120,160) model images (float 0-255 or uint8). Computes E, ys, virt.
    """
    E = essential_from_Rt(R, t)
    xs = np.ascontiguousarray(xs, dtype=np.float32)
    ys = epipolar_distance_np(xs, E).astype(np.float32)
    tn = np.asarray(t, np.float64).reshape(3)
    n = len(xs)
    return PairRecord(
        xs=xs,
        ys=ys,
        virt=virtual_points(E),
        E=E,
        R=np.asarray(R, np.float64),
        t=tn / np.linalg.norm(tn),
        K0=np.asarray(K0, np.float64),
        K1=np.asarray(K1, np.float64),
        img0=_as_uint8_image(img0),
        img1=_as_uint8_image(img1),
        name0=name0,
        name1=name1,
        ratios=np.zeros(n, np.float32) if ratios is None else np.asarray(ratios, np.float32),
        mutual=np.zeros(n, bool) if mutual is None else np.asarray(mutual, bool),
    )


def _as_uint8_image(img: np.ndarray) -> np.ndarray:
    img = np.asarray(img)
    if img.shape != (3, 120, 160):
        raise InputError(f"model image must be (3,120,160), got {img.shape}")
    if img.dtype != np.uint8:
        r = np.rint(img)
        if np.abs(r - img).max() > 1e-3 or r.min() < 0 or r.max() > 255:
            # uint8 storage is only lossless for images resized from uint8 (model_image).
            raise InputError("model image is not integer-valued in 0..255")
        img = r.astype(np.uint8)
    return np.ascontiguousarray(img)


def write_cache(path: str | Path, records: list[PairRecord], source: str = "") -> Path:
    """Write records to an HDF5 cache atomically (tmp file + os.replace). Returns the path."""
    path = Path(path)
    if not records:
        raise InputError(f"no pairs to write to {path}")
    path.parent.mkdir(parents=True, exist_ok=True)
    sizes = np.array([len(r.xs) for r in records], np.int64)
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    str_dt = h5py.string_dtype()
    with h5py.File(tmp, "w") as f:
        f.attrs["format"] = FORMAT
        f.attrs["version"] = VERSION
        f.attrs["source"] = source
        f.attrs["num_pairs"] = len(records)
        f["offsets"] = offsets
        f["xs"] = np.concatenate([r.xs for r in records]).astype(np.float32)
        f["ys"] = np.concatenate([r.ys for r in records]).astype(np.float32)
        f["ratios"] = np.concatenate([r.ratios for r in records]).astype(np.float32)
        f["mutual"] = np.concatenate([r.mutual for r in records]).astype(bool)
        for key in ("virt", "E", "R", "t", "K0", "K1", "img0", "img1"):
            f[key] = np.stack([getattr(r, key) for r in records])
        f.create_dataset("name0", data=[r.name0 for r in records], dtype=str_dt)
        f.create_dataset("name1", data=[r.name1 for r in records], dtype=str_dt)
    os.replace(tmp, path)
    return path


@dataclass
class PairCache:
    """An in-memory training cache (see the module docstring for keys and shapes)."""

    path: Path
    offsets: np.ndarray
    xs: np.ndarray
    ys: np.ndarray
    virt: np.ndarray
    E: np.ndarray
    R: np.ndarray
    t: np.ndarray
    K0: np.ndarray
    K1: np.ndarray
    img0: np.ndarray
    img1: np.ndarray
    name0: list[str]
    name1: list[str]
    ratios: np.ndarray
    mutual: np.ndarray
    source: str = ""
    attrs: dict = field(default_factory=dict)

    @classmethod
    def open(cls, path: str | Path) -> "PairCache":
        """Load a whole cache file; raises InputError when it is not one."""
        path = Path(path)
        if not path.is_file():
            raise InputError(f"training cache not found: {path}")
        try:
            with h5py.File(path, "r") as f:
                if f.attrs.get("format") != FORMAT:
                    raise InputError(
                        f"{path} is not a vsmatch training cache (for an official VSFormer/OANet "
                        "dump run `vsmatch dataset convert-dump` first)"
                    )
                arr = {k: f[k][()] for k in f.keys()}
                attrs = dict(f.attrs)
        except OSError as exc:
            raise InputError(f"cannot read training cache {path}: {exc}") from None
        names0 = [s.decode() if isinstance(s, bytes) else str(s) for s in arr.pop("name0")]
        names1 = [s.decode() if isinstance(s, bytes) else str(s) for s in arr.pop("name1")]
        return cls(
            path=path,
            name0=names0,
            name1=names1,
            source=str(attrs.get("source", "")),
            attrs=attrs,
            **arr,
        )

    def __len__(self) -> int:
        return len(self.offsets) - 1

    def num_points(self, i: int) -> int:
        return int(self.offsets[i + 1] - self.offsets[i])

    def __getitem__(self, i: int) -> dict[str, np.ndarray | str]:
        """Pair i as a dict: xs (N,4), ys (N,), ratios (N,), mutual (N,), virt (400,4), E, R,
        t, K0, K1, img0, img1 (3,120,160) float32 0-255, name0, name1."""
        if not 0 <= i < len(self):
            raise IndexError(i)
        a, b = int(self.offsets[i]), int(self.offsets[i + 1])
        return {
            "xs": self.xs[a:b],
            "ys": self.ys[a:b],
            "ratios": self.ratios[a:b],
            "mutual": self.mutual[a:b],
            "virt": self.virt[i],
            "E": self.E[i],
            "R": self.R[i],
            "t": self.t[i],
            "K0": self.K0[i],
            "K1": self.K1[i],
            "img0": self.img0[i].astype(np.float32),
            "img1": self.img1[i].astype(np.float32),
            "name0": self.name0[i],
            "name1": self.name1[i],
        }


class ConcatCache:
    """Several caches seen as one list of pairs (global index -> (cache, local index))."""

    def __init__(self, caches: list[PairCache]) -> None:
        if not caches:
            raise InputError("no training caches given")
        self.caches = caches
        self.starts = np.concatenate([[0], np.cumsum([len(c) for c in caches])]).astype(np.int64)

    def __len__(self) -> int:
        return int(self.starts[-1])

    def locate(self, i: int) -> tuple[PairCache, int]:
        k = int(np.searchsorted(self.starts, i, side="right") - 1)
        return self.caches[k], i - int(self.starts[k])

    def num_points(self, i: int) -> int:
        c, j = self.locate(i)
        return c.num_points(j)

    def __getitem__(self, i: int) -> dict:
        c, j = self.locate(i)
        return c[j]
