"""Reading a finished ``vsmatch batch`` output folder (its ``summary.json`` and
``pairs/*_matches.npz``) for the COLMAP export, and the helpers the colmap modules share.

Batch describes every image once, so the keypoints of an image are the same arrays in every
pair it is in; reading checks that and refuses otherwise (the keypoint indices of the matches
would not agree across pairs).
"""
from __future__ import annotations

import json
import re
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vsmatch.camera import Camera
from vsmatch.errors import InputError

SUMMARY_VERSION = 1


@dataclass
class ExportImage:
    """One image of the export: its name (relative to the image folder), keypoints
    (N, 2) float32 in OpenCV pixels, size (width, height), and camera."""

    name: str
    keypoints: np.ndarray
    size: tuple[int, int]
    camera: Camera


@dataclass
class ExportPair:
    """One successful pair: raw NN matches (M, 2) int64 into the images' keypoints, the
    inlier mask (M,) bool of vsmatch's estimate, its E (3, 3) and pose x1 = R x0 + t, and the
    pose's confidence (None: unknown)."""

    name0: str
    name1: str
    nn_matches: np.ndarray
    inliers: np.ndarray
    E: np.ndarray
    R: np.ndarray
    t: np.ndarray
    confidence: float | None = None

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())


@dataclass
class BatchExport:
    """What a batch output folder holds for COLMAP: images with keypoints, pairs with a
    pose, and the images left out with the reason (failed to load, in no successful pair)."""

    images: dict[str, ExportImage]
    pairs: list[ExportPair]
    left_out: dict[str, str]
    image_root: Path | None
    #: some cameras came from the photos (EXIF or estimated: batch without intrinsics), not
    #: from a calibration: the database is then UNCALIBRATED and the mapper refines them
    self_calibrated: bool = False


def _cameras_of_result(z: Any) -> tuple[Camera, Camera]:
    """The cameras a result was computed with: its ``cameras`` key is JSON
    ``[[K(9) dist...], [K(9) dist...]]`` (batch.camera_signature), K0/K1 as a fallback."""
    try:
        sig = json.loads(str(z["cameras"]))
        cams = tuple(Camera(np.array(s[:9]).reshape(3, 3), np.array(s[9:]) if len(s) > 9 else None)
                     for s in sig)
        if len(cams) == 2:
            return cams  # type: ignore[return-value]
    except (ValueError, TypeError, KeyError):
        pass
    return Camera(z["K0"]), Camera(z["K1"])


def _add_image(images: dict[str, ExportImage], name: str, kpts: np.ndarray, size: np.ndarray,
               cam: Camera, where: Path) -> None:
    size_t = (int(size[0]), int(size[1]))
    cam = Camera(cam.K, cam.dist, *size_t)
    old = images.get(name)
    if old is None:
        images[name] = ExportImage(name, np.asarray(kpts, np.float32), size_t, cam)
        return
    if not np.array_equal(old.keypoints, kpts):
        raise InputError(
            f"{where}: the keypoints of {name} differ from those of another pair; the export "
            "needs each image described once (one batch run, one feature cache)")
    if not old.camera.same_as(cam):
        raise InputError(f"{where}: image {name} has different intrinsics in different pairs")


def _confidence_of(z) -> float | None:
    """A result's confidence; None when it has none (written before confidences, or NaN)."""
    if "confidence" not in z.files:
        return None
    c = float(z["confidence"])
    return c if np.isfinite(c) else None


def read_batch_output(batch_dir: str | Path) -> BatchExport:
    """The images, keypoints and successful pairs of a finished ``vsmatch batch`` folder.

    Reads ``summary.json`` (the pair records and failed images) and every ``ok`` pair's
    ``pairs/*_matches.npz`` (keys ``keypoints0/1``, ``nn_matches``, ``inliers``, ``E``, ``R``,
    ``t``, ``image_size0/1``, ``cameras``).
    """
    root = Path(batch_dir)
    summary = root / "summary.json"
    try:
        doc = json.loads(summary.read_text(encoding="utf-8"))
        records = doc["pairs"]
    except FileNotFoundError:
        raise InputError(f"{root} is not a finished batch output folder (no summary.json)") from None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"cannot read {summary}: {exc}") from None
    src = doc.get("source", {})
    image_root = Path(src.get("folder") or src.get("root")) if (src.get("folder") or src.get("root")) else None
    left_out: dict[str, str] = dict(doc.get("failed_images") or {})
    images: dict[str, ExportImage] = {}
    pairs: list[ExportPair] = []
    seen: set[str] = set()
    sources: set[str] = set()
    for rec in records:
        seen.update((rec["image0"], rec["image1"]))
        if rec.get("status") != "ok" or not rec.get("result"):
            continue
        path = root / rec["result"]
        try:
            with np.load(path) as z:
                n0, n1 = str(z["image0"]), str(z["image1"])
                cam0, cam1 = _cameras_of_result(z)
                sources.update(str(z[k]) for k in ("K0_source", "K1_source") if k in z.files)
                _add_image(images, n0, z["keypoints0"], z["image_size0"], cam0, path)
                _add_image(images, n1, z["keypoints1"], z["image_size1"], cam1, path)
                pairs.append(ExportPair(n0, n1, np.asarray(z["nn_matches"], np.int64).reshape(-1, 2),
                                        np.asarray(z["inliers"], bool).reshape(-1),
                                        np.asarray(z["E"], np.float64), np.asarray(z["R"], np.float64),
                                        np.asarray(z["t"], np.float64).reshape(3),
                                        _confidence_of(z)))
        except (OSError, ValueError, KeyError) as exc:
            raise InputError(f"cannot read batch result {path}: {exc}") from None
    for name in sorted(seen - set(images) - set(left_out)):
        reasons = sorted({r["reason"] for r in records if name in (r["image0"], r["image1"])
                          and r.get("reason")})
        left_out[name] = "no pair with a pose" + (f" ({reasons[0]})" if reasons else "")
    return BatchExport(images, pairs, left_out, image_root,
                       self_calibrated=bool(sources - {"file"}))


def remove_stale(folder: Path, prefix: str) -> None:
    for p in folder.glob(f"{prefix}*"):
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)


def run_settings(batch_dir: str | Path) -> dict[str, Any]:
    """The settings of a batch output folder (its run.json), {} when unreadable."""
    try:
        return json.loads((Path(batch_dir) / "run.json").read_text(encoding="utf-8"))["settings"]
    except (OSError, ValueError, KeyError, TypeError):
        return {}


def left_out_hint(left_out: dict[str, str]) -> str:
    if not left_out:
        return ""
    name, why = next(iter(sorted(left_out.items())))
    more = f" and {len(left_out) - 1} more" if len(left_out) > 1 else ""
    return f" ({name}: {why}{more})"


def natural_order(name: str) -> list[Any]:
    # img2 before img10 (the order batch lists a folder in); ties broken by the plain name.
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)] + [name]
