"""``vsmatch adapt``: the stages chained, each kept in DIR and skipped when it is complete.

DIR/adapt.json     the settings (a rerun with other settings is refused; --minutes may grow)
DIR/reconstruction ``vsmatch reconstruct`` (stage 1, :mod:`.reconstruct`)
DIR/pairs          pairs files with pseudo ground truth, train.h5 / val.h5 (stage 2, :mod:`.pairs`)
DIR/eval           before.json, after.json: ``vsmatch eval`` reports (:mod:`.report`)
DIR/train          the trainer's state, logs and best.safetensors (stage 3, :mod:`.finetune`)
DIR/weights.safetensors, DIR/report.json, DIR/report.md, DIR/timings.json
"""
from __future__ import annotations

import json
import os
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

from vsmatch.colmap import MIN_NUM_INLIERS
from vsmatch.errors import InputError, Interrupted
from vsmatch.features import DEFAULT_MAX_SIZE
from vsmatch.files import write_bytes_atomic
from vsmatch.progress import label_progress

from . import finetune, pairs, reconstruct, report

VERSION = 1
# --minutes: the fine-tuning budget, training and validation together (docs/adapt.md has the
# stage times this was derived from: a 25-photo folder in about 20 minutes on 2 cores).
MINUTES = 12.0
WORKERS = 2


@dataclass
class AdaptSettings:
    """Everything that decides what DIR holds; ``minutes`` and ``workers`` may change on a rerun."""

    photos: str
    k_file: str | None = None
    weights: str = "default"
    holdout: float = pairs.HOLDOUT
    seed: int = pairs.SEED
    max_size: int = DEFAULT_MAX_SIZE  # the inference front end the adapted weights will run behind
    replay: str = finetune.REPLAY
    min_inliers: int = MIN_NUM_INLIERS  # the mapper's view graph (reconstruct --min-inliers)
    max_train_rotation: float = pairs.MAX_TRAIN_ROTATION_DEG
    lr_warmup: int = finetune.LR_WARMUP
    minutes: float = MINUTES
    workers: int = WORKERS


_MAY_CHANGE = ("minutes", "workers")
_DEFAULTS = {f.name: f.default for f in fields(AdaptSettings)}
# Settings added later whose default is not what a folder made before them used.
_BEFORE_ADDED = {"max_train_rotation": 40.0, "lr_warmup": 0}


def _check_settings(out: Path, s: AdaptSettings) -> None:
    path = out / "adapt.json"
    new = {"version": VERSION, **asdict(s)}
    if path.is_file():
        try:
            old = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise InputError(f"cannot read {path}: {exc}") from None
        # A setting added after the folder was made reads as what the folder was made with.
        diff = [k for k in new if k not in _MAY_CHANGE
                and old.get(k, _BEFORE_ADDED.get(k, _DEFAULTS.get(k))) != new[k]]
        if diff:
            k = diff[0]
            raise InputError(f"{out} holds an adaptation made with other settings ({k} "
                             f"{old.get(k)!r}, now {new[k]!r}): use another --out, or the same "
                             "settings to resume")
    write_bytes_atomic(path, (json.dumps(new, indent=1) + "\n").encode())


def _cpu_s() -> float:
    """CPU seconds of this process and its finished children (the batch's worker processes)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


class _Stages:
    """Stage bookkeeping: wall and CPU seconds per stage in DIR/timings.json (a skipped stage
    keeps the figures of the run that made it), one line per stage on the console."""

    def __init__(self, out: Path, console) -> None:
        self.path = out / "timings.json"
        self.console = console
        doc = _read_json(self.path) or {}
        self.wall: dict[str, float] = dict(doc.get("wall_s", {}))
        self.cpu: dict[str, float] = dict(doc.get("cpu_s", {}))

    def say(self, msg: str) -> None:
        if self.console is not None:
            self.console.print(msg)

    @contextmanager
    def run(self, name: str, done: bool = False):
        if done:
            self.say(f"[dim]{name}: done before, kept[/]")
            yield
            return
        self.say(f"[bold]{name}[/]")
        t0, c0 = time.perf_counter(), _cpu_s()
        yield
        self.wall[name] = time.perf_counter() - t0
        self.cpu[name] = _cpu_s() - c0
        _write_json(self.path, {"wall_s": self.wall, "cpu_s": self.cpu})


def adapt(photos: str | Path, out: str | Path, settings: AdaptSettings | None = None, *,
          progress: bool = False, console=None) -> dict[str, Any]:
    """Run (or resume) every stage; returns the report (DIR/report.json)."""
    try:
        return _adapt(Path(photos), Path(out), settings or AdaptSettings(str(photos)), progress, console)
    except KeyboardInterrupt:
        raise Interrupted(f"interrupted; what is finished is kept in {out}: rerun the same "
                          "command to continue") from None


def _adapt(photos: Path, out: Path, s: AdaptSettings, progress: bool, console) -> dict[str, Any]:
    from vsmatch.model import load  # imports torch: `import vsmatch.adapt` (the CLI) must not

    reconstruct.check_photos(photos)  # before DIR is made: a wrong folder leaves nothing behind
    if not 0.0 < s.holdout < 1.0:
        raise InputError(f"--holdout must be a fraction between 0 and 1, got {s.holdout}")
    if not s.minutes > 0:
        raise InputError(f"--minutes must be positive, got {s.minutes}")
    if s.workers < 1:
        raise InputError(f"--workers must be >= 1, got {s.workers}")
    if s.min_inliers < 1:
        raise InputError(f"--min-inliers must be >= 1, got {s.min_inliers}")
    if s.lr_warmup < 0:
        raise InputError(f"--lr-warmup must be >= 0 steps, got {s.lr_warmup}")
    if not 0.0 < s.max_train_rotation <= 180.0:
        raise InputError(f"--max-train-rotation must be in (0, 180] degrees, got {s.max_train_rotation}")
    if s.k_file is not None and not Path(s.k_file).is_file():
        raise InputError(f"--K file not found: {s.k_file}")
    n_synth, replay_caches = finetune.parse_replay(s.replay)
    load(s.weights)  # a bad --weights fails now, not after the reconstruction
    if out.exists() and not out.is_dir():
        raise InputError(f"--out exists and is not a folder: {out}")
    out.mkdir(parents=True, exist_ok=True)
    s = AdaptSettings(**{**asdict(s), "photos": str(photos.resolve()),
                         "k_file": None if s.k_file is None else str(Path(s.k_file).resolve()),
                         "weights": s.weights if s.weights == "default" else str(Path(s.weights).resolve())})
    _check_settings(out, s)
    st = _Stages(out, console)
    rec_dir, pairs_dir, eval_dir, train_dir = (out / d for d in ("reconstruction", "pairs", "eval", "train"))
    features = rec_dir / "batch" / "features"  # the reconstruction's SIFT-2000 (same front end)

    with st.run("reconstruct", done=reconstruct.finished(rec_dir) is not None):
        summary = reconstruct.reconstruct_photos(photos, rec_dir, k_file=s.k_file, max_size=s.max_size,
                                                 min_inliers=s.min_inliers, workers=s.workers,
                                                 progress=progress, console=console)
    for name, why in summary.get("left_out", {}).items():
        st.say(f"[yellow]warning:[/] {name} left out: {why}")

    done_pairs = _read_json(pairs_dir / "done.json")
    with st.run("pairs", done=done_pairs is not None):
        if done_pairs is None:
            bar, cb = label_progress(progress, console)
            with bar:
                res = pairs.make_pairs(rec_dir / "sparse" / "0", photos, pairs_dir, holdout=s.holdout,
                                       seed=s.seed, max_size=s.max_size, feature_cache=features,
                                       max_train_rotation_deg=s.max_train_rotation, progress=cb)
            done_pairs = res.as_dict()
            _write_json(pairs_dir / "done.json", done_pairs)
    st.say(f"{len(reconstruct.registered(summary))} images registered, {len(done_pairs['held_out'])} "
           f"held out; pairs: {done_pairs['train_pairs']} training, {done_pairs['val_pairs']} validation")

    replay_files = list(replay_caches)
    if n_synth:
        rendered = all(p.is_file() for _, _, p in finetune.replay_paths(n_synth, out / "replay"))
        with st.run("replay set", done=rendered):
            bar, cb = label_progress(progress, console)
            with bar:
                replay_files += finetune.synthetic_replay(n_synth, out / "replay", s.workers, cb)

    common = dict(max_size=s.max_size, cache_dir=features, threads=s.workers, progress=progress,
                  console=console)
    val_pairs, cameras = pairs_dir / "val_pairs.txt", Path(done_pairs["cameras"])
    eval_dir.mkdir(exist_ok=True)
    with st.run("evaluate before", done=(eval_dir / "before.json").is_file()):
        before = report.evaluate(val_pairs, photos, cameras, [report.DEFAULT_METHOD, *report.classic_methods()],
                                 s.weights, eval_dir / "before.json", **common)

    trained = finetune.finished(train_dir)
    again = trained is None or trained["wall_s"] < 60.0 * s.minutes - 1e-6
    with st.run("fine-tune", done=not again):
        if again:
            (eval_dir / "after.json").unlink(missing_ok=True)  # the weights change
            trained = finetune.finetune(Path(done_pairs["train_cache"]), Path(done_pairs["val_cache"]),
                                        train_dir, weights=s.weights, minutes=s.minutes,
                                        replay=replay_files, threads=s.workers, progress=progress,
                                        console=console, seed=s.seed, lr_warmup=s.lr_warmup)
    weights = out / "weights.safetensors"
    finetune.write_weights(train_dir / "best.safetensors", weights, {
        "adapted_from": s.weights, "adapt_photos": s.photos, "best_step": str(trained["best_step"]),
        "held_out": done_pairs["held_out"]})

    with st.run("evaluate after", done=(eval_dir / "after.json").is_file()):
        after = report.evaluate(val_pairs, photos, cameras, [report.DEFAULT_METHOD], str(weights),
                                eval_dir / "after.json", **common)

    doc = {
        "version": VERSION, "photos": s.photos, "out": str(out), "weights": str(weights),
        "settings": asdict(s),
        "reconstruction": {
            "num_images": summary["num_images"], "num_registered": len(reconstruct.registered(summary)),
            "method": reconstruct.METHOD,
            "intrinsics": "--K" if s.k_file else "EXIF or estimated, refined by bundle adjustment",
            "registered": reconstruct.registered(summary), "left_out": summary.get("left_out", {}),
            "model": summary["models"][0]},
        "pairs": done_pairs,
        "training": trained,
        "evaluation": report.compare(before, after),
        "timings_s": dict(st.wall), "cpu_s": dict(st.cpu),
    }
    report.write_reports(out, doc)
    return doc


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def _write_json(path: Path, doc: dict[str, Any]) -> None:
    write_bytes_atomic(path, (json.dumps(doc, indent=1) + "\n").encode())
