"""Step 2b of a batch run given no intrinsics (no --K, --cameras or K in the pairs file): each
image's camera from the photos themselves.

* An image whose EXIF gives a focal length (``camera.exif.guess_camera``) uses that camera
  (source ``exif``), principal point at the centre.
* The others are grouped by camera: the same size and the same EXIF camera ("Make Model", or
  none). One focal length is estimated per group, shared by all its images, from up to
  ``CALIBRATION_PAIRS`` of the run's pairs inside the group (spread over the run): each pair
  runs the single-pair flow without K (``pipeline.estimate_with_guesses``: prune with the
  prior, PoseLib's shared-focal solver on what the pruning kept), and the group takes the
  median of the pairs that recovered a focal length (source ``estimated``). A group with no
  pair inside it is calibrated on pairs with an EXIF image instead; one that no pair can
  calibrate (forward motion, one plane) keeps COLMAP's prior 1.2 · max(w, h) (source
  ``prior``) with a warning.

The cameras go to ``OUT/cameras.json`` (written atomically, keys in docs/formats.md) before the
pair stage, and every pair then runs calibrated with them; a rerun reuses a group's focal length
while its images are unchanged (so a resumed run redoes nothing), and estimates again a group
that gained or changed images (its pairs are then redone: their cameras changed).
"""
from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from vsmatch.batch.cameras import ImageInfo
from vsmatch.batch.pairing import BatchPair
from vsmatch.batch.results import Layout, file_stamp, json_bytes, write_atomic
from vsmatch.batch.stages import run_task
from vsmatch.camera.exif import PRIOR_FOCAL_FACTOR, centred_camera

#: Pairs per camera group that estimate its focal length. The median of 20 shared-focal
#: estimates is within about 1 % of the true focal on strecha (docs/intrinsics.md); more
#: pairs cost a network pass each for little gain.
CALIBRATION_PAIRS = 20
CAMERAS_VERSION = 1


def group_key(info: ImageInfo) -> str:
    """The camera an image without an EXIF focal length is assumed to share with others."""
    return f"{info.size[0]}x{info.size[1]} {info.camera_id or '(no EXIF camera)'}"


def _spread(items: Sequence[BatchPair], limit: int) -> list[BatchPair]:
    """At most ``limit`` of ``items``, evenly spread over them (deterministic)."""
    if len(items) <= limit:
        return list(items)
    idx = np.unique(np.round(np.linspace(0, len(items) - 1, limit)).astype(int))
    return [items[i] for i in idx]


def calibration_pairs(pairs: Sequence[BatchPair], group_of: dict[str, str | None],
                      groups: Iterable[str], limit: int = CALIBRATION_PAIRS
                      ) -> dict[str, list[BatchPair]]:
    """{group: the pairs that estimate its focal length}: pairs with both images in the group,
    else pairs of one of its images with an EXIF-calibrated image (``group_of`` None)."""
    inside: dict[str, list[BatchPair]] = {g: [] for g in groups}
    with_exif: dict[str, list[BatchPair]] = {g: [] for g in groups}
    for p in pairs:
        g0, g1 = group_of.get(p.name0, "?"), group_of.get(p.name1, "?")  # "?": a bad image
        if g0 in inside and g0 == g1:
            inside[g0].append(p)
        elif g0 in inside and p.name1 in group_of and g1 is None:
            with_exif[g0].append(p)
        elif g1 in inside and p.name0 in group_of and g0 is None:
            with_exif[g1].append(p)
    return {g: _spread(inside[g] or with_exif[g], limit) for g in inside}


def combine_focals(focals: Sequence[float]) -> tuple[float, float] | None:
    """(median focal length, median relative deviation from it) of a group's estimates."""
    f = np.asarray([v for v in focals if v is not None and np.isfinite(v) and v > 0], np.float64)
    if len(f) == 0:
        return None
    med = float(np.median(f))
    return med, float(np.median(np.abs(f / med - 1.0)))


def _K_of(focal: float, size: tuple[int, int]) -> np.ndarray:
    return centred_camera(focal, size).K


# ---------------------------------------------------------------------------- OUT/cameras.json


def read_cameras(layout: Layout) -> dict[str, Any] | None:
    """OUT/cameras.json of an earlier run, or None (absent, unreadable or another version)."""
    try:
        doc = json.loads(layout.cameras.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(doc, dict) or doc.get("version") != CAMERAS_VERSION:
        return None
    return doc


def current_cameras(doc: dict[str, Any] | None, base: Path, names: Sequence[str]
                    ) -> dict[str, dict[str, Any]] | None:
    """The per-image entries of ``doc`` when it covers every image as it is now, else None."""
    if doc is None:
        return None
    images = doc.get("images", {})
    for n in names:
        e = images.get(n)
        if not isinstance(e, dict) or e.get("stamp") != file_stamp(base / n):
            return None
    return {n: images[n] for n in names}


def with_cameras(pairs: Sequence[BatchPair], images: dict[str, dict[str, Any]]) -> list[BatchPair]:
    """The pairs with K0/K1 and their sources from cameras.json's entries (an image without a
    camera, one the feature stage could not read, leaves its pair uncalibrated: it fails with
    that image's reason)."""
    out = []
    for p in pairs:
        e0, e1 = images.get(p.name0, {}), images.get(p.name1, {})
        if "K" in e0 and "K" in e1:
            p = replace(p, K0=np.asarray(e0["K"], np.float64), K1=np.asarray(e1["K"], np.float64),
                        source0=e0["source"], source1=e1["source"])
        out.append(p)
    return out


# ---------------------------------------------------------------------------- the step


def self_calibrate(pool, layout: Layout, pairs: Sequence[BatchPair], base: Path,
                   infos: dict[str, ImageInfo], failed: dict[str, tuple[str, str]], bar
                   ) -> dict[str, Any]:
    """Every image's camera (see the module docstring) -> the cameras.json document, written.

    infos: ImageInfo of every usable image; failed: the images the feature stage could not use.
    """

    old = read_cameras(layout) or {}
    old_images, old_groups = old.get("images", {}), old.get("groups", {})
    stamps = {n: file_stamp(base / n) for n in [*infos, *failed]}
    group_of = {n: None if i.exif_K is not None else group_key(i) for n, i in infos.items()}
    members: dict[str, list[str]] = {}
    for n, g in group_of.items():
        if g is not None:
            members.setdefault(g, []).append(n)

    groups: dict[str, dict[str, Any]] = {}
    todo = []
    for g, names in members.items():
        prev = old_groups.get(g)
        unchanged = (prev is not None and sorted(prev.get("members", [])) == sorted(names)
                     and all(old_images.get(n, {}).get("stamp") == stamps[n] for n in names))
        if unchanged:
            groups[g] = prev
        else:
            todo.append(g)
    chosen = calibration_pairs(pairs, group_of, todo)
    tasks = [("focal", p) for g in todo for p in chosen[g]]
    estimates: dict[int, dict[str, Any]] = {}
    if tasks:
        t_cal = bar.add_task("focal length", total=len(tasks))
        for _, est in pool.imap_unordered(run_task, tasks, chunksize=1,
                                          on_lost=lambda item, reason: ("focal", {
                                              "pair": item[1].index, "error": reason})):
            estimates[est["pair"]] = est
            bar.advance(t_cal)
    for g in todo:
        names = members[g]
        size = infos[names[0]].size
        focals = []
        for p in chosen[g]:
            e = estimates.get(p.index, {})
            for name, key in ((p.name0, "focal0"), (p.name1, "focal1")):
                if group_of.get(name) == g and e.get(key) is not None:
                    focals.append(e[key])
                    break  # a shared-focal pair gives one estimate, not two
        got = combine_focals(focals)
        entry: dict[str, Any] = {"members": sorted(names), "size": list(size),
                                 "pairs_tried": len(chosen[g]), "pairs_used": len(focals)}
        if got is None:
            why = ("no pair of the run joins its images to one another or to an EXIF image"
                   if not chosen[g] else "no pair recovered it (forward motion or one plane?)")
            entry.update(source="prior", focal=PRIOR_FOCAL_FACTOR * max(size), spread=None,
                         warning=f"focal length of camera {g} not recoverable: {why}; using the "
                                 "prior 1.2 x max(w, h) (pass --K or --cameras for a reliable pose)")
        else:
            entry.update(source="estimated", focal=got[0], spread=got[1])
        groups[g] = entry

    images: dict[str, dict[str, Any]] = {}
    for n, info in infos.items():
        g = group_of[n]
        if g is None:
            images[n] = {"stamp": stamps[n], "source": "exif", "group": None,
                         "K": np.asarray(info.exif_K, np.float64).tolist()}
        else:
            images[n] = {"stamp": stamps[n], "source": groups[g]["source"], "group": g,
                         "K": _K_of(groups[g]["focal"], info.size).tolist()}
    for n, (reason, _) in failed.items():
        images[n] = {"stamp": stamps[n], "failed": reason}
    doc = {"version": CAMERAS_VERSION, "images": images, "groups": groups}
    write_atomic(layout.cameras, json_bytes(doc))
    return doc


def summary_of(doc: dict[str, Any]) -> dict[str, Any]:
    """What run.json / summary.json say about self-calibrated cameras."""
    images = doc.get("images", {}).values()
    return {
        "self_calibrated": "cameras.json",
        "exif_images": sum(e.get("source") == "exif" for e in images),
        "groups": {g: {k: v for k, v in e.items() if k != "members"} | {"images": len(e["members"])}
                   for g, e in doc.get("groups", {}).items()},
    }

