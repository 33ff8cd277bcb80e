"""Result files of a batch run: where they go, what they hold, and reading them back.

Every file is written to a temporary name in its folder and renamed (``write_atomic``), so a
killed run leaves no half file. A pair's outcome is one file: ``pairs/<stem>_matches.npz``
(keys: ``RESULT_KEYS`` and the rest of ``result_arrays``) or ``pairs/<stem>_failed.json``.
Both carry the pair's *key* (stamps of both images and the camera signature) so that a resumed
run knows whether the file is still valid for the images and cameras as they are now.
"""
from __future__ import annotations

import io
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from vsmatch.batch.pairing import BatchPair
from vsmatch.camera import Camera
from vsmatch.files import write_bytes_atomic

# Keys every result .npz has; a file without them is treated as incomplete and redone.
RESULT_KEYS = (
    "keypoints0", "keypoints1", "matches", "match_confidence", "E", "R", "t", "inliers",
    "nn_matches", "scores", "num_matches", "num_inliers", "time", "stamp0", "stamp1", "cameras",
)

#: (stamp of image 0, stamp of image 1, camera signature): what a result was made from.
PairKey = tuple[str, str, str]


class Layout:
    """File names inside OUT."""

    def __init__(self, out: Path, cache_dir: Path | None = None) -> None:
        self.out = out
        self.pairs = out / "pairs"
        self.features = cache_dir if cache_dir is not None else out / "features"
        self.owns_features = cache_dir is None
        self.run = out / "run.json"
        self.csv = out / "summary.csv"
        self.json = out / "summary.json"
        self.lock = out / ".lock"
        self.cameras = out / "cameras.json"  # self-calibrated cameras (batch.selfcal)

    def ok(self, pair: BatchPair) -> Path:
        return self.pairs / f"{pair.stem}_matches.npz"

    def failed(self, pair: BatchPair) -> Path:
        return self.pairs / f"{pair.stem}_failed.json"

    def rel(self, p: Path) -> str:
        return p.relative_to(self.out).as_posix()


# ---------------------------------------------------------------------------- bytes on disk


def write_atomic(path: Path, data: bytes) -> None:
    write_bytes_atomic(path, data)


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def json_bytes(obj: Any) -> bytes:
    return (json.dumps(obj, indent=1, allow_nan=False) + "\n").encode()


def file_stamp(path: Path) -> str:
    """``size:mtime_ns`` of a file, or ``missing``: results store it to detect edited images."""
    try:
        st = path.stat()
    except OSError:
        return "missing"
    return f"{st.st_size}:{st.st_mtime_ns}"


# ---------------------------------------------------------------------------- contents


def superglue_matches(nn: np.ndarray, inliers: np.ndarray, scores: np.ndarray,
                      n0: int) -> tuple[np.ndarray, np.ndarray]:
    """SuperGlue's per-keypoint arrays from our per-match ones.

    ``matches`` (N0,) int64: for keypoint i of image 0, the index of its match in keypoints1 if
    the match is an inlier of the estimate, else -1. ``match_confidence`` (N0,) float32: that
    match's score, 0 where ``matches`` is -1 (as SuperGlue writes it).
    """
    m = np.full(n0, -1, np.int64)
    conf = np.zeros(n0, np.float32)
    nn = np.asarray(nn, np.int64).reshape(-1, 2)
    sel = np.asarray(inliers, bool).reshape(-1)
    m[nn[sel, 0]] = nn[sel, 1]
    conf[nn[sel, 0]] = np.asarray(scores, np.float32).reshape(-1)[sel]
    return m, conf


def result_arrays(res: Any, pair: BatchPair, cam0: Camera, cam1: Camera, seconds: float,
                  key: PairKey) -> dict[str, np.ndarray]:
    """The .npz of one pair: SuperGlue's four keys plus our pose, inlier mask and inputs. The file
    follows SuperGlue's convention and the pairs file's name0 name1: its keys count the images 0
    and 1 (``keypoints0`` is ``PoseResult.keypoints1``, the first image's)."""
    m, conf = superglue_matches(res.matches, res.inliers, res.scores, len(res.keypoints1))
    return {
        "keypoints0": res.keypoints1.astype(np.float32),
        "keypoints1": res.keypoints2.astype(np.float32),
        "matches": m,
        "match_confidence": conf,
        "E": np.asarray(res.E, np.float64), "R": np.asarray(res.R, np.float64),
        "t": np.asarray(res.t, np.float64).reshape(3),
        "inliers": np.asarray(res.inliers, bool),
        "nn_matches": np.asarray(res.matches, np.int64),
        "scores": np.asarray(res.scores, np.float32),
        "K0": cam0.K, "K1": cam1.K,
        # 'file' (--K, --cameras, a pairs file) or self-calibration's 'exif'/'estimated'/'prior'
        "K0_source": np.array(pair.source0 or "file"), "K1_source": np.array(pair.source1 or "file"),
        "image0": np.array(pair.name0), "image1": np.array(pair.name1),
        "image_size0": np.array(res.image_size1, np.int64),
        "image_size1": np.array(res.image_size2, np.int64),
        "method": np.array(res.method), "threshold": np.array(float(res.threshold)),
        "num_matches": np.array(res.num_matches, np.int64),
        "num_inliers": np.array(res.num_inliers, np.int64),
        "time": np.array(float(seconds)),
        # P[pose error < 5 deg] (vsmatch/confidence.py); NaN when there is no confidence model
        "confidence": np.array(np.nan if res.confidence is None else float(res.confidence)),
        "timings": np.array(json.dumps({k: float(v) for k, v in res.timings.items()})),
        "stamp0": np.array(key[0]), "stamp1": np.array(key[1]), "cameras": np.array(key[2]),
    }


def make_record(pair: BatchPair, status: str, reason: str | None = None, num_matches: int = 0,
                num_inliers: int = 0, seconds: float | None = None, result: str | None = None,
                resumed: bool = False, confidence: float | None = None) -> dict[str, Any]:
    """A pair's row of the summary (keys: CONTRIBUTING "Batch")."""
    conf = None if confidence is None or not math.isfinite(confidence) else float(confidence)
    return {"pair": pair.index, "image0": pair.name0, "image1": pair.name1, "status": status,
            "num_matches": int(num_matches), "num_inliers": int(num_inliers), "confidence": conf,
            "time_s": None if seconds is None or not math.isfinite(seconds) else float(seconds),
            "reason": reason, "result": result, "resumed": resumed}


# ---------------------------------------------------------------------------- writing, reading


def write_result(layout: Layout, pair: BatchPair, res: Any, cam0: Camera, cam1: Camera,
                 seconds: float, key: PairKey) -> dict[str, Any]:
    """Write a successful pair's .npz (atomically), drop an earlier failure record of it."""
    path = layout.ok(pair)
    write_atomic(path, npz_bytes(result_arrays(res, pair, cam0, cam1, seconds, key)))
    layout.failed(pair).unlink(missing_ok=True)
    return make_record(pair, "ok", None, res.num_matches, res.num_inliers, seconds,
                       layout.rel(path), confidence=res.confidence)


def write_failure(layout: Layout, pair: BatchPair, reason: str, error: str, key: PairKey,
                  seconds: float | None = None, detail: str | None = None) -> dict[str, Any]:
    """Record a failed pair (atomically) and drop a result of an earlier run of it."""
    doc = {"image0": pair.name0, "image1": pair.name1, "status": "failed", "reason": reason,
           "error": error, "time_s": seconds, "stamp0": key[0], "stamp1": key[1],
           "cameras": key[2]}
    if detail:
        doc["traceback"] = detail  # a bug: kept for the report, never printed
    path = layout.failed(pair)
    write_atomic(path, json_bytes(doc))
    layout.ok(pair).unlink(missing_ok=True)
    return make_record(pair, "failed", reason, seconds=seconds, result=layout.rel(path))


def _read_result(layout: Layout, pair: BatchPair, p: Path, key: PairKey) -> dict[str, Any] | None:
    with np.load(p) as z:
        if not set(RESULT_KEYS) <= set(z.files):
            return None
        if (str(z["stamp0"]), str(z["stamp1"]), str(z["cameras"])) != key:
            return None
        # (a result written before confidences existed has none: it stays valid, without one)
        conf = float(z["confidence"]) if "confidence" in z.files else None
        return make_record(pair, "ok", None, int(z["num_matches"]), int(z["num_inliers"]),
                           float(z["time"]), layout.rel(p), resumed=True, confidence=conf)


def _read_failure(layout: Layout, pair: BatchPair, p: Path, key: PairKey) -> dict[str, Any] | None:
    doc = json.loads(p.read_text(encoding="utf-8"))
    if ((doc.get("stamp0"), doc.get("stamp1"), doc.get("cameras")) != key
            or doc.get("status") != "failed"):
        return None
    return make_record(pair, "failed", doc.get("reason"), seconds=doc.get("time_s"),
                       result=layout.rel(p), resumed=True)


def read_existing(layout: Layout, pair: BatchPair, key: PairKey) -> dict[str, Any] | None:
    """The record of a pair finished by an earlier run, or None when it must be (re)done.

    ``key`` = (stamp of image 0, stamp of image 1, camera signature). A result counts when it
    reads back with every key and was made from these images and cameras. If both a result and
    a failure record exist (a run killed between writing one and removing the other), the newer
    one is the pair's last outcome.
    """
    cands = []
    for p in (layout.ok(pair), layout.failed(pair)):
        try:
            cands.append((p.stat().st_mtime_ns, p))
        except OSError:
            pass
    for _, p in sorted(cands, reverse=True):
        try:
            read = _read_result if p.suffix == ".npz" else _read_failure
            rec = read(layout, pair, p, key)
        except Exception:  # noqa: BLE001 - unreadable or foreign file: redo the pair
            continue
        if rec is not None:
            return rec
    return None
