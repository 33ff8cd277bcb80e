"""Stage 1 of ``vsmatch adapt``: the photos -> a COLMAP sparse model, by ``vsmatch reconstruct``.

The classic pipeline, not the network being adapted: the pseudo ground truth must not inherit
the network's own mistakes. ``ratio+poselib`` gives each pair its two-view geometry (Lowe's
ratio test and PoseLib, the strongest classic method measured here), then guided matching of
8000 SIFT keypoints, pycolmap's incremental mapper and bundle adjustment
(:func:`vsmatch.colmap.reconstruct`). K comes from ``--K``, else EXIF, else one focal length per
camera estimated from the pairs and refined by bundle adjustment, as ``reconstruct`` does.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from vsmatch.batch import BatchSettings, list_images
from vsmatch.colmap import MIN_NUM_INLIERS, reconstruct
from vsmatch.errors import EstimationError, InputError

METHOD = "ratio+poselib"
# Fewest registered images worth adapting to: MIN_HELD_OUT for validation plus two to train on.
MIN_REGISTERED = 4


def finished(out: str | Path) -> dict[str, Any] | None:
    """The summary of a finished reconstruction in ``out`` (summary.json with a model and
    sparse/0), else None. summary.json is written after the model, so it marks the end."""
    out = Path(out)
    try:
        doc = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not doc.get("models") or not (out / "sparse" / "0").is_dir():
        return None
    return doc


def registered(summary: dict[str, Any]) -> list[str]:
    """Names of the images in the largest model."""
    return list(summary["models"][0]["registered"]) if summary.get("models") else []


def check_photos(photos: str | Path) -> None:
    """InputError when ``photos`` is not a folder or holds too few images."""
    photos = Path(photos)
    if not photos.is_dir():
        raise InputError(f"PHOTOS must be a folder of photos: {photos}")
    names = list_images(photos)
    if len(names) < MIN_REGISTERED:
        raise InputError(f"{photos} has {len(names)} photo(s); adapt needs at least "
                         f"{MIN_REGISTERED} of one place (more is better: 20-30)")


def reconstruct_photos(photos: str | Path, out: str | Path, *, k_file: str | Path | None,
                       max_size: int, min_inliers: int = MIN_NUM_INLIERS, workers: int = 1,
                       progress: bool = False, console=None) -> dict[str, Any]:
    """Reconstruct ``photos`` into ``out`` (skipped when already finished); returns its
    summary (``vsmatch reconstruct``'s summary.json). EstimationError when fewer than
    MIN_REGISTERED images are registered. ``min_inliers``: pairs with fewer inlier matches stay
    out of the mapper's view graph (``reconstruct --min-inliers``)."""
    check_photos(photos)
    summary = finished(out)
    if summary is None:
        settings = BatchSettings(method=METHOD, max_size=max_size)
        reconstruct(photos, out, k_file=k_file, settings=settings, workers=workers,
                    min_inliers=min_inliers, progress=progress, console=console)
        summary = finished(out)
        if summary is None:  # reconstruct raises when it makes no model
            raise EstimationError(f"the reconstruction in {out} made no model")
    got = registered(summary)
    if len(got) < MIN_REGISTERED:
        raise EstimationError(
            f"only {len(got)} of {summary['num_images']} photos were registered in one model "
            f"(adapt needs {MIN_REGISTERED}+ of one place, seen from overlapping viewpoints; "
            f"photos with little texture may need a lower --min-inliers); "
            f"see {Path(out) / 'summary.json'}")
    return summary
