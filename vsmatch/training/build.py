"""Build training caches (see :mod:`vsmatch.training.cache` for the format).

* :func:`build_real` — any SuperGlue-format pairs file with ground truth, through exactly the
  inference front end (``FeatureCache``: SIFT-2000, 1-NN, ``model_image``; ``normalize_points``
  with the lens distortion when it is known).
* :func:`build_synth` — rendered multi-plane scenes (:mod:`vsmatch.training.synth`).

Both are deterministic: a real cache depends only on the images and the pairs file, a synthetic
one only on ``(seed, pairs)`` (pair i draws from ``default_rng([seed, i])``, so the result does
not depend on how many worker processes built it).
"""
from __future__ import annotations

import re
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from vsmatch.camera import Camera, normalize_points
from vsmatch.training.cache import PairRecord, make_record, write_cache
from vsmatch.pairs import PairInfo, read_distortion_header, read_pairs
from vsmatch.errors import InputError, VsmatchError
from vsmatch.features import FeatureCache, match_nn
from vsmatch.training.synth import synth_pair

# The longer side SIFT ran at for the shipped weights' training caches (every training image,
# fox at 1920 px the largest, at full size); inference defaults to features.DEFAULT_MAX_SIZE.
TRAINING_MAX_SIZE = 2048

__all__ = ["filter_pairs", "build_real", "build_synth", "synth_one"]

Progress = Callable[[int, int], None]


def filter_pairs(
    pairs: list[PairInfo], include: str | None = None, exclude: str | None = None
) -> list[PairInfo]:
    """Keep pairs whose **both** names match ``include`` and **neither** matches ``exclude``.

    Regexes are searched (``re.search``) in the names as written in the pairs file; this is how
    the train/validation split keeps whole scenes or frame ranges on one side
    (:mod:`vsmatch.training.split`).
    """
    inc = re.compile(include) if include else None
    exc = re.compile(exclude) if exclude else None
    out = []
    for p in pairs:
        names = (p.name0, p.name1)
        if inc is not None and not all(inc.search(n) for n in names):
            continue
        if exc is not None and any(exc.search(n) for n in names):
            continue
        out.append(p)
    return out


def build_real(
    pairs_path: str | Path,
    root: str | Path,
    out: str | Path,
    cameras: str | Path | None = None,
    include: str | None = None,
    exclude: str | None = None,
    feature_cache: str | Path | None = None,
    min_matches: int = 64,
    progress: Progress | None = None,
    max_size: int = TRAINING_MAX_SIZE,
) -> tuple[Path, int, list[str]]:
    """Turn a pairs file with ground truth into a training cache.

    cameras: a ``cameras.txt`` whose ``#`` header notes OpenCV distortion (k1 k2 p1 p2 [k3]);
    the K of the pairs file is then the K of the distorted images and keypoints are undistorted
    while normalising. When None, ``ROOT/cameras.txt`` is used if it exists. Pairs without
    ground truth, with zero baseline, or with fewer than ``min_matches`` NN matches are skipped
    (reported in the returned list). Returns (path, pairs written, skipped reasons).
    """
    root = Path(root)
    pairs = filter_pairs(read_pairs(pairs_path), include, exclude)
    if not pairs:
        raise InputError(f"no pairs left in {pairs_path} after filtering")
    cam_file = Path(cameras) if cameras is not None else root / "cameras.txt"
    dist = read_distortion_header(cam_file) if cam_file.is_file() else None
    fc = FeatureCache(feature_cache, max_size=max_size)
    records: list[PairRecord] = []
    skipped: list[str] = []
    for i, p in enumerate(pairs):
        if progress:
            progress(i, len(pairs))
        where = f"{p.name0} {p.name1}"
        if not p.has_gt:
            skipped.append(f"{where}: no ground truth")
            continue
        try:
            a, b = fc.get(root / p.name0), fc.get(root / p.name1)
            if p.rot0 or p.rot1:
                # SuperGlue rotations would need rotated K and images; no source here uses them.
                raise InputError("rotated pairs (rot0/rot1 != 0) are not supported")
            if len(a.features) < min_matches or len(b.features) < 1:
                raise InputError(f"only {len(a.features)} keypoints")
            m = match_nn(a.features, b.features)
            c0 = Camera(p.K0, dist, *a.image_size)
            c1 = Camera(p.K1, dist, *b.image_size)
            k0 = a.features.keypoints[m.matches[:, 0]].astype(np.float64)
            k1 = b.features.keypoints[m.matches[:, 1]].astype(np.float64)
            xs = np.concatenate([normalize_points(k0, c0), normalize_points(k1, c1)], axis=1)
            rec = make_record(xs, p.R, p.t, p.K0, p.K1, a.model_image, b.model_image,
                              p.name0, p.name1, m.ratios, m.mutual)
        except VsmatchError as exc:
            skipped.append(f"{where}: {exc}")
            continue
        records.append(rec)
    if progress:
        progress(len(pairs), len(pairs))
    src = f"real pairs {pairs_path} root={root} include={include!r} exclude={exclude!r} " \
          f"distortion={None if dist is None else dist.tolist()}"
    return write_cache(out, records, source=src), len(records), skipped


def synth_one(seed: int, index: int, max_tries: int = 20, style: str = "default") -> PairRecord:
    """Synthetic pair ``index`` of the dataset with ``seed`` (retries inside its own stream);
    styles "hard" and "object" draw from ``vsmatch.training.synth.hard_scene`` / ``object_scene``
    (a stream of their own, not the default style's)."""
    rng = np.random.default_rng([seed, index] if style == "default" else [seed, index, 1])
    for _ in range(max_tries):
        r = synth_pair(rng, index, style=style)
        if r is not None:
            return r[0]
    raise InputError(f"synthetic pair {index}: no usable scene in {max_tries} tries")


def _synth_star(args: tuple[int, int, str]) -> PairRecord:
    seed, index, style = args
    return synth_one(seed, index, style=style)


def build_synth(
    out: str | Path,
    num_pairs: int,
    seed: int = 0,
    workers: int = 1,
    progress: Progress | None = None,
    style: str = "default",
) -> tuple[Path, int]:
    """Render ``num_pairs`` synthetic pairs (``style`` "default", "hard" or "object") into a training
    cache. Returns (path, pairs)."""
    if num_pairs < 1:
        raise InputError("--pairs must be at least 1")
    jobs = [(seed, i, style) for i in range(num_pairs)]
    records: list[PairRecord] = []
    if workers > 1:
        with ProcessPoolExecutor(workers) as ex:
            for i, rec in enumerate(ex.map(_synth_star, jobs, chunksize=4)):
                records.append(rec)
                if progress:
                    progress(i + 1, num_pairs)
    else:
        for i, job in enumerate(jobs):
            records.append(_synth_star(job))
            if progress:
                progress(i + 1, num_pairs)
    src = f"synthetic multi-plane scenes, seed={seed}, pairs={num_pairs}" + \
        ("" if style == "default" else f", style={style}")
    return write_cache(out, records, source=src), len(records)
