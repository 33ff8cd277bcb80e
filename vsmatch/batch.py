"""Batch processing behind ``vsmatch batch``: many pairs, resumable, failures recorded.

A run has two phases over the same worker processes (``parallel.WorkerPool``; the model, if
the method needs one, is loaded once per worker):

1. **features**: every image that a pending pair needs is read and described once
   (``FeatureCache`` with an on-disk directory, ``OUT/features`` by default). An image that
   cannot be used is recorded once, with its reason, and every pair that contains it fails
   with that reason without being retried.
2. **pairs**: each pending pair goes through ``TwoViewEstimator.estimate`` (features come from
   the cache: each image is computed once however many pairs it is in) and its result is
   written by the worker, atomically, as soon as it is known.

Output folder::

    OUT/run.json                    the settings; a rerun with other settings is refused
    OUT/pairs/<s0>_<s1>_matches.npz one per successful pair (keys: README "Batch results")
    OUT/pairs/<s0>_<s1>_failed.json one per failed pair: the reason, the error type
    OUT/features/                   the feature cache (.npz per image)
    OUT/summary.csv, summary.json   every pair: status, inliers, time, reason

Resuming: a pair is skipped when its result (or failure record) exists, reads back, and was
made from the images as they are now (size and mtime of both files are stored in it), so a
fixed image is retried and an unchanged deterministic failure is not. Every file is written
to a temporary name in its folder and renamed, so a killed run leaves no half file; the
temporary files a kill leaves behind are removed by the next run, which holds ``OUT/.lock``
while it works.
"""
from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import math
import os
import re
import time
import traceback
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from vsmatch.camera import Camera, CameraTable, load_camera, load_camera_table
from vsmatch.errors import InputError, VsmatchError, as_known, one_line
from vsmatch.features import DEFAULT_MAX_SIZE, SIFT_NUM_FEATURES

RUN_VERSION = 1
SUMMARY_VERSION = 1
IMAGE_EXTENSIONS = frozenset(
    {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".pgm", ".ppm", ".pnm", ".jp2"}
)
# Keys every result .npz has; a file without them is treated as incomplete and redone.
RESULT_KEYS = (
    "keypoints0", "keypoints1", "matches", "match_confidence", "E", "R", "t", "inliers",
    "nn_matches", "scores", "num_matches", "num_inliers", "time", "stamp0", "stamp1", "cameras",
)
CSV_COLUMNS = ("pair", "image0", "image1", "status", "num_matches", "num_inliers", "time_s",
               "reason", "result")


# ============================================================================ inputs


@dataclass(frozen=True)
class BatchPair:
    """One pair of the run. K0/K1 (3, 3) come from a pairs file with intrinsics, else None."""

    index: int
    name0: str
    name1: str
    stem: str
    K0: np.ndarray | None = None
    K1: np.ndarray | None = None


@dataclass
class BatchSettings:
    """Everything that decides a pair's result; stored in OUT/run.json and compared on resume."""

    method: str = ""
    weights: str = "default"
    backend: str = "torch"
    device: str = "cpu"
    onnx: str | None = None
    threshold: float = 1.0
    prob: float = 0.999
    max_iters: int = 10000
    num_features: int = SIFT_NUM_FEATURES
    max_size: int = DEFAULT_MAX_SIZE

    def fingerprint(self) -> dict[str, Any]:
        """The settings that change results (device and worker count do not)."""
        d = asdict(self)
        d.pop("device")
        from vsmatch.pipeline import is_vsformer

        if not is_vsformer(self.method):  # the network settings only matter with the network
            d.update(weights=None, backend=None, onnx=None)
        return d


@dataclass
class Intrinsics:
    """Where each image's camera comes from: one ``shared`` camera, a per-image ``table``, or
    the K of the pairs file (both None). ``source`` describes it for run.json."""

    shared: Camera | None = None
    table: CameraTable | None = None
    source: dict[str, Any] = field(default_factory=dict)

    def cameras(self, pair: BatchPair) -> tuple[Camera, Camera]:
        if self.shared is not None:
            return self.shared, self.shared
        if self.table is not None:
            return self.table.get(pair.name0), self.table.get(pair.name1)
        if pair.K0 is None or pair.K1 is None:
            raise InputError(f"pair {pair.name0} {pair.name1} has no intrinsics")
        return Camera(pair.K0), Camera(pair.K1)


def resolve_intrinsics(k_file: str | Path | None, cameras: str | Path | None,
                       pairs: Sequence[BatchPair]) -> Intrinsics:
    """``--K`` (one camera for all), ``--cameras`` (per image), else the pairs file's K."""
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


def _natural_key(name: str) -> list[Any]:
    # img2 before img10; ties broken by the plain name so the order is total.
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)] + [name]


def list_images(folder: str | Path) -> list[str]:
    """Image file names directly in ``folder`` (by extension, hidden files skipped), in
    natural order. A file with an image extension is listed even when it is not an image:
    the run then records why it cannot be used."""
    root = Path(folder)
    if not root.is_dir():
        raise InputError(f"not a folder: {root}")
    try:
        names = [e.name for e in os.scandir(root)
                 if not e.name.startswith(".") and Path(e.name).suffix.lower() in IMAGE_EXTENSIONS
                 and not e.is_dir()]
    except OSError as exc:
        raise InputError(f"cannot list {root}: {exc.strerror or exc}") from None
    return sorted(names, key=_natural_key)


def parse_pairing(spec: str) -> tuple[str, int]:
    """``sequential:W`` (each image with the next W) or ``exhaustive`` (all pairs i < j)."""
    s = str(spec).strip().lower()
    if s == "exhaustive":
        return "exhaustive", 0
    m = re.fullmatch(r"sequential(?::(\d+))?", s)
    if not m:
        raise InputError(f"bad --pairing {spec!r}: use sequential:W (W >= 1) or exhaustive")
    w = int(m.group(1) or 1)
    if w < 1:
        raise InputError(f"bad --pairing {spec!r}: the window W must be >= 1")
    return "sequential", w


def make_pairs(names: Sequence[str], pairing: str) -> list[tuple[str, str]]:
    """Pairs of image names by the pairing rule, in a stable order (image i, then partner j)."""
    kind, w = parse_pairing(pairing)
    n = len(names)
    if kind == "exhaustive":
        return [(names[i], names[j]) for i in range(n) for j in range(i + 1, n)]
    return [(names[i], names[j]) for i in range(n) for j in range(i + 1, min(n, i + 1 + w))]


def _safe(name: str) -> str:
    stem = str(Path(name).with_suffix(""))
    return re.sub(r"[^A-Za-z0-9._+-]+", "-", stem.replace("\\", "/").replace("/", "-")).strip("-")


def result_stems(names: Sequence[tuple[str, str]]) -> list[str]:
    """File-name stem per pair, ``<stem0>_<stem1>`` as SuperGlue names its outputs.

    Pairs whose stems coincide (``a/x.jpg`` and ``a-x.png``; case-insensitive file systems
    count too) or are too long get a short hash of both names, so no two pairs share a file.
    """
    def digest(a: str, b: str) -> str:
        return hashlib.sha1(f"{a}\0{b}".encode()).hexdigest()[:10]

    stems = [f"{_safe(a)}_{_safe(b)}" for a, b in names]
    seen: dict[str, set[tuple[str, str]]] = {}
    for s, pair in zip(stems, names):
        seen.setdefault(s.lower(), set()).add(pair)
    out = []
    for s, (a, b) in zip(stems, names):
        if len(seen[s.lower()]) > 1 or len(s) > 180:
            s = f"{s[:160]}_{digest(a, b)}"
        out.append(s)
    return out


def build_pairs(source: str | Path, pairs_file: str | Path | None = None,
                root: str | Path | None = None, pairing: str = "sequential:1"
                ) -> tuple[list[BatchPair], Path, dict[str, Any]]:
    """The run's pairs, the folder image names are relative to, and a description.

    SOURCE a folder: its images paired by ``pairing``, or the pairs of ``pairs_file`` (names
    relative to SOURCE). SOURCE a file: a pairs file, names relative to ``root`` (default: the
    pairs file's folder). Repeated lines are dropped (the first is kept).
    """
    from vsmatch.data.pairs import read_pairs

    src = Path(source)
    if not src.exists():
        raise InputError(f"SOURCE not found: {src}")
    if src.is_dir():
        if root is not None:
            raise InputError("--root is for a pairs file SOURCE; with a folder the names are "
                             "relative to the folder")
        base = src
        if pairs_file is not None:
            infos = read_pairs(pairs_file)
            desc = {"kind": "pairs", "pairs_file": str(pairs_file), "root": str(base)}
        else:
            names = list_images(base)
            if len(names) < 2:
                raise InputError(f"{base} has {len(names)} image(s); at least 2 are needed")
            parse_pairing(pairing)
            infos = None
            raw = make_pairs(names, pairing)
            desc = {"kind": "folder", "folder": str(base), "pairing": pairing,
                    "num_images": len(names)}
    else:
        if pairs_file is not None:
            raise InputError("SOURCE is a pairs file already; --pairs goes with a folder SOURCE")
        base = Path(root) if root is not None else src.parent
        if not base.is_dir():
            raise InputError(f"--root is not a folder: {base}")
        infos = read_pairs(src)
        desc = {"kind": "pairs", "pairs_file": str(src), "root": str(base)}
    if infos is not None:
        raw = [(p.name0, p.name1) for p in infos]
        kmap = {(p.name0, p.name1): (p.K0, p.K1) for p in reversed(infos)}  # first line wins
    else:
        kmap = {}
    uniq = list(dict.fromkeys(raw))
    if not uniq:
        raise InputError(f"no pairs in {pairs_file or src}")
    stems = result_stems(uniq)
    pairs = [BatchPair(i, a, b, s, *kmap.get((a, b), (None, None)))
             for i, ((a, b), s) in enumerate(zip(uniq, stems))]
    desc["num_pairs"] = len(pairs)
    if len(uniq) < len(raw):
        desc["duplicates_dropped"] = len(raw) - len(uniq)
    return pairs, base, desc


# ============================================================================ output files


def _write_atomic(path: Path, data: bytes) -> None:
    from vsmatch.viz import write_bytes_atomic  # temp file in the same folder, then rename

    write_bytes_atomic(path, data)


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _json_bytes(obj: Any) -> bytes:
    return (json.dumps(obj, indent=1, allow_nan=False) + "\n").encode()


def file_stamp(path: Path) -> str:
    """``size:mtime_ns`` of a file, or ``missing``: results store it to detect edited images."""
    try:
        st = path.stat()
    except OSError:
        return "missing"
    return f"{st.st_size}:{st.st_mtime_ns}"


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
                  key: tuple[str, str, str]) -> dict[str, np.ndarray]:
    """The .npz of one pair: SuperGlue's four keys plus our pose, inlier mask and inputs."""
    m, conf = superglue_matches(res.matches, res.inliers, res.scores, len(res.keypoints0))
    return {
        "keypoints0": res.keypoints0.astype(np.float32),
        "keypoints1": res.keypoints1.astype(np.float32),
        "matches": m,
        "match_confidence": conf,
        "E": np.asarray(res.E, np.float64), "R": np.asarray(res.R, np.float64),
        "t": np.asarray(res.t, np.float64).reshape(3),
        "inliers": np.asarray(res.inliers, bool),
        "nn_matches": np.asarray(res.matches, np.int64),
        "scores": np.asarray(res.scores, np.float32),
        "K0": cam0.K, "K1": cam1.K,
        "image0": np.array(pair.name0), "image1": np.array(pair.name1),
        "image_size0": np.array(res.image_size0, np.int64),
        "image_size1": np.array(res.image_size1, np.int64),
        "method": np.array(res.method), "threshold": np.array(float(res.threshold)),
        "num_matches": np.array(res.num_matches, np.int64),
        "num_inliers": np.array(res.num_inliers, np.int64),
        "time": np.array(float(seconds)),
        "timings": np.array(json.dumps({k: float(v) for k, v in res.timings.items()})),
        "stamp0": np.array(key[0]), "stamp1": np.array(key[1]), "cameras": np.array(key[2]),
    }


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

    def ok(self, pair: BatchPair) -> Path:
        return self.pairs / f"{pair.stem}_matches.npz"

    def failed(self, pair: BatchPair) -> Path:
        return self.pairs / f"{pair.stem}_failed.json"

    def rel(self, p: Path) -> str:
        return p.relative_to(self.out).as_posix()


def _record(pair: BatchPair, status: str, reason: str | None = None, num_matches: int = 0,
            num_inliers: int = 0, seconds: float | None = None, result: str | None = None,
            resumed: bool = False) -> dict[str, Any]:
    return {"pair": pair.index, "image0": pair.name0, "image1": pair.name1, "status": status,
            "num_matches": int(num_matches), "num_inliers": int(num_inliers),
            "time_s": None if seconds is None or not math.isfinite(seconds) else float(seconds),
            "reason": reason, "result": result, "resumed": resumed}


def write_failure(layout: Layout, pair: BatchPair, reason: str, error: str,
                  key: tuple[str, str, str], seconds: float | None = None,
                  detail: str | None = None) -> dict[str, Any]:
    """Record a failed pair (atomically) and drop a result of an earlier run of it."""
    doc = {"image0": pair.name0, "image1": pair.name1, "status": "failed", "reason": reason,
           "error": error, "time_s": seconds, "stamp0": key[0], "stamp1": key[1],
           "cameras": key[2]}
    if detail:
        doc["traceback"] = detail  # a bug: kept for the report, never printed
    path = layout.failed(pair)
    _write_atomic(path, _json_bytes(doc))
    layout.ok(pair).unlink(missing_ok=True)
    return _record(pair, "failed", reason, seconds=seconds, result=layout.rel(path))


def read_existing(layout: Layout, pair: BatchPair,
                  key: tuple[str, str, str]) -> dict[str, Any] | None:
    """The record of a pair finished by an earlier run, or None when it must be (re)done.

    ``key`` = (stamp of image 0, stamp of image 1, camera signature). A result counts when it
    reads back with every key and was made from these images and cameras. If both a result and a failure record exist (a run killed between writing one and
    removing the other), the newer one is the pair's last outcome.
    """
    cands = []
    for p in (layout.ok(pair), layout.failed(pair)):
        try:
            cands.append((p.stat().st_mtime_ns, p))
        except OSError:
            pass
    for _, p in sorted(cands, reverse=True):
        try:
            if p.suffix == ".npz":
                with np.load(p) as z:
                    if not set(RESULT_KEYS) <= set(z.files):
                        continue
                    if (str(z["stamp0"]), str(z["stamp1"]), str(z["cameras"])) != key:
                        continue
                    return _record(pair, "ok", None, int(z["num_matches"]), int(z["num_inliers"]),
                                   float(z["time"]), layout.rel(p), resumed=True)
            doc = json.loads(p.read_text(encoding="utf-8"))
            if ((doc.get("stamp0"), doc.get("stamp1"), doc.get("cameras")) != key
                    or doc.get("status") != "failed"):
                continue
            return _record(pair, "failed", doc.get("reason"), seconds=doc.get("time_s"),
                           result=layout.rel(p), resumed=True)
        except Exception:  # noqa: BLE001 - unreadable or foreign file: redo the pair
            continue
    return None


# ============================================================================ workers


@dataclass
class WorkerConfig:
    """What a worker needs, sent once to each process."""

    root: str
    out: str
    cache_dir: str
    settings: BatchSettings
    intrinsics: Intrinsics


class BatchWorker:
    """Holds one process's feature cache and estimator (and so its loaded model)."""

    def __init__(self, cfg: WorkerConfig) -> None:
        from vsmatch.features import FeatureCache
        from vsmatch.pipeline import TwoViewEstimator, is_vsformer

        s = cfg.settings
        self.root = Path(cfg.root)
        self.layout = Layout(Path(cfg.out), Path(cfg.cache_dir))
        self.intrinsics = cfg.intrinsics
        # A small memory LRU on top of the disk cache: consecutive pairs share images.
        self.cache = FeatureCache(cfg.cache_dir, num_features=s.num_features, max_items=32,
                                  max_size=s.max_size)
        self.est = TwoViewEstimator(method=s.method, weights=s.weights, backend=s.backend,
                                    device=s.device, threshold=s.threshold, prob=s.prob,
                                    max_iters=s.max_iters, onnx=s.onnx,
                                    num_features=s.num_features, cache=self.cache)
        if is_vsformer(s.method):
            _ = self.est.pruner  # load the model now, once per worker; bad weights fail here

    def extract(self, name: str) -> tuple[str, tuple[str, str] | None]:
        """Features of one image into the cache -> (name, None or (reason, error type))."""
        try:
            self.cache.get(self.root / name)
            return name, None
        except Exception as exc:  # noqa: BLE001 - one bad image must not stop the run
            return name, (_reason(exc), type(exc).__name__)

    def run_pair(self, pair: BatchPair) -> dict[str, Any]:
        """Estimate one pair and write its result or failure record; returns the record."""
        p0, p1 = self.root / pair.name0, self.root / pair.name1
        key = (file_stamp(p0), file_stamp(p1), camera_signature(self.intrinsics, pair))
        t0 = time.perf_counter()
        try:
            cam0, cam1 = self.intrinsics.cameras(pair)
            res = self.est.estimate(p0, p1, cam0, cam1)
        except Exception as exc:  # noqa: BLE001 - recorded; the run goes on
            detail = None if as_known(exc) is not None else traceback.format_exc()
            return write_failure(self.layout, pair, _reason(exc), type(exc).__name__, key,
                                 time.perf_counter() - t0, detail)
        seconds = time.perf_counter() - t0
        path = self.layout.ok(pair)
        _write_atomic(path, _npz_bytes(result_arrays(res, pair, cam0, cam1, seconds, key)))
        self.layout.failed(pair).unlink(missing_ok=True)
        return _record(pair, "ok", None, res.num_matches, res.num_inliers, seconds,
                       self.layout.rel(path))


def _reason(exc: BaseException) -> str:
    """A failure's one-line reason; a bug says so (its traceback goes to the failure file)."""
    known = as_known(exc)
    if known is not None:
        return one_line(known)
    return f"internal error ({type(exc).__name__}): {one_line(exc)}"


_WORKER: BatchWorker | None = None


def _init_worker(cfg: WorkerConfig) -> None:
    global _WORKER
    _WORKER = BatchWorker(cfg)


@contextlib.contextmanager
def _forgetting_worker() -> Iterator[None]:
    # With workers == 1 the worker lives in this process: drop it (its caches, its model
    # reference) when the run ends, however it ends.
    global _WORKER
    try:
        yield
    finally:
        _WORKER = None


#: torch threads for a pair in every process, whatever --workers is (see fixed_torch_threads).
PAIR_TORCH_THREADS = 1


def _task(item: tuple[str, Any]) -> tuple[str, Any]:
    kind, arg = item
    assert _WORKER is not None, "batch worker not initialised"
    if kind == "image":
        return kind, _WORKER.extract(arg)
    from vsmatch.parallel import fixed_torch_threads

    with fixed_torch_threads(PAIR_TORCH_THREADS):
        return kind, _WORKER.run_pair(arg)


# ============================================================================ the run


@dataclass
class BatchReport:
    """What a run did: one record per pair (in pair order), failed images, counts, files."""

    records: list[dict[str, Any]]
    failed_images: dict[str, str]
    out: Path
    elapsed: float
    computed: int
    resumed: int

    @property
    def num_failed(self) -> int:
        return sum(r["status"] != "ok" for r in self.records)

    @property
    def num_ok(self) -> int:
        return sum(r["status"] == "ok" for r in self.records)

    @property
    def rate(self) -> float | None:
        """Pairs computed (not resumed) per second of this run."""
        return self.computed / self.elapsed if self.computed and self.elapsed > 0 else None


class _Lock:
    """An exclusive lock on OUT for the run (released by the OS when the process dies)."""

    def __init__(self, path: Path) -> None:
        self.path, self.fh = path, None

    def __enter__(self) -> "_Lock":
        try:
            import fcntl
        except ImportError:  # not POSIX: no lock, concurrent runs are the user's business
            return self
        self.fh = open(self.path, "a+")
        try:
            fcntl.flock(self.fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self.fh.close()
            self.fh = None
            raise InputError(f"another vsmatch batch is writing to {self.path.parent}") from None
        return self

    def __exit__(self, *exc: object) -> None:
        if self.fh is not None:
            self.fh.close()  # closing releases the flock


def _remove_stale_temps(layout: Layout) -> int:
    """Temporary files a killed run left (safe: OUT is locked; a shared --cache-dir is not
    touched, other processes may be writing there)."""
    folders = [layout.out, layout.pairs] + ([layout.features] if layout.owns_features else [])
    n = 0
    for d in folders:
        if d.is_dir():
            for f in d.glob(".*.tmp"):
                f.unlink(missing_ok=True)
                n += 1
    return n


def _check_run_file(layout: Layout, fingerprint: dict[str, Any], intrinsics: dict[str, Any]) -> None:
    """Refuse to mix results of different settings in one OUT; write run.json on first use.

    Intrinsics are not compared here: every result carries its cameras, so only the pairs
    whose cameras changed are redone.
    """
    doc = {"version": RUN_VERSION, "settings": fingerprint, "intrinsics": intrinsics}
    if layout.run.is_file():
        try:
            old = json.loads(layout.run.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise InputError(f"cannot read {layout.run}: {exc}") from None
        diffs = [k for k in sorted(set(fingerprint) | set(old.get("settings", {})))
                 if old.get("settings", {}).get(k) != fingerprint.get(k)]
        if diffs:
            was = ", ".join(f"{k}={old.get('settings', {}).get(k)!r}" for k in diffs)
            raise InputError(
                f"{layout.out} holds results made with other settings (earlier run: {was}); "
                "use another --out or delete it"
            )
        return
    _write_atomic(layout.run, _json_bytes(doc))


def _progress(console, enabled: bool):
    from rich.progress import (BarColumn, MofNCompleteColumn, Progress, ProgressColumn,
                               TextColumn, TimeElapsedColumn, TimeRemainingColumn)
    from rich.text import Text

    class _Rate(ProgressColumn):
        """Items per second over the recent window (rich's own speed estimate)."""

        def render(self, task) -> Text:
            speed = task.finished_speed or task.speed
            return Text("-- /s" if speed is None else f"{speed:.2f}/s", style="progress.data.speed")

    return Progress(TextColumn("[bold]{task.description}[/]"), BarColumn(), MofNCompleteColumn(),
                    _Rate(), TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn(),
                    console=console, disable=not enabled, transient=False)


def run_batch(
    source: str | Path,
    out: str | Path,
    *,
    pairs_file: str | Path | None = None,
    root: str | Path | None = None,
    pairing: str = "sequential:1",
    k_file: str | Path | None = None,
    cameras: str | Path | None = None,
    settings: BatchSettings | None = None,
    workers: int = 1,
    cache_dir: str | Path | None = None,
    progress: bool = False,
    console=None,
) -> BatchReport:
    """Everything ``vsmatch batch`` does but printing: pairs, features, estimates, summary."""
    from vsmatch.parallel import WorkerPool
    from vsmatch.pipeline import DEFAULT_METHOD, parse_method

    settings = replace(settings or BatchSettings())  # a copy: the caller's is not changed
    settings.method = str(settings.method or DEFAULT_METHOD).strip().lower()
    parse_method(settings.method)
    if not (settings.threshold > 0 and math.isfinite(settings.threshold)):
        raise InputError(f"--threshold must be a positive number of pixels, got {settings.threshold}")
    if workers < 1:
        raise InputError(f"--workers must be >= 1, got {workers}")
    pairs, base, desc = build_pairs(source, pairs_file, root, pairing)
    intr = resolve_intrinsics(k_file, cameras, pairs)

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out exists and is not a folder: {out}")
    layout = Layout(out, Path(cache_dir) if cache_dir is not None else None)
    try:
        layout.pairs.mkdir(parents=True, exist_ok=True)
        layout.features.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create {out}: {exc.strerror or exc}") from None

    t_start = time.perf_counter()
    with _Lock(layout.lock):
        _check_run_file(layout, settings.fingerprint(), intr.source)
        _remove_stale_temps(layout)
        records: list[dict[str, Any] | None] = [None] * len(pairs)
        pending: list[BatchPair] = []
        keys = {p.index: (file_stamp(base / p.name0), file_stamp(base / p.name1),
                          camera_signature(intr, p)) for p in pairs}
        for p in pairs:
            rec = read_existing(layout, p, keys[p.index])
            if rec is None:
                pending.append(p)
            else:
                records[p.index] = rec
        resumed = len(pairs) - len(pending)
        images = list(dict.fromkeys(n for p in pending for n in (p.name0, p.name1)))
        failed_images: dict[str, tuple[str, str]] = {}  # name -> (reason, error type)
        cfg = WorkerConfig(str(base), str(out), str(layout.features), settings, intr)
        workers = max(1, min(workers, len(pending)))
        bar = _progress(console, progress)
        with _forgetting_worker(), bar, WorkerPool(
                workers if pending else 1, _init_worker if pending else None, (cfg,)) as pool:
            if pending:
                t_img = bar.add_task("features", total=len(images))
                chunk = max(1, min(8, len(images) // (workers * 4)))
                for _, (name, failure) in pool.imap_unordered(
                        _task, [("image", n) for n in images], chunksize=chunk):
                    if failure is not None:
                        failed_images[name] = failure
                    bar.advance(t_img)
                t_pair = bar.add_task("pairs", total=len(pairs), completed=resumed)
                todo = []
                for p in pending:
                    bad = next((n for n in (p.name0, p.name1) if n in failed_images), None)
                    if bad is None:
                        todo.append(p)
                        continue
                    # Known from the features phase: record without estimating.
                    records[p.index] = write_failure(layout, p, *failed_images[bad], keys[p.index])
                    bar.advance(t_pair)
                nfail = sum(r is not None and r["status"] != "ok" for r in records)
                if nfail:
                    bar.update(t_pair, description=f"pairs ({nfail} failed)")
                chunk = max(1, min(8, len(todo) // (workers * 4)))
                for _, rec in pool.imap_unordered(_task, [("pair", p) for p in todo],
                                                  chunksize=chunk):
                    records[rec["pair"]] = rec
                    if rec["status"] != "ok":
                        nfail += 1
                        bar.update(t_pair, description=f"pairs ({nfail} failed)")
                    bar.advance(t_pair)
        final = [r for r in records if r is not None]
        report = BatchReport(final, {n: r for n, (r, _) in failed_images.items()}, out,
                             time.perf_counter() - t_start,
                             computed=len(pending), resumed=resumed)
        write_summary(report, layout, settings, desc, intr.source, workers)
    return report


def write_summary(report: BatchReport, layout: Layout, settings: BatchSettings,
                  source: dict[str, Any], intrinsics: dict[str, Any], workers: int) -> None:
    """summary.csv (one row per pair) and summary.json (the same plus the run), atomically."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for r in report.records:
        w.writerow(["" if r[c] is None else (f"{r[c]:.4f}" if c == "time_s" else r[c])
                    for c in CSV_COLUMNS])
    _write_atomic(layout.csv, buf.getvalue().encode())
    doc = {
        "version": SUMMARY_VERSION,
        "source": source,
        "intrinsics": intrinsics,
        "settings": asdict(settings),
        "workers": workers,
        "num_pairs": len(report.records),
        "num_ok": report.num_ok,
        "num_failed": report.num_failed,
        "computed": report.computed,
        "resumed": report.resumed,
        "elapsed_s": report.elapsed,
        "pairs_per_s": report.rate,
        "failed_images": report.failed_images,
        "pairs": report.records,
    }
    _write_atomic(layout.json, _json_bytes(doc))


def render_summary(report: BatchReport, max_rows: int = 20):
    """One count line, then a rich table of the failed pairs (at most ``max_rows``)."""
    from rich import box
    from rich.console import Group
    from rich.table import Table
    from rich.text import Text

    rate = f", {report.rate:.2f} pairs/s" if report.rate else ""
    line = Text(f"{len(report.records)} pairs: {report.num_ok} ok, {report.num_failed} failed "
                f"({report.computed} computed, {report.resumed} from an earlier run{rate})")
    failed = [r for r in report.records if r["status"] != "ok"]
    if not failed:
        return line
    table = Table(box=box.SIMPLE_HEAD)
    table.add_column("image0")
    table.add_column("image1")
    table.add_column("reason", overflow="fold")
    for r in failed[:max_rows]:
        table.add_row(r["image0"], r["image1"], r["reason"] or "")
    if len(failed) > max_rows:
        table.add_row("…", "…", f"{len(failed) - max_rows} more in summary.csv")
    return Group(line, table)


__all__ = [
    "BatchPair", "BatchReport", "BatchSettings", "Intrinsics", "build_pairs", "list_images",
    "make_pairs", "parse_pairing", "read_existing", "result_stems", "run_batch",
    "superglue_matches", "write_summary", "render_summary",
]
