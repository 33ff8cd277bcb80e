"""Reader for the HDF5 dumps written by the official VSFormer / OANet ``dump_match`` scripts.

Layout (reference §5.1): top-level groups keyed by the pair index as a string ("0", "1", ...):

=================  ==============  ===========================================================
group              per pair        meaning
=================  ==============  ===========================================================
``xs``             (1, N, 4) f32   normalised [x1, y1, x2, y2] (x2 = 1-NN of each x1)
``ys``             (N, 1) f32      GT squared symmetric epipolar distance
``Rs``             (3, 3)          dR = R_j R_i^T
``ts``             (3, 1)          dt, unit length
``ratios``         (N,)            NN ratio (optional here)
``mutuals``        (N,)            mutual-NN flag (optional here)
``cx1s`` ...       (1,)            principal points cx1s, cy1s, cx2s, cy2s (already absolute)
``f1s``, ``f2s``   (1, 2)          [fx, fy]
``pairimage_path`` (1,) vlen str   ``"<img_i path>|<img_j path>"`` (VSFormer dumps only)
=================  ==============  ===========================================================

:class:`OfficialDump` reads pairs lazily (a YFCC training dump is many GB), loads the two
images through the project's front end (``load_image`` + ``model_image``, i.e. RGB, INTER_LINEAR
to 160x120 from uint8, as the official loader), and computes the 400 virtual points from
(R, t) the way the official dataset does. Each item has the same keys as
:meth:`vsmatch.training.cache.PairCache.__getitem__`, so the trainer mixes both freely.

The paths in ``pairimage_path`` are relative to wherever the dump ran (usually
``../raw_data/...`` from ``dump_match/``); pass ``image_root`` to resolve them from elsewhere.
OANet's own dumps have no ``pairimage_path`` and cannot feed the visual branch: they raise.
"""
from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

from vsmatch.features import load_image, model_image
from vsmatch.training.cache import essential_from_Rt, virtual_points
from vsmatch.errors import InputError

__all__ = ["OfficialDump", "is_official_dump"]

_REQUIRED = ("xs", "ys", "Rs", "ts")


def is_official_dump(path: str | Path) -> bool:
    """True when ``path`` is an HDF5 file with the official groups (xs, ys, Rs, ts)."""
    try:
        with h5py.File(path, "r") as f:
            return all(k in f and isinstance(f[k], h5py.Group) for k in _REQUIRED)
    except OSError:
        return False


def _decode_path_pair(raw: object) -> tuple[str, str]:
    """``pairimage_path`` value -> (path_i, path_j); accepts bytes, str or a 1-element array."""
    val = raw
    while isinstance(val, np.ndarray):
        if val.size != 1:
            raise InputError(f"pairimage_path has {val.size} entries, expected 1")
        val = val.reshape(-1)[0]
    if isinstance(val, bytes):
        val = val.decode("utf-8")
    parts = str(val).split("|")
    if len(parts) != 2:
        raise InputError(f"pairimage_path {val!r} is not 'path_i|path_j'")
    return parts[0].strip(), parts[1].strip()


class OfficialDump:
    """Lazy reader of an official VSFormer/OANet dump; items as ``PairCache`` items.

    path: the .hdf5 file; image_root: folder the stored image paths are relative to (default:
    the current directory, as the official loader); cache_images: keep decoded model images of
    each path in memory (pairs share images).
    """

    def __init__(self, path: str | Path, image_root: str | Path | None = None,
                 cache_images: bool = True) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise InputError(f"HDF5 dump not found: {self.path}")
        if not is_official_dump(self.path):
            raise InputError(f"{self.path} is not an official dump (needs groups xs, ys, Rs, ts)")
        self.image_root = Path(image_root) if image_root is not None else None
        self._f: h5py.File | None = None
        self._img_cache: dict[str, np.ndarray] | None = {} if cache_images else None
        with h5py.File(self.path, "r") as f:
            keys = sorted(f["xs"].keys(), key=lambda k: int(k))
            self.keys = keys
            self._n = np.array([f["xs"][k].shape[1] for k in keys], np.int64)
            self.has_images = "pairimage_path" in f

    # h5py handles must not cross a fork: open lazily in the process that reads.
    def _file(self) -> h5py.File:
        if self._f is None:
            self._f = h5py.File(self.path, "r")
        return self._f

    def __getstate__(self) -> dict:
        d = self.__dict__.copy()
        d["_f"] = None
        return d

    def __len__(self) -> int:
        return len(self.keys)

    def num_points(self, i: int) -> int:
        return int(self._n[i])

    def intrinsics(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(K0, K1) of pair i from f1s/f2s and cx1s..cy2s (identity when they are absent)."""
        f, k = self._file(), self.keys[i]
        Ks = []
        for s in ("1", "2"):
            if f"f{s}s" in f and f"cx{s}s" in f:
                fx, fy = np.asarray(f[f"f{s}s"][k][()], np.float64).reshape(-1)[:2]
                cx = float(np.asarray(f[f"cx{s}s"][k][()]).reshape(-1)[0])
                cy = float(np.asarray(f[f"cy{s}s"][k][()]).reshape(-1)[0])
                Ks.append(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]]))
            else:
                Ks.append(np.eye(3))
        return Ks[0], Ks[1]

    def _known_intrinsics(self, i: int) -> dict[str, np.ndarray]:
        """{"K0", "K1"} when the dump stores focal lengths and centres, else {}."""
        f = self._file()
        if all(key in f for key in ("f1s", "cx1s", "f2s", "cx2s")):
            K0, K1 = self.intrinsics(i)
            return {"K0": K0, "K1": K1}
        return {}

    def image_paths(self, i: int) -> tuple[Path, Path]:
        if not self.has_images:
            raise InputError(
                f"{self.path} has no pairimage_path (an OANet dump?): the visual branch needs "
                "the images; re-dump with VSFormer's dump_match scripts"
            )
        a, b = _decode_path_pair(self._file()["pairimage_path"][self.keys[i]][()])
        root = self.image_root
        return tuple(Path(p) if Path(p).is_absolute() or root is None else root / p for p in (a, b))

    def _model_image(self, path: Path) -> np.ndarray:
        key = str(path)
        if self._img_cache is not None and key in self._img_cache:
            return self._img_cache[key]
        img = model_image(load_image(path))
        if self._img_cache is not None:
            self._img_cache[key] = img
        return img

    def __getitem__(self, i: int) -> dict:
        """Pair i: xs (N,4) f32, ys (N,) f32, virt (400,4) f32, E, R, t, K0, K1 (when stored),
        img0/img1 (3,120,160) f32 0-255, name0, name1 (the stored image paths)."""
        if not 0 <= i < len(self):
            raise IndexError(i)
        f, k = self._file(), self.keys[i]
        xs = np.asarray(f["xs"][k][()], np.float32).reshape(-1, 4)
        ys = np.asarray(f["ys"][k][()], np.float32).reshape(-1)
        R = np.asarray(f["Rs"][k][()], np.float64).reshape(3, 3)
        t = np.asarray(f["ts"][k][()], np.float64).reshape(3)
        if len(ys) != len(xs):
            raise InputError(f"{self.path} pair {k}: {len(xs)} xs but {len(ys)} ys")
        E = essential_from_Rt(R, t)
        p0, p1 = self.image_paths(i)
        side = {name: np.asarray(f[key][k][()]).reshape(-1) for name, key in
                (("ratios", "ratios"), ("mutual", "mutuals")) if key in f and k in f[key]}
        return {
            "xs": xs,
            "ys": ys,
            **side,
            "virt": virtual_points(E),
            "E": E,
            "R": R,
            "t": t / np.linalg.norm(t),
            **self._known_intrinsics(i),
            "img0": self._model_image(p0),
            "img1": self._model_image(p1),
            "name0": str(p0),
            "name1": str(p1),
        }
