"""The commands that train: ``vsmatch train`` and ``vsmatch dataset`` (build, synth,
build-shared): the only part of the CLI that reaches :mod:`vsmatch.training`."""
from __future__ import annotations

import json
from pathlib import Path

import click

from vsmatch.cli.app import main
from vsmatch.cli.options import max_size_option, progress_printer, split_names
from vsmatch.files import check_output_file, check_output_folder
from vsmatch.training.build import TRAINING_MAX_SIZE, build_real, build_synth
from vsmatch.training.split import SHARED_SPLIT


@main.group("dataset")
def dataset() -> None:
    """Build training caches (real pairs with ground truth, synthetic scenes)."""




@dataset.command("build")
@click.argument("pairs_file", type=click.Path(path_type=Path))
@click.option("--root", required=True, type=click.Path(path_type=Path),
              help="Folder the image names in PAIRS_FILE are relative to.")
@click.option("--out", "out_file", required=True, type=click.Path(path_type=Path),
              help="Cache file to write (.h5).")
@click.option("--cameras", type=click.Path(path_type=Path), default=None,
              help="cameras.txt whose '#' header notes the distortion (default: ROOT/cameras.txt).")
@click.option("--include", default=None, help="Keep pairs whose BOTH names match this regex.")
@click.option("--exclude", default=None, help="Drop pairs where EITHER name matches this regex.")
@click.option("--cache-dir", type=click.Path(path_type=Path), default=None,
              help="Keep SIFT features on disk between runs (.npz per image).")
@max_size_option(default=TRAINING_MAX_SIZE)
def dataset_build(pairs_file: Path, root: Path, out_file: Path, cameras: Path | None,
                  include: str | None, exclude: str | None, cache_dir: Path | None,
                  max_size: int) -> None:
    """Turn a SuperGlue-format pairs file with ground truth into a training cache."""
    check_output_file(out_file, make_parents=True)  # before the features are computed, not after
    path, n, skipped = build_real(pairs_file, root, out_file, cameras, include, exclude,
                                  cache_dir, progress=progress_printer(str(out_file)),
                                  max_size=max_size)
    for s in skipped:
        click.echo(f"skipped {s}", err=True)
    click.echo(f"wrote {path}: {n} pairs ({len(skipped)} skipped)")


@dataset.command("synth")
@click.option("--out", "out_file", required=True, type=click.Path(path_type=Path))
@click.option("--pairs", "num_pairs", default=1000, show_default=True, type=int)
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--workers", default=1, show_default=True, type=int,
              help="Processes; the result does not depend on it.")
@click.option("--style", type=click.Choice(["default", "hard", "object"]), default="default", show_default=True,
              help="hard: one-plane scenes, indoor rooms with weak/repeated texture, strong roll, "
                   "wide baselines; object: boxes on a turntable before a dark backdrop; a quarter "
                   "of both at 1280x960.")
def dataset_synth(out_file: Path, num_pairs: int, seed: int, workers: int, style: str) -> None:
    """Render synthetic multi-plane pairs (exact ground truth) into a training cache."""
    check_output_file(out_file, make_parents=True)  # before the pairs are rendered, not after
    path, n = build_synth(out_file, num_pairs, seed, workers, progress=progress_printer(str(out_file)),
                          style=style)
    click.echo(f"wrote {path}: {n} pairs")


@dataset.command("build-shared")
@click.option("--data-root", default="../shared/data", show_default=True, type=click.Path(path_type=Path))
@click.option("--out-dir", default="cache", show_default=True, type=click.Path(path_type=Path))
@click.option("--cache-dir", type=click.Path(path_type=Path), default=None)
@max_size_option(default=TRAINING_MAX_SIZE)
def dataset_build_shared(data_root: Path, out_dir: Path, cache_dir: Path | None, max_size: int) -> None:
    """Build the documented train/val split of ../shared/data (vsmatch/training/split.py)."""
    check_output_folder(out_dir)
    for r in SHARED_SPLIT:
        src = data_root / r.source
        path, n, skipped = build_real(src / "pairs_gt.txt", src, out_dir / r.cache_name,
                                      include=r.include, exclude=r.exclude, feature_cache=cache_dir,
                                      max_size=max_size)
        click.echo(f"wrote {path}: {n} pairs ({r.side}; {len(skipped)} skipped)")




@main.command("train")
@click.option("--data", required=True,
              help="Comma-separated training caches or official dumps; PATH*K repeats one K times.")
@click.option("--val", default="", help="Comma-separated validation caches (AUC@5 picks the best).")
@click.option("--out", "out_dir", required=True, type=click.Path(path_type=Path))
@click.option("--resume", is_flag=True, help="Continue from OUT/state.pt (exactly).")
@click.option("--resume-from", default=None, type=click.Path(path_type=Path),
              help="When OUT has no state.pt: continue from a compact snapshot (OUT/snapshot.safetensors "
                   "of a run: weights + step), with fresh Adam moments and --lr-warmup steps of warm-up.")
@click.option("--lr-warmup", default=100, show_default=True, type=int,
              help="Linear learning-rate warm-up after --resume-from.")
@click.option("--steps", default=1000, show_default=True, type=int, help="Total optimiser steps.")
@click.option("--batch", default=4, show_default=True, type=int, help="Pairs per step per process.")
@click.option("--num-points", default=None, type=int, help="Subsample each pair to at most N.")
@click.option("--lr", default=None, type=float, help="Default: 1e-3 * global batch / 32 (official).")
@click.option("--essential-warmup", default=None, type=int,
              help="Real steps before the essential loss is on (default: 20% of --steps).")
@click.option("--essential-weight", default=0.5, show_default=True, type=float,
              help="Weight of the essential loss (official 0.5).")
@click.option("--label-px", default=None, type=click.FloatRange(min=0, min_open=True),
              help="Label a match correct when its symmetric epipolar distance is under this many "
                   "pixels at the pair's focal length (default: the official 1e-4 in normalised "
                   "units, 7-33 px on the shipped sources).")
@click.option("--virtual-points", type=click.Choice(["official", "matches"]), default="official",
              show_default=True,
              help="The essential loss's 20x20 grid: official (over [-1,1) in normalised units) or "
                   "matches (over the box of each pair's correspondences).")
@click.option("--point-scale", type=click.Choice(["focal", "extent"]), default="focal", show_default=True,
              help="The frame the network sees the coordinates in: focal (official: normalised with "
                   "K) or extent (each pair scaled to span [-1, 1], whatever the lens).")
@click.option("--augment", default="", show_default=True,
              help="Comma-separated exact flips of each training pair, each drawn with probability "
                   "1/2: mirror (both views left-right), rot180 (each view turned 180 degrees); "
                   "default none (official).")
@click.option("--lr-schedule", type=click.Choice(["constant", "cosine"]), default="constant",
              show_default=True,
              help="constant (official) or cosine: half a cosine from --lr at step 0 to 0 at --steps.")
@click.option("--ema", default=0.0, show_default=True, type=float,
              help="Decay per step of a moving average of the weights; validation, best and last "
                   "then use the average. 0: none (official).")
@click.option("--val-every", default=250, show_default=True, type=int)
@click.option("--val-pairs", default=40, show_default=True, type=int, help="Per source; 0 = all.")
@click.option("--save-every", default=50, show_default=True, type=int)
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--device", default="cpu", show_default=True, help="cpu, cuda or cuda:K.")
@click.option("--max-minutes", default=None, type=float, help="Save and stop after M minutes.")
@click.option("--threads", default=None, type=int, help="torch CPU threads.")
@click.option("--variant", type=click.Choice(["default", "light"]), default="default", show_default=True)
@click.option("--image-root", default=None, help="Root of official dumps' relative image paths.")
@click.option("--side-inputs", default=None,
              help="Comma-separated side inputs of the first embedding: ratio, mutual; '' for none "
                   "(the official network). Default: those of --init's weights, else none.")
@click.option("--init", "init_weights", default=None,
              help="Start from these weights (default, a .safetensors or official .pth); side-input "
                   "columns they lack start at zero.")
@click.option("--select", type=click.Choice(["e_hat", "kept_poselib"]), default="e_hat", show_default=True,
              help="Validation figure that picks best.safetensors: the network's E, or PoseLib on "
                   "the kept matches (the default method).")
def train(data: str, val: str, out_dir: Path, resume: bool, steps: int, batch: int,
              num_points: int | None, lr: float | None, essential_warmup: int | None,
              val_every: int, val_pairs: int, save_every: int, seed: int, device: str,
              max_minutes: float | None, threads: int | None, variant: str,
              image_root: str | None, side_inputs: str | None, init_weights: str | None,
              select: str, resume_from: Path | None, lr_warmup: int, essential_weight: float,
              lr_schedule: str, label_px: float | None, virtual_points: str, augment: str,
              point_scale: str, ema: float) -> None:
    """Train VSFormer (single process, or under torchrun for DDP)."""
    from rich.console import Console

    check_output_folder(out_dir)

    from vsmatch.training.train import TrainConfig  # imports torch: only this command needs it
    from vsmatch.training.train import train as run_training

    cfg = TrainConfig(
        data=[d for d in data.split(",") if d], val=[v for v in val.split(",") if v],
        out=str(out_dir), steps=steps, batch=batch, num_points=num_points, lr=lr,
        essential_warmup=essential_warmup, val_every=val_every, val_pairs=val_pairs,
        save_every=save_every, seed=seed, device=device, max_minutes=max_minutes,
        threads=threads, variant=variant, image_root=image_root,
        side_inputs=None if side_inputs is None else split_names(side_inputs),
        init=init_weights,
        select=select, lr_warmup=lr_warmup, essential_weight=essential_weight,
        lr_schedule=lr_schedule, label_px=label_px, virtual_points=virtual_points,
        augment=split_names(augment), point_scale=point_scale, ema=ema,
    )
    summary = run_training(cfg, resume=resume, console=Console(stderr=True),
                    resume_from=None if resume_from is None else str(resume_from))
    click.echo(json.dumps(summary))
