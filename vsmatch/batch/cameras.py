"""Step 2 of a batch run, intrinsics: the one place where each pair's two cameras are resolved.

A run's cameras come from one source: ``--K`` (one camera for every image), ``--cameras`` (a
per-image table), the K0/K1 of a pairs file, or, when none is given, the photos themselves
(``auto``: EXIF, else a focal length estimated per camera, ``selfcal``; the pairs then carry
their K0/K1 as from a pairs file). ``resolve_intrinsics`` picks the source once
for the run; ``Intrinsics.cameras(pair)`` gives the two cameras of a pair (in the worker, right
before the pair is estimated). A new source of intrinsics (EXIF, a COLMAP database) is a new
branch of ``resolve_intrinsics`` and of ``Intrinsics.cameras``; nothing else needs to change.
"""
from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vsmatch.batch.pairing import BatchPair
from vsmatch.camera import Camera, CameraTable, load_camera, load_camera_table
from vsmatch.camera.exif import guess_camera
from vsmatch.errors import InputError, VsmatchError, one_line


@dataclass
class Intrinsics:
    """Where each image's camera comes from: one ``shared`` camera, a per-image ``table``, or
    the K of each pair (both None: a pairs file's, or self-calibration's when ``auto``).
    ``source`` describes it for run.json."""

    shared: Camera | None = None
    table: CameraTable | None = None
    source: dict[str, Any] = field(default_factory=dict)
    auto: bool = False

    def cameras(self, pair: BatchPair) -> tuple[Camera, Camera]:
        """(camera of image 0, camera of image 1); raises IntrinsicsError/InputError."""
        if self.shared is not None:
            return self.shared, self.shared
        if self.table is not None:
            return self.table.get(pair.name0), self.table.get(pair.name1)
        if pair.K0 is None or pair.K1 is None:
            if self.auto:
                raise InputError(f"pair {pair.name0} {pair.name1}: no camera for one of its "
                                 "images (it could not be read)")
            raise InputError(f"pair {pair.name0} {pair.name1} has no intrinsics")
        return Camera(pair.K0), Camera(pair.K1)


def resolve_intrinsics(k_file: str | Path | None, cameras: str | Path | None,
                       pairs: Sequence[BatchPair]) -> Intrinsics:
    """``--K`` (one camera for all), ``--cameras`` (per image), else the pairs file's K, else
    (no pair has K) self-calibration from the photos."""
    if k_file is not None and cameras is not None:
        raise InputError("give either --K (one camera for every image) or --cameras, not both")
    if k_file is not None:
        p = Path(k_file)
        return Intrinsics(shared=load_camera(p), source={"K": str(p)})
    if cameras is not None:
        p = Path(cameras)
        table = load_camera_table(p)
        return Intrinsics(shared=table.default if not table.by_name else None,
                          table=table if table.by_name else None,
                          source={"cameras": str(p)})
    missing = [p for p in pairs if p.K0 is None or p.K1 is None]
    if missing and len(missing) == len(pairs):
        return Intrinsics(source={"self_calibrated": "cameras.json"}, auto=True)
    if missing:
        raise InputError(
            f"no intrinsics for pair {missing[0].name0} {missing[0].name1}: give --K (one "
            "camera for every image), --cameras (per image), or a pairs file with K0 and K1"
        )
    return Intrinsics(source={"pairs_file": True})


def camera_signature(intrinsics: Intrinsics, pair: BatchPair) -> str:
    """The cameras a pair is computed with (K and distortion of both), as a string.

    Stored in every result and compared on resume, so a pair is redone exactly when its
    intrinsics changed (a pair whose camera could not be found is retried once it can be).
    """
    try:
        cams = intrinsics.cameras(pair)
    except VsmatchError as exc:
        return f"unresolved: {one_line(exc)}"
    sig = [[float(v) for v in c.K.ravel()] + ([] if c.dist is None else [float(v) for v in c.dist])
           for c in cams]
    return json.dumps(sig)


@dataclass(frozen=True)
class ImageInfo:
    """What the feature stage learnt about one image for self-calibration: its size as
    loaded (orientation applied), its EXIF camera (K or None) and the EXIF "Make Model"."""

    size: tuple[int, int]
    exif_K: np.ndarray | None
    camera_id: str | None
    warning: str | None = None


def image_info(path: Path, image_size: tuple[int, int]) -> ImageInfo:
    """``ImageInfo`` of an image the feature stage has read (``image_size`` = (w, h))."""
    g = guess_camera(path, image_size)
    return ImageInfo((int(image_size[0]), int(image_size[1])),
                     g.camera.K if g.source == "exif" else None, g.camera_id, g.warning)
