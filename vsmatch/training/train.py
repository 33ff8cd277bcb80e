"""Training loop for VSFormer: single process, or many through ``torchrun`` (DDP).

Recipe (official unless stated, reference §1.3, §4, §5.5):

* Adam, ``lr = 1e-3 * global_batch / 32`` (global batch = per-process batch x world size), no
  weight decay, no schedule, no clipping. Options beyond the official recipe: a cosine decay
  of the lr to 0 at the last step (``lr_schedule="cosine"``), another essential weight, and an
  exponential moving average of the weights (``ema``: decay per optimiser step; validation,
  ``best`` and ``last`` then use the average, which fine-tuning on a few pairs needs: there the
  weights of one step and the next can differ by several AUC@5 points).
* Loss: :class:`vsmatch.training.loss.MatchLoss` (classification 1.0 + essential 0.5); the essential
  term switches on after ``essential_warmup`` **real** optimiser steps (the official counter is
  buggy, see the loss module); default warm-up: 20 % of the planned steps.
* Optional (``augment``; none by default, as the official trainer): exact mirror / 180° flips
  of each training pair (:mod:`vsmatch.training.augment`), drawn from ``default_rng([seed, step,
  rank, 1])`` so that the batches and subsets stay those of the run without them.
* Batches: each pair subsampled without replacement to the batch's minimum N (official
  ``collate_fn``), or to ``num_points`` when that is smaller (cheap steps on a CPU).
* Validation every ``val_every`` steps on held-out caches with the network's own E (pose by
  cheirality as ``cv2.recoverPose``, voting points y_hat < 3e-5 as the official AUC path),
  error = max(rotation, translation direction), SuperGlue AUC@5/10/20 from
  :mod:`vsmatch.evaluate`; the best mean AUC@5 over the validation sources is kept.

Determinism and exact resume: the data order, the subsampling and everything random are
functions of ``(seed, step, rank)``: pair ``p = step*B*W + rank*B + j`` of the global stream is
``perm_e[p % L]`` with ``perm_e = default_rng([seed, e]).permutation(L)``, ``e = p // L``, and
the subsampling of step s on rank r draws from ``default_rng([seed, s, r])``. The state file
(``OUT/state.pt``: model, optimiser, step, best score, torch/numpy/python RNG states, config)
is written atomically; ``--resume`` continues bit for bit (2+2 steps == 4 steps).

Outputs in OUT: ``state.pt`` (resumable), ``best.safetensors`` (best validation, in the model's
safetensors format), ``last.safetensors``, ``snapshot.safetensors`` (a compact resume point:
weights and step without the Adam moments, for ``--resume-from``), ``log.csv`` (one row per
step), ``val.csv``.
"""
from __future__ import annotations

import contextlib
import copy as _copy
import csv
import dataclasses
import json
import math
import os
import random
import signal
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch
import torch.distributed as dist

from vsmatch.errors import InputError, VsmatchError
from vsmatch.model import VSFormer, VSFormerConfig, load, with_side_inputs
from vsmatch.model.loading import read_safetensors
from vsmatch.model.vsformer import POINT_SCALES
from vsmatch.runtime.torch_backend import tune_malloc
from vsmatch.training.augment import augment_pair, check_augmentations, flip_signs
from vsmatch.training.batches import VIRTUAL_POINTS, DataStream, check_virtual, collate, open_source
from vsmatch.training.cache import PairCache
from vsmatch.training.checkpoints import (SNAPSHOT_FORMAT, atomic_torch_save, load_state, parameter_digest,
                                          rng_state, save_snapshot, save_weights, set_rng_state)
from vsmatch.training.loss import LossConfig, MatchLoss
from vsmatch.training.validation import pose_from_kept, solved_pose_error, validate, validation_errors

#: The loop, and what it re-exports from its parts (batches, checkpoints, validation).
__all__ = ["TrainConfig", "Trainer", "stop_on_signals", "VIRTUAL_POINTS", "open_source", "DataStream", "collate", "train", "validate",
           "save_weights", "save_snapshot", "validation_errors", "pose_from_kept", "solved_pose_error",
           "load_state", "parameter_digest", "scheduled_lr"]

# What picks best.safetensors: the network's own E ("e_hat", the official criterion) or PoseLib
# on the matches the network keeps ("kept_poselib", what the default method vsformer+poselib
# does; 1 px, the default threshold).
VAL_SELECT = ("e_hat", "kept_poselib")
LR_SCHEDULES = ("constant", "cosine")
LOG_FIELDS = ["step", "epoch", "wall_s", "ms_step", "lr", "n_points", "total", "cls",
              "cls0", "cls1", "cls2", "cls3", "cls4", "ess", "ess_on", "skipped"]


@dataclass
class TrainConfig:
    """Everything that defines a run (saved in the state file and the weights metadata).

    data: training sources, each a cache (.h5 from ``vsmatch dataset``) or an official dump,
    optionally suffixed ``*K`` to repeat it K times per epoch; val: validation caches.
    """

    data: list[str]
    out: str
    val: list[str] = field(default_factory=list)
    steps: int = 1000
    batch: int = 4
    num_points: int | None = None
    lr: float | None = None  # None: the official rule 1e-3 * global_batch / 32
    essential_warmup: int | None = None  # None: 20 % of steps
    val_every: int = 250
    val_pairs: int = 40  # per validation source (evenly spaced), 0 = all
    save_every: int = 50
    seed: int = 0
    device: str = "cpu"
    max_minutes: float | None = None
    threads: int | None = None
    log_every: int = 10
    variant: str = "default"
    image_root: str | None = None  # for official dumps' relative image paths
    side_inputs: list[str] | None = None  # vsmatch.side names; None: those of init, else none
    init: str | None = None  # weights to start from (side-input columns added as zeros)
    select: str = "e_hat"  # validation figure that picks best.safetensors (VAL_SELECT)
    lr_warmup: int = 100  # steps of linear lr warm-up after a --resume-from snapshot
    init_warmup: bool = False  # the same warm-up from ``init``'s weights (fresh Adam moments on trained weights)
    lr_schedule: str = "constant"  # LR_SCHEDULES: constant (official) or cosine decay to 0 at `steps`
    essential_weight: float = 0.5  # weight of the essential term (official 0.5)
    label_px: float | None = None  # None: the official label d < 1e-4; else d < (label_px / f)^2
    virtual_points: str = "official"  # VIRTUAL_POINTS: the essential loss's grid, official +-1 or over the matches
    augment: list[str] = field(default_factory=list)  # vsmatch.training.augment names (default none: official)
    point_scale: str = "focal"  # VSFormerConfig.point_scale of a new network: focal (official) or extent
    ema: float = 0.0  # decay of the weights' moving average per optimiser step; 0: none (official)

    def resolved_lr(self, world: int) -> float:
        return self.lr if self.lr is not None else 1e-3 * self.batch * world / 32

    def resolved_warmup(self) -> int:
        if self.essential_warmup is not None:
            return int(self.essential_warmup)
        return int(round(0.2 * self.steps))


def scheduled_lr(base: float, step: int, steps: int, schedule: str) -> float:
    """The learning rate of optimiser step ``step`` of ``steps``: ``constant`` (the official
    trainer) or ``cosine``, half a cosine from ``base`` at step 0 to 0 at ``steps``. A pure
    function of the step, so a resumed run follows the same curve."""
    if schedule == "constant":
        return base
    if schedule == "cosine":
        frac = min(max(step / max(steps, 1), 0.0), 1.0)
        return base * 0.5 * (1.0 + math.cos(math.pi * frac))
    raise InputError(f"unknown learning-rate schedule {schedule!r} (choose from {', '.join(LR_SCHEDULES)})")


# ----------------------------------------------------------------------------- the loop


@contextlib.contextmanager
def stop_on_signals() -> Iterator[dict[str, bool]]:
    """Inside, SIGINT and SIGTERM set ``stop["flag"]`` instead of raising, so a training loop
    can finish its step and save before it stops; the previous handlers come back after.
    Outside the main thread (a test runner's thread) signals cannot be caught: nothing set."""
    stop = {"flag": False}

    def _on_signal(signum, frame):  # noqa: ARG001
        stop["flag"] = True

    old = {}
    for sig in (signal.SIGTERM, signal.SIGINT):
        try:
            old[sig] = signal.signal(sig, _on_signal)
        except ValueError:
            pass
    try:
        yield stop
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)


def _dist_info() -> tuple[int, int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    return rank, world, local


def _append_csv(path: Path, fields: list[str], row: dict[str, Any]) -> None:
    new = not path.exists()
    with path.open("a", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=fields, extrasaction="ignore")
        if new:
            w.writeheader()
        w.writerow(row)


def _truncate_csv(path: Path, max_step: int) -> None:
    """Drop log rows past ``max_step`` (steps done after the last saved state, before a crash)."""
    if not path.exists():
        return
    with path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
        fields = rows[0].keys() if rows else None
    if fields is None:
        return
    keep = [r for r in rows if int(float(r["step"])) <= max_step]
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(fields))
        w.writeheader()
        w.writerows(keep)
    os.replace(tmp, path)


VAL_FIELDS = ["step", "source", "auc5", "auc10", "auc20", "kp_auc5", "kp_auc10", "kp_auc20",
              "pairs", "median_err"]


def _setup_device(cfg: TrainConfig, local: int, distributed: bool) -> str:
    """The run's device (one CUDA device per local rank under torchrun), threads, allocator,
    and the process group."""
    device = cfg.device
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise VsmatchError("--device cuda given but CUDA is not available")
        device = f"cuda:{local}" if distributed and device == "cuda" else device
        if torch.device(device).index is not None:  # "cuda" alone: the current device
            torch.cuda.set_device(torch.device(device))
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    if not device.startswith("cuda"):
        tune_malloc()  # the step's large temporaries are re-faulted from fresh mmaps otherwise
    if distributed and not dist.is_initialized():
        dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    return device


def _build_network(cfg: TrainConfig, device: str) -> torch.nn.Module:
    """VSFormer of the run's variant, side inputs and point scale: seeded random init (identical on every
    rank), or ``cfg.init``'s weights (side-input columns they lack start at zero; with
    ``cfg.side_inputs`` None the run takes theirs, so fine-tuning needs no flag to match them)."""
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    random.seed(cfg.seed)
    start = load(cfg.init) if cfg.init else None  # built on the meta device: draws no random numbers
    if cfg.side_inputs is not None:
        names = tuple(cfg.side_inputs)
    else:
        names = start.config.side_inputs if start is not None else ()
    vcfg = VSFormerConfig(variant=cfg.variant, side_inputs=names, point_scale=cfg.point_scale)
    net = VSFormer(vcfg).to(device)
    if start is not None:
        start = with_side_inputs(start, vcfg.side_inputs)
        # Another point_scale has the same parameters: fine-tuning moves them to the new frame.
        if dataclasses.replace(start.config, point_scale=vcfg.point_scale) != vcfg:
            raise InputError(f"--init {cfg.init}: its config {start.config} does not match the run's {vcfg}")
        net.load_state_dict(start.state_dict())
    return net.train()


class Trainer:
    """One training run in named steps: ``restore`` → (``train_step`` → ``log`` → ``validate``
    → ``save``)* → ``summary``. Under ``torchrun`` (WORLD_SIZE > 1) every process runs it; the
    process group uses NCCL on CUDA and gloo on the CPU, the model is wrapped in
    DistributedDataParallel (find_unused_parameters=True, as the official script) and only
    rank 0 writes files.
    """

    def __init__(self, cfg: TrainConfig, console: Any = None) -> None:
        if cfg.select not in VAL_SELECT:
            raise InputError(f"unknown --select {cfg.select!r} (choose from {', '.join(VAL_SELECT)})")
        self.cfg, self.console = cfg, console
        self.rank, self.world, local = _dist_info()
        self.distributed = self.world > 1
        self.is_main = self.rank == 0
        self.device = _setup_device(cfg, local, self.distributed)
        self.out = Path(cfg.out)
        if self.is_main:
            self.out.mkdir(parents=True, exist_ok=True)
        self.stream = DataStream(cfg.data, cfg.seed, cfg.image_root)
        self.val_caches = [PairCache.open(v) for v in cfg.val]
        for c in self.stream.data.caches:
            if len(c) == 0:
                raise InputError(f"training source {c.path} is empty")
        if cfg.point_scale not in POINT_SCALES:  # before building anything
            raise InputError(f"unknown point scale {cfg.point_scale!r} (choose from {', '.join(POINT_SCALES)})")
        self.net = _build_network(cfg, self.device)
        if not 0.0 <= cfg.ema < 1.0:
            raise InputError(f"--ema must be in [0, 1), got {cfg.ema}")
        # The averaged weights (what is validated and written when ema > 0); the start
        # weights are its first value.
        self.ema_net = _frozen_copy(self.net) if cfg.ema > 0 else None
        self.side_inputs = self.net.config.side_inputs
        self.lr = cfg.resolved_lr(self.world)
        scheduled_lr(self.lr, 0, cfg.steps, cfg.lr_schedule)  # an unknown schedule fails here, not mid-run
        check_virtual(cfg.virtual_points)  # fails here, not at the first step
        self.augment = check_augmentations(cfg.augment)
        self.opt = torch.optim.Adam(self.net.parameters(), lr=self.lr, weight_decay=0.0)
        self.warmup = cfg.resolved_warmup()
        self.loss_fn = MatchLoss(LossConfig(essential_warmup=self.warmup,
                                            loss_essential=cfg.essential_weight))
        self.step = 0
        self.best = {"auc5": -1.0, "step": -1}
        self.wall_before = 0.0
        self.lr_warm_from: int | None = None  # set by a snapshot resume
        self.skipped_total = 0
        self.t_start = time.time()
        self.model: torch.nn.Module = self.net
        if self.distributed:
            from torch.nn.parallel import DistributedDataParallel as DDP

            self.model = DDP(self.net, device_ids=[local] if self.device.startswith("cuda") else None,
                             find_unused_parameters=True)

    # ------------------------------------------------------------------ state

    @property
    def state_path(self) -> Path:
        return self.out / "state.pt"

    def restore(self, resume: bool, resume_from: str | None = None) -> None:
        """Continue exactly from OUT/state.pt (``resume``), else from a compact snapshot
        (``resume_from``: weights + step, fresh Adam, lr warm-up), else start afresh."""
        if resume and self.state_path.exists():
            st = load_state(self.state_path)
            self.net.load_state_dict(st["model"])
            self.opt.load_state_dict(st["optimizer"])
            if self.ema_net is not None:
                self.ema_net.load_state_dict(st.get("ema", st["model"]))
            self.step = int(st["step"])
            self.best = {"auc5": float(st["best_auc5"]), "step": int(st["best_step"])}
            self.wall_before = float(st.get("wall_s", 0.0))
            warm = st.get("lr_warm_from")
            self.lr_warm_from = None if warm is None or int(warm) < 0 else int(warm)
            set_rng_state(st["rng"])
        elif resume_from:
            tensors, meta = read_safetensors(Path(resume_from))
            if meta.get("format") != SNAPSHOT_FORMAT:
                raise InputError(f"--resume-from {resume_from}: not a training snapshot (vsmatch train writes OUT/snapshot.safetensors)")
            self.net.load_state_dict({k: v.to(self.device) for k, v in tensors.items()})
            if self.ema_net is not None:
                self.ema_net.load_state_dict(self.net.state_dict())
            self.step = int(meta["step"])
            self.best = {"auc5": float(meta["best_auc5"]), "step": int(meta["best_step"])}
            self.wall_before = float(meta.get("wall_s", 0.0))
            self.lr_warm_from = self.step
        elif resume:
            self._say(f"no state in {self.out}; starting from scratch")
        if self.step == 0 and self.lr_warm_from is None and self.cfg.init and self.cfg.init_warmup:
            self.lr_warm_from = 0
        if self.is_main:
            if resume or resume_from:
                _truncate_csv(self.out / "log.csv", self.step)
                _truncate_csv(self.out / "val.csv", self.step)
            else:
                for f in ("log.csv", "val.csv"):
                    (self.out / f).unlink(missing_ok=True)

    def wall_s(self) -> float:
        return self.wall_before + time.time() - self.t_start

    @property
    def product(self) -> torch.nn.Module:
        """The weights validated and written: the moving average when ``ema`` > 0, else the
        network itself."""
        return self.net if self.ema_net is None else self.ema_net

    def save(self) -> None:
        """state.pt (exact resume), last.safetensors and snapshot.safetensors (rank 0)."""
        if not self.is_main:
            return
        atomic_torch_save({
            "step": self.step,
            "model": self.net.state_dict(),
            "optimizer": self.opt.state_dict(),
            "best_auc5": float(self.best["auc5"]),
            "best_step": int(self.best["step"]),
            "wall_s": self.wall_s(),
            "lr_warm_from": -1 if self.lr_warm_from is None else self.lr_warm_from,
            "rng": rng_state(),
            "config": json.dumps(asdict(self.cfg)),
            **({} if self.ema_net is None else {"ema": self.ema_net.state_dict()}),
        }, self.state_path)
        save_weights(self.product, self.out / "last.safetensors", {"step": str(self.step), "train_config": asdict(self.cfg)})
        save_snapshot(self.net, self.out / "snapshot.safetensors", self.step, self.best, self.wall_s(), self.cfg)

    # ------------------------------------------------------------------ one step

    def current_lr(self) -> float:
        """The scheduled lr (:func:`scheduled_lr`), ramped linearly over ``lr_warmup`` steps
        after a snapshot resume, or from ``init`` with ``init_warmup`` (the Adam moments start
        from zero there)."""
        lr = scheduled_lr(self.lr, self.step, self.cfg.steps, self.cfg.lr_schedule)
        if self.lr_warm_from is None or self.cfg.lr_warmup <= 0:
            return lr
        return lr * min(1.0, (self.step - self.lr_warm_from + 1) / self.cfg.lr_warmup)

    def train_step(self) -> tuple[dict[str, float], int, int]:
        """One optimiser step on the deterministic batch of ``self.step``.
        Returns (loss terms, skipped 0/1, N)."""
        cfg = self.cfg
        idx = self.stream.batch_indices(self.step, cfg.batch, self.rank, self.world)
        items = [self.stream.data[i] for i in idx]
        if self.augment:
            # Its own stream ([..., 1]): the batches and subsets stay those of the same run
            # without augmentation, so the two compare pair for pair.
            flips = np.random.default_rng([cfg.seed, self.step, self.rank, 1])
            items = [augment_pair(it, flip_signs(self.augment, flips)) for it in items]
        b = collate(items, cfg.num_points, np.random.default_rng([cfg.seed, self.step, self.rank]),
                    self.side_inputs, cfg.label_px, cfg.virtual_points)
        b = {k: v.to(self.device) for k, v in b.items()}
        res = self.model(b["x"], b["img0"], b["img1"])
        loss, terms = self.loss_fn(res, b["y"], b["virt"], self.step, b.get("th"))
        ok = torch.tensor([1.0 if math.isfinite(terms["total"]) else 0.0], device=self.device)
        if self.distributed:
            dist.all_reduce(ok, op=dist.ReduceOp.MIN)
        skipped = 1
        self.opt.zero_grad(set_to_none=True)
        if ok.item() > 0:
            loss.backward()
            # A degenerate eigen-solve can give non-finite gradients; skip such a step on
            # every rank (gradients are already all-reduced, so all ranks agree).
            if all(torch.isfinite(p.grad).all() for p in self.net.parameters() if p.grad is not None):
                lr = self.current_lr()
                for g in self.opt.param_groups:
                    g["lr"] = lr
                self.opt.step()
                if self.ema_net is not None:
                    _ema_update(self.ema_net, self.net, self.cfg.ema)
                skipped = 0
        self.skipped_total += skipped
        self.step += 1
        return terms, skipped, int(b["x"].shape[2])

    def log(self, terms: dict[str, float], skipped: int, n_points: int, ms: float, progress=None) -> None:
        if not self.is_main:
            return
        row = {"step": self.step, "epoch": f"{self.stream.epoch_of(self.step, self.cfg.batch, self.world):.4f}",
               "wall_s": f"{self.wall_s():.1f}", "ms_step": f"{ms:.0f}",
               "lr": self.opt.param_groups[0]["lr"], "n_points": n_points, "skipped": skipped,
               **{k: f"{v:.6g}" for k, v in terms.items()}}
        _append_csv(self.out / "log.csv", LOG_FIELDS, row)
        info = f"loss {terms['total']:.3f} cls {terms['cls']:.3f} ess {terms['ess']:.4f}" \
               f"{'' if terms['ess_on'] else ' (off)'} {ms:.0f} ms/step"
        if progress is not None:
            progress[0].update(progress[1], completed=self.step, info=info)
        elif self.step % self.cfg.log_every == 0 or self.step == 1:
            self._say(f"step {self.step}/{self.cfg.steps} {info}")

    def validate(self) -> None:
        """Score the held-out caches; keep best.safetensors by the ``select`` figure."""
        if not self.val_caches:
            return
        if self.is_main:
            res = validate(self.product, self.val_caches, self.cfg.val_pairs, self.device)
            mean = res["mean"]["auc5" if self.cfg.select == "e_hat" else "kp_auc5"]
            for name, r in res.items():
                _append_csv(self.out / "val.csv", VAL_FIELDS, {"step": self.step, "source": name, **r})
            msg = " ".join(f"{k}={v['auc5']:.3f}/{v['kp_auc5']:.3f}" for k, v in res.items())
            improved = mean > self.best["auc5"]
            if improved:
                self.best = {"auc5": mean, "step": self.step}
                save_weights(self.product, self.out / "best.safetensors", {
                    "step": str(self.step), "val_auc5_mean": f"{mean:.4f}", "select": self.cfg.select,
                    "val": {k: {kk: round(vv, 4) for kk, vv in v.items()} for k, v in res.items()},
                    "train_config": asdict(self.cfg)})
            self._say(f"[val] step {self.step}: AUC@5 network E / kept+PoseLib {msg}" + ("  (best)" if improved else ""))
        if self.distributed:
            dist.barrier()

    # ------------------------------------------------------------------ the loop

    def _say(self, msg: str) -> None:
        if not self.is_main:
            return
        if self.console is not None:
            self.console.print(msg)
        else:
            print(msg, flush=True)

    def _halt(self, stop: dict[str, bool], deadline: float | None) -> tuple[bool, bool]:
        """(halt now, because of the time limit), agreed by every rank."""
        timeout = deadline is not None and time.time() > deadline
        if not self.distributed:
            return stop["flag"] or timeout, timeout
        flag = torch.tensor([1.0 if (stop["flag"] or timeout) else 0.0], device=self.device)
        dist.all_reduce(flag, op=dist.ReduceOp.MAX)
        return flag.item() > 0, timeout

    def run(self) -> dict[str, Any]:
        """Train to ``cfg.steps`` (or a signal / ``max_minutes``: state saved either way)."""
        with stop_on_signals() as stop:
            return self._run(stop)

    def _run(self, stop: dict[str, bool]) -> dict[str, Any]:
        cfg = self.cfg
        self.t_start = time.time()
        deadline = self.t_start + 60 * cfg.max_minutes if cfg.max_minutes else None
        progress = None
        if self.is_main and self.console is not None and self.console.is_terminal:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

            bar = Progress(TextColumn("[bold]train"), BarColumn(), MofNCompleteColumn(),
                           TimeRemainingColumn(), TextColumn("{task.fields[info]}"), console=self.console)
            bar.start()
            progress = (bar, bar.add_task("train", total=cfg.steps, completed=self.step, info=""))
        self._say(f"training {cfg.variant} VSFormer{' with side inputs ' + ','.join(self.side_inputs) if self.side_inputs else ''}: "
                  f"{len(self.stream)} pairs/epoch, batch {cfg.batch} x {self.world}, lr {self.lr:.3g}, "
                  f"essential loss from step {self.warmup}, steps {self.step} -> {cfg.steps}")
        try:
            while self.step < cfg.steps:
                t0 = time.time()
                terms, skipped, n = self.train_step()
                self.log(terms, skipped, n, 1000 * (time.time() - t0), progress)
                if self.step % cfg.val_every == 0 or self.step == cfg.steps:
                    self.validate()
                halt, timeout = self._halt(stop, deadline)
                if self.step % cfg.save_every == 0 or self.step == cfg.steps or halt:
                    self.save()
                if halt:
                    self._say(f"stopping at step {self.step} ({'time limit' if timeout else 'signal'}); state saved")
                    break
        finally:
            if progress is not None:
                progress[0].stop()
        return self.summary()

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "step": self.step, "best_auc5": self.best["auc5"], "best_step": self.best["step"],
            "wall_s": self.wall_s(), "skipped": self.skipped_total,
            "lr": self.lr, "essential_warmup": self.warmup, "world_size": self.world}
        if self.distributed:
            # Proof that DDP kept the replicas identical: every rank hashes its parameters.
            digests: list[Any] = [None] * self.world
            dist.all_gather_object(digests, parameter_digest(self.net))
            out["rank_digests"] = digests
            out["ranks_in_sync"] = len(set(digests)) == 1
            if self.is_main:
                (self.out / "ddp_ranks.json").write_text(json.dumps(
                    {"step": self.step, "world_size": self.world, "digests": digests,
                     "in_sync": out["ranks_in_sync"]}, indent=1))
                self._say(f"DDP: {self.world} ranks, parameters {'identical' if out['ranks_in_sync'] else 'DIFFER'}")
            dist.barrier()
        return out


def _frozen_copy(net: torch.nn.Module) -> torch.nn.Module:
    copy = _copy.deepcopy(net)
    for p in copy.parameters():
        p.requires_grad_(False)
    return copy


@torch.no_grad()
def _ema_update(avg: torch.nn.Module, net: torch.nn.Module, decay: float) -> None:
    """avg <- decay avg + (1 - decay) net, parameters and floating buffers (BatchNorm's running
    statistics); integer buffers (BatchNorm's step counter) are copied."""
    for a, p in zip(avg.parameters(), net.parameters()):
        a.lerp_(p, 1.0 - decay)
    for a, b in zip(avg.buffers(), net.buffers()):
        if a.is_floating_point():
            a.lerp_(b, 1.0 - decay)
        else:
            a.copy_(b)


def train(cfg: TrainConfig, resume: bool = False, console: Any = None,
          resume_from: str | None = None) -> dict[str, Any]:
    """Run (or resume) training; returns a summary dict (steps, best, timings).
    See :class:`Trainer`; ``resume_from`` is a compact snapshot (:func:`save_snapshot`)."""
    trainer = Trainer(cfg, console)
    trainer.restore(resume, resume_from)
    return trainer.run()


