"""Stage 3 of ``vsmatch adapt``: fine-tune the weights on the place's pairs, within a time budget.

``vsmatch train``'s :class:`~vsmatch.training.train.Trainer`, driven step by step: batch 4, N = 1000
(the shipped recipe), the starting weights' own side inputs, the official learning rate for
batch 4 and the essential loss on from the first step (the weights are already trained).
Validation (PoseLib on the kept matches, ``--select kept_poselib``: what the default method
does) on the held-out images' pairs, once before the first step and every ``VAL_EVERY`` steps;
the best validation step, the starting weights included, is kept. Stops when ``minutes`` of
training wall time are used (validation counts), on Ctrl-C after the current step (the state is
saved: a rerun continues), or at ``STEP_CAP``.

**Replay** (against forgetting): the training stream mixes in pairs of the shipped training
mix, so that about ``REPLAY_SHARE`` of the pairs drawn are not the place's. Its synthetic part
is rendered once per user and cached (``synth:N``: N pairs, three quarters in the ``hard``
style and one quarter ``object``, the shipped mix's 800 : 300, seed 0: the first pairs of the
shipped sets themselves); rendering on the fly costs 2-4 s (hard) and 7-21 s (object) per pair
on one core, more than a training step, docs/adapt.md. ``--replay`` also takes the user's own
training caches (``vsmatch dataset``), or ``none``.
"""
from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from vsmatch import __version__
from vsmatch.errors import InputError, Interrupted
from vsmatch.files import user_cache_dir, write_bytes_atomic
from vsmatch.training.build import build_synth
from vsmatch.training.cache import PairCache

REPLAY = "synth:32"
REPLAY_SHARE = 0.25
SYNTH_MIX = (("hard", 0.75), ("object", 0.25))
SYNTH_SEED = 0
BATCH = 4
NUM_POINTS = 1000
# Decay of the weights' moving average per step (``vsmatch train --ema``); 0: the raw weights.
EMA = 0.0
# Steps of linear learning-rate warm-up from the starting weights: their Adam moments start at
# zero, and the full rate at once moves every weight by about the rate in the first steps, as
# `vsmatch train --resume-from` warms up for the same reason (docs/adapt.md); 0: none.
LR_WARMUP = 100
VAL_EVERY = 25
SAVE_EVERY = 10
STEP_CAP = 100_000
DONE = "done.json"


# ----------------------------------------------------------------------------- replay


def parse_replay(spec: str) -> tuple[int, list[Path]]:
    """``--replay``: comma-separated ``synth:N`` (N synthetic pairs; ``synth`` alone: the
    default N), training cache files, or ``none``. Returns (synthetic pairs, cache paths)."""
    items = [s.strip() for s in str(spec).split(",") if s.strip()]
    if items == ["none"] or not items:
        return 0, []
    n_synth, caches = 0, []
    for it in items:
        if it == "synth" or it.startswith("synth:"):
            try:
                n_synth = int(it.split(":", 1)[1]) if ":" in it else int(REPLAY.split(":")[1])
            except ValueError:
                raise InputError(f"bad --replay item {it!r}: use synth:N") from None
            if n_synth < 0:
                raise InputError(f"bad --replay item {it!r}: N must be >= 0")
        elif it == "none":
            raise InputError("--replay none cannot be combined with other items")
        else:
            p = Path(it)
            if not p.is_file():
                raise InputError(f"--replay cache not found: {p}")
            caches.append(p)
    return n_synth, caches


def synth_counts(n: int) -> list[tuple[str, int]]:
    """How ``synth:n`` splits over the styles of SYNTH_MIX (hard first, rounding up)."""
    hard = math.ceil(SYNTH_MIX[0][1] * n)
    return [(s, k) for s, k in ((SYNTH_MIX[0][0], hard), (SYNTH_MIX[1][0], n - hard)) if k > 0]


def replay_paths(n: int, fallback_dir: Path) -> list[tuple[str, int, Path]]:
    """(style, pairs, cache file) of the synthetic replay set of ``n`` pairs: one cache per
    style in the user cache (``vsmatch.files.user_cache_dir("adapt")``, or ``fallback_dir``
    when that is switched off). The files depend only on the style, count and seed."""
    folder = user_cache_dir("adapt") or fallback_dir
    return [(style, k, folder / f"replay_{style}_{k}_seed{SYNTH_SEED}_v{__version__}.h5")
            for style, k in synth_counts(n)]


def synthetic_replay(n: int, fallback_dir: Path, workers: int = 1,
                     progress: Callable[[str, int, int], None] | None = None) -> list[Path]:
    """The synthetic replay set of ``n`` pairs (:func:`replay_paths`), rendered where missing."""
    out = []
    for style, k, path in replay_paths(n, fallback_dir):
        if not path.is_file():
            path.parent.mkdir(parents=True, exist_ok=True)
            cb = None if progress is None else (lambda i, m, s=style: progress(f"render {s}", i, m))
            build_synth(path, k, seed=SYNTH_SEED, workers=max(1, min(workers, k)), progress=cb, style=style)
        out.append(path)
    return out


def stream_specs(place: Path, place_pairs: int, replay: list[tuple[Path, int]],
                 share: float = REPLAY_SHARE) -> list[str]:
    """``vsmatch train --data`` items (``PATH*K``) so that about ``share`` of an epoch's pairs
    come from ``replay`` [(cache, pairs)] and the rest from the place's cache."""
    n_rep = sum(k for _, k in replay)
    if not replay or n_rep == 0:
        return [str(place)]
    # place x a + replay x b with b n_rep / (a place_pairs + b n_rep) ~ share
    want = share / (1.0 - share) * place_pairs  # replay pairs per epoch for a = 1
    if want >= n_rep:
        a, b = 1, max(1, round(want / n_rep))
    else:
        a, b = max(1, round(n_rep / want)), 1
    return [f"{place}*{a}" if a > 1 else str(place)] + [f"{p}*{b}" if b > 1 else str(p) for p, _ in replay]


def cache_pairs(path: Path) -> int:
    return len(PairCache.open(path))


# ----------------------------------------------------------------------------- training


class _TimeBar:
    """What ``Trainer.log`` updates (``update(task, completed=step, info=...)``), turned into a
    bar over the time budget."""

    def __init__(self, bar, task, trainer, budget_s: float) -> None:
        self.bar, self.task, self.trainer, self.budget_s = bar, task, trainer, budget_s
        self.best = ""

    def update(self, task, completed: int, info: str = "") -> None:  # noqa: ARG002 - Trainer's call
        self.bar.update(self.task, completed=min(self.trainer.wall_s(), self.budget_s),
                        info=f"step {completed} {info}{self.best}")


def finished(out: str | Path) -> dict[str, Any] | None:
    try:
        return json.loads((Path(out) / DONE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def finetune(train_cache: Path, val_cache: Path, out: str | Path, *, weights: str, minutes: float,
             replay: list[Path], threads: int | None = None, progress: bool = False,
             console=None, seed: int = 0, ema: float = EMA, lr_warmup: int = LR_WARMUP) -> dict[str, Any]:
    """Fine-tune ``weights`` on ``train_cache`` (+ ``replay`` caches) for ``minutes`` of wall
    time into ``out`` (Trainer files; best.safetensors is the best validation step), the lr
    ramped up linearly over the first ``lr_warmup`` steps (0: none). Resumes
    from out/state.pt. A run already finished with at least ``minutes`` is not redone.
    Raises Interrupted (after saving the state) on Ctrl-C / SIGTERM."""
    from vsmatch.training.train import TrainConfig, Trainer, stop_on_signals  # imports torch: only fine-tuning needs it

    if not minutes > 0:
        raise InputError(f"--minutes must be positive, got {minutes}")
    out = Path(out)
    done = finished(out)
    budget = 60.0 * minutes
    if done is not None and done["wall_s"] >= budget - 1e-6 and (out / "best.safetensors").is_file():
        return done
    specs = stream_specs(train_cache, cache_pairs(train_cache), [(p, cache_pairs(p)) for p in replay])
    cfg = TrainConfig(data=specs, val=[str(val_cache)], out=str(out), steps=STEP_CAP, batch=BATCH,
                      num_points=NUM_POINTS, essential_warmup=0, val_every=VAL_EVERY, val_pairs=0,
                      save_every=SAVE_EVERY, seed=seed, threads=threads, init=weights,
                      select="kept_poselib", ema=ema, lr_warmup=lr_warmup, init_warmup=lr_warmup > 0)
    trainer = Trainer(cfg, console)
    trainer.restore(resume=(out / "state.pt").is_file())
    (out / DONE).unlink(missing_ok=True)
    if trainer.step == 0 and trainer.best["step"] < 0:
        trainer.validate()  # the starting weights compete too: best.safetensors at step 0
        trainer.save()
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    bar = Progress(TextColumn("[bold]fine-tune"), BarColumn(), TimeRemainingColumn(),
                   TextColumn("{task.fields[info]}"), console=console, disable=not progress)
    trainer.t_start = time.time()
    last_val = trainer.step
    with stop_on_signals() as stop, bar:  # Ctrl-C: finish the step, save, then stop
        task = bar.add_task("train", total=budget, completed=min(trainer.wall_s(), budget), info="")
        tb = _TimeBar(bar, task, trainer, budget)
        while trainer.wall_s() < budget and trainer.step < STEP_CAP and not stop["flag"]:
            t0 = time.time()
            terms, skipped, n = trainer.train_step()
            trainer.log(terms, skipped, n, 1000 * (time.time() - t0), (tb, task))
            if trainer.step % VAL_EVERY == 0:
                trainer.validate()
                last_val = trainer.step
            tb.best = f" | best AUC@5 {trainer.best['auc5']:.3f} at step {trainer.best['step']}"
            if trainer.step % SAVE_EVERY == 0:
                trainer.save()
        if not stop["flag"] and last_val != trainer.step:
            trainer.validate()
        trainer.save()
        bar.update(task, completed=min(trainer.wall_s(), budget))
    if stop["flag"]:
        raise Interrupted(f"fine-tuning stopped at step {trainer.step} (state saved in {out}); "
                          "rerun the same command to continue")
    summary = {"steps": trainer.step, "best_step": trainer.best["step"],
               "best_val_auc5": trainer.best["auc5"], "wall_s": trainer.wall_s(),
               "minutes": minutes, "data": specs, "pairs_per_epoch": len(trainer.stream),
               "batch": BATCH, "num_points": NUM_POINTS, "lr": trainer.lr,
               "side_inputs": list(trainer.side_inputs), "skipped_steps": trainer.skipped_total,
               "ema": ema, "lr_warmup": lr_warmup}
    write_bytes_atomic(out / DONE, (json.dumps(summary, indent=1) + "\n").encode())
    return summary


def write_weights(best: Path, dest: Path, extra: dict[str, Any]) -> Path:
    """``best`` (a Trainer's best.safetensors) as float16 at ``dest`` (as the shipped file:
    :mod:`vsmatch.model.half`), its metadata kept and ``extra`` added."""
    from safetensors.torch import save

    from vsmatch.model.half import half_tensors, stored_dtype_note  # imports torch, as the line above
    from vsmatch.model.loading import read_safetensors

    tensors, meta = read_safetensors(best)
    meta = dict(meta, stored_dtype=stored_dtype_note(), source="fine-tuned by vsmatch adapt")
    for k, v in extra.items():
        meta[k] = v if isinstance(v, str) else json.dumps(v)
    write_bytes_atomic(dest, save(half_tensors(tensors, where=str(best)), metadata=meta))
    return dest


def default_threads() -> int:
    """torch threads for training: every core this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)
