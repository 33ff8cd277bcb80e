"""Stage 2 of ``vsmatch adapt``: a sparse model -> training pairs with pseudo ground truth.

* **which pairs**: two registered images that see at least ``MIN_COVISIBLE`` common 3-D points
  of the model, whose relative rotation is at most ``MAX_ROTATION_DEG`` and whose common points
  are seen under a median triangulation angle of at least ``MIN_TRIANGULATION_DEG``. These are
  the rules ``../shared/data`` picked its real pairs by (optical axes within 30-40 degrees, a
  minimum baseline), with the baseline measured against the depth of the scene instead of in
  metres: a reconstruction from photos alone has no scale. Training pairs may turn further
  (``max_train_rotation_deg``): their pseudo ground truth is as good, and a place gives few
  pairs; validation pairs, and the held-out draw, keep the data's rules.
* **held out**: a seeded ``fraction`` of the registered *images* (not pairs) is kept for
  validation, grown from one random photo through its usable pairs (:func:`holdout_images`).
  Validation pairs have both images held out, training pairs neither; pairs across the two
  sides are dropped, so no validation photo is ever seen in training.
* **pseudo ground truth**: each pair's K0, K1 and ``T_0to1`` come from the model's cameras and
  poses (OpenCV pixels: COLMAP's principal point minus 0.5, ``vsmatch.colmap.read_model``),
  written as SuperGlue pairs files, then labelled exactly as ``vsmatch dataset build`` labels
  real pairs (:func:`vsmatch.training.build.build_real`: the inference front end, the epipolar
  distance of every NN match under the pose) into HDF5 caches.

Outputs in the stage folder: ``train_pairs.txt``, ``val_pairs.txt``, ``cameras.txt`` (its header
carries the photos' lens distortion when they have one, as in ../shared/data), ``pairs.json``
(every candidate pair with its figures and why it was or was not kept), ``train.h5``,
``val.h5``.
"""
from __future__ import annotations

import json
import math
from collections import defaultdict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vsmatch.colmap import read_model
from vsmatch.errors import EstimationError, InputError
from vsmatch.files import write_bytes_atomic
from vsmatch.training.build import build_real

# A pair must see this many common 3-D points of the model (evidence that the two photos
# overlap, on top of the poses themselves).
MIN_COVISIBLE = 50
# ../shared/data kept pairs whose optical axes differ by at most 30-40 degrees (Strecha 40,
# dino and fox 30): wider pairs are rare in training and SIFT matches them poorly.
MAX_ROTATION_DEG = 40.0
# The rotation cap of training pairs (``adapt --max-train-rotation``): a place gives few pairs
# under the data's rules (Strecha's castle-P30: 42 of 105 co-visible pairs, 53 of the rest
# turned further), and a wider pair's pseudo ground truth is as good (docs/adapt.md).
MAX_TRAIN_ROTATION_DEG = 60.0
# A scale-free minimum baseline: the median angle under which the two cameras see their common
# points. Strecha's 0.3 m at its 10-20 m depth is 0.9-1.7 degrees; below this a pair is close
# to a pure rotation and its essential matrix (the label) is ill-conditioned.
MIN_TRIANGULATION_DEG = 1.0
# Default share of the registered images held out for validation, and its seed.
HOLDOUT = 0.25
SEED = 0
MIN_HELD_OUT = 2  # a validation pair needs two held-out images
STATS = "pairs.json"


@dataclass
class Candidate:
    """Two registered images with common 3-D points and the figures the rules look at."""

    name0: str
    name1: str
    covisible: int
    rotation_deg: float
    triangulation_deg: float
    split: str = ""  # "train", "val", or "" (dropped)
    reason: str = ""  # why it was dropped


# ----------------------------------------------------------------------------- geometry


def rotation_angle_deg(R0: np.ndarray, R1: np.ndarray) -> float:
    """Angle (degrees) of the relative rotation R1 R0^T of two world-to-camera rotations."""
    R = np.asarray(R1, np.float64) @ np.asarray(R0, np.float64).T
    c = (np.trace(R) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def camera_center(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """World position of a camera with x_cam = R X + t."""
    return -np.asarray(R, np.float64).T @ np.asarray(t, np.float64).reshape(3)


def triangulation_angles_deg(X: np.ndarray, c0: np.ndarray, c1: np.ndarray) -> np.ndarray:
    """(n,) angles (degrees) between the rays from camera centres c0 and c1 to points X (n, 3)."""
    a = np.asarray(X, np.float64) - c0
    b = np.asarray(X, np.float64) - c1
    cos = np.einsum("ij,ij->i", a, b) / np.maximum(
        np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-300)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def relative_pose(R0: np.ndarray, t0: np.ndarray, R1: np.ndarray, t1: np.ndarray) -> np.ndarray:
    """T_0to1 (4, 4): x_cam1 = T x_cam0 for world-to-camera poses (R0, t0), (R1, t1)."""
    R = np.asarray(R1, np.float64) @ np.asarray(R0, np.float64).T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t1, np.float64).reshape(3) - R @ np.asarray(t0, np.float64).reshape(3)
    return T


# ----------------------------------------------------------------------------- selection


def candidates(tracks: Iterable[tuple[np.ndarray, Sequence[str]]], poses: dict[str, tuple]) -> list[Candidate]:
    """Every pair of images that share a 3-D point, with its figures.

    tracks: (xyz (3,), names of the images that observe it) per 3-D point; poses:
    {name: (R, t)} world-to-camera. Pairs come out in the order of ``poses``' names.
    """
    order = {n: i for i, n in enumerate(poses)}
    shared: dict[tuple[str, str], list[np.ndarray]] = defaultdict(list)
    for xyz, names in tracks:
        seen = sorted({n for n in names if n in order}, key=order.__getitem__)
        for i, a in enumerate(seen):
            for b in seen[i + 1:]:
                shared[(a, b)].append(xyz)
    out = []
    for (a, b), pts in sorted(shared.items(), key=lambda kv: (order[kv[0][0]], order[kv[0][1]])):
        (R0, t0), (R1, t1) = poses[a], poses[b]
        ang = triangulation_angles_deg(np.asarray(pts), camera_center(R0, t0), camera_center(R1, t1))
        out.append(Candidate(a, b, len(pts), rotation_angle_deg(R0, R1), float(np.median(ang))))
    return out


def holdout_images(names: Sequence[str], fraction: float, seed: int = SEED,
                   usable: Iterable[Candidate] = ()) -> list[str]:
    """A seeded ``fraction`` of ``names`` (at least MIN_HELD_OUT) to hold out, in ``names``'
    order; depends only on the names (not their order), the fraction, the seed and ``usable``.

    ``usable``: the pairs that pass the rules. Then the held-out set grows from one random
    photo by adding, each time, the photo with the most usable pairs into the set (ties: the
    most common points, then the name): the held-out photos see the same part of the place,
    so they make validation pairs among themselves and few pairs are lost across the two
    sides, and they test the network on a part it was not fine-tuned on. Without ``usable``,
    a uniform random draw."""
    if not 0.0 < fraction < 1.0:
        raise InputError(f"--holdout must be a fraction between 0 and 1, got {fraction}")
    ordered = sorted(names)
    k = max(MIN_HELD_OUT, int(round(fraction * len(ordered))))
    if len(ordered) - k < 2:
        raise EstimationError(
            f"only {len(ordered)} images registered: holding out {k} for validation leaves "
            f"fewer than 2 to train on (give more photos, or a smaller --holdout)")
    rng = np.random.default_rng(seed)
    links: dict[str, dict[str, int]] = defaultdict(dict)
    for c in usable:
        links[c.name0][c.name1] = links[c.name1][c.name0] = c.covisible
    if not links:
        held = {ordered[i] for i in rng.choice(len(ordered), k, replace=False).tolist()}
    else:
        held = {ordered[int(rng.integers(len(ordered)))]}
        def score(n: str) -> tuple[int, int]:
            mine = [v for h, v in links[n].items() if h in held]
            return len(mine), sum(mine)

        while len(held) < k:  # max() keeps the first of equals: ties go by name
            held.add(max((n for n in ordered if n not in held), key=score))
    return [n for n in names if n in held]


def select(cands: Sequence[Candidate], held_out: Iterable[str], *, min_covisible: int = MIN_COVISIBLE,
           max_rotation_deg: float = MAX_ROTATION_DEG,
           min_triangulation_deg: float = MIN_TRIANGULATION_DEG,
           max_train_rotation_deg: float | None = None) -> list[Candidate]:
    """``cands`` with ``split`` and ``reason`` set by the rules (the module docstring);
    ``max_train_rotation_deg`` (default: ``max_rotation_deg``) caps the training pairs'
    rotation instead."""
    held = set(held_out)
    train_cap = max_rotation_deg if max_train_rotation_deg is None else max_train_rotation_deg
    out = []
    for c in cands:
        c = Candidate(**{**asdict(c), "split": "", "reason": ""})
        n_held = (c.name0 in held) + (c.name1 in held)
        cap = train_cap if n_held == 0 else max_rotation_deg
        if c.covisible < min_covisible:
            c.reason = f"{c.covisible} common points < {min_covisible}"
        elif c.rotation_deg > cap:
            c.reason = f"rotation {c.rotation_deg:.1f} deg > {cap:g}"
        elif c.triangulation_deg < min_triangulation_deg:
            c.reason = f"triangulation angle {c.triangulation_deg:.2f} deg < {min_triangulation_deg:g}"
        elif n_held == 1:
            c.reason = "one image held out, one not"
        else:
            c.split = "val" if n_held == 2 else "train"
        out.append(c)
    return out


# ----------------------------------------------------------------------------- files


def pair_line(name0: str, name1: str, K0: np.ndarray, K1: np.ndarray, T: np.ndarray) -> str:
    """One SuperGlue pairs-file line: ``name0 name1 0 0 K0(9) K1(9) T_0to1(16)``."""
    vals = [*np.asarray(K0, np.float64).ravel(), *np.asarray(K1, np.float64).ravel(),
            *np.asarray(T, np.float64).ravel()]
    return " ".join([name0, name1, "0", "0", *(repr(float(v)) for v in vals)])


def shared_distortion(cameras: Iterable[Any]) -> np.ndarray | None:
    """The one OpenCV distortion (k1 k2 p1 p2 [k3]) of all ``cameras`` (vsmatch Camera), or
    None; InputError when they differ or have more than five coefficients (a pairs file carries
    K only, the cameras.txt header one distortion for the folder)."""
    dists = {None if c.dist is None or not np.any(c.dist) else tuple(np.asarray(c.dist, float))
             for c in cameras}
    if len(dists) > 1:
        raise InputError("the photos' cameras have different lens distortions; adapt needs one "
                         "distortion for the folder (give --K with it, or undistorted photos)")
    (d,) = dists or {None}
    if d is None:
        return None
    if len(d) > 5 and any(d[5:]):
        raise InputError("adapt supports k1 k2 p1 p2 k3 lens distortion only")
    return np.asarray(d[:5] if len(d) >= 5 else d[:4], np.float64)


def distortion_header(dist: np.ndarray) -> str:
    """The cameras.txt header line that ``vsmatch.pairs.read_distortion_header`` reads."""
    keys = ("k1", "k2", "p1", "p2", "k3")
    return "# NOTE: images are DISTORTED: OpenCV " + " ".join(
        f"{k}={float(v)!r}" for k, v in zip(keys, dist)) + "\n"


def _write_text(path: Path, text: str) -> None:
    write_bytes_atomic(path, text.encode("utf-8"))


@dataclass
class PairsResult:
    """What the stage made: the pairs files and caches, counts, the held-out images."""

    folder: Path
    held_out: list[str]
    train_images: list[str]
    num_candidates: int
    num_train: int
    num_val: int
    train_cache: Path
    val_cache: Path
    cameras: Path
    skipped: list[str]

    def as_dict(self) -> dict[str, Any]:
        return {"held_out": self.held_out, "train_images": self.train_images,
                "candidates": self.num_candidates, "train_pairs": self.num_train,
                "val_pairs": self.num_val, "train_cache": str(self.train_cache),
                "val_cache": str(self.val_cache),
                "cameras": str(self.cameras),
                "skipped": self.skipped}


def model_tracks(model_dir: str | Path) -> list[tuple[np.ndarray, list[str]]]:
    """(xyz, names of the observing images) of every 3-D point of a COLMAP sparse model."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(model_dir))
    names = {iid: rec.images[iid].name for iid in rec.reg_image_ids()}
    return [(np.asarray(p.xyz, np.float64), [names[e.image_id] for e in p.track.elements
                                             if e.image_id in names])
            for p in rec.points3D.values()]


def make_pairs(model_dir: str | Path, photos: str | Path, out: str | Path, *,
               holdout: float = HOLDOUT, seed: int = SEED, max_size: int, feature_cache: str | Path | None,
               max_train_rotation_deg: float = MAX_TRAIN_ROTATION_DEG,
               progress: Callable[[str, int, int], None] | None = None) -> PairsResult:
    """The whole stage (module docstring): model -> pairs files -> labelled caches in ``out``.

    ``progress(label, done, total)`` is called while the caches are labelled.
    EstimationError when no training or no validation pair is left.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    views = read_model(model_dir)
    names = [n for n in views]
    for n in names:
        if any(ch.isspace() for ch in n):
            raise InputError(f"photo name {n!r} has white space, which a pairs file cannot hold: rename it")
    poses = {n: (views[n].R, views[n].t) for n in names}
    cands = candidates(model_tracks(model_dir), poses)
    usable = [c for c in select(cands, held_out=()) if c.split]  # the data's rules
    held = holdout_images(names, holdout, seed, usable)
    chosen = select(cands, held, max_train_rotation_deg=max_train_rotation_deg)
    lines: dict[str, list[str]] = {"train": [], "val": []}
    for c in chosen:
        if c.split:
            v0, v1 = views[c.name0], views[c.name1]
            T = relative_pose(v0.R, v0.t, v1.R, v1.t)
            lines[c.split].append(pair_line(c.name0, c.name1, v0.camera.K, v1.camera.K, T))
    counts = {k: len(v) for k, v in lines.items()}
    stats = {"rules": {"min_covisible": MIN_COVISIBLE, "max_rotation_deg": MAX_ROTATION_DEG,
                       "max_train_rotation_deg": max_train_rotation_deg,
                       "min_triangulation_deg": MIN_TRIANGULATION_DEG, "holdout": holdout, "seed": seed},
             "registered": names, "held_out": held, "counts": counts,
             "pairs": [asdict(c) for c in chosen]}
    _write_text(out / STATS, json.dumps(stats, indent=1) + "\n")
    for split in ("train", "val"):
        if not lines[split]:
            side = "training" if split == "train" else "validation"
            raise EstimationError(
                f"no {side} pair: {len(names)} images registered, {len(held)} held out, "
                f"{len(chosen)} pairs with common points, none of them "
                f"{'between two held-out images' if split == 'val' else 'between two training images'} "
                f"passes the rules (see {out / STATS}); give more photos of the place"
                + (" or a larger --holdout" if split == "val" else ""))
    # Always written and always passed: build_real would otherwise read a cameras.txt that
    # happens to lie among the photos.
    dist = shared_distortion(v.camera for v in views.values())
    cameras = out / "cameras.txt"
    _write_text(cameras, "# no lens distortion\n" if dist is None else distortion_header(dist))
    for split in ("train", "val"):
        _write_text(out / f"{split}_pairs.txt", "\n".join(lines[split]) + "\n")
    skipped: list[str] = []
    caches, written = {}, {}
    for split in ("train", "val"):
        cb = None if progress is None else (lambda i, n, s=split: progress(f"label {s}", i, n))
        try:
            caches[split], written[split], skip = build_real(
                out / f"{split}_pairs.txt", photos, out / f"{split}.h5", cameras=cameras,
                feature_cache=feature_cache, progress=cb, max_size=max_size)
        except InputError as exc:  # every pair skipped (too few matches): nothing to write
            raise EstimationError(f"no {split} pair could be labelled ({exc})") from None
        skipped += [f"{split}: {s}" for s in skip]
    return PairsResult(out, held, [n for n in names if n not in set(held)], len(chosen),
                       written["train"], written["val"], caches["train"], caches["val"], cameras, skipped)
