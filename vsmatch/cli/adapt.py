"""``vsmatch adapt``: fine-tune the network for one place from a folder of its photos (one of
the commands that train: it may reach :mod:`vsmatch.training`, through :mod:`vsmatch.adapt`)."""
from __future__ import annotations

from pathlib import Path

import click

from vsmatch.adapt import AdaptSettings
from vsmatch.adapt import adapt as run_adapt
from vsmatch.adapt.finetune import LR_WARMUP
from vsmatch.adapt.pairs import MAX_ROTATION_DEG, MAX_TRAIN_ROTATION_DEG
from vsmatch.adapt.run import MINUTES
from vsmatch.cli.app import main
from vsmatch.cli.options import max_size_option
from vsmatch.colmap import MIN_NUM_INLIERS
from vsmatch.files import check_output_folder


@main.command("adapt")
@click.argument("photos", type=click.Path(path_type=Path))
@click.option("--out", "out_dir", required=True, type=click.Path(path_type=Path),
              help="Output folder: weights.safetensors, report.json/md and every stage's output; "
                   "rerun the same command to resume.")
@click.option("--K", "k_file", type=click.Path(path_type=Path), default=None,
              help="Intrinsics of every photo (any format `pair --K` reads). Without it: EXIF, "
                   "else estimated from the pairs and refined by bundle adjustment.")
@click.option("--weights", default="default", show_default=True,
              help="Weights to start from: 'default' or a .safetensors/.pth file.")
@click.option("--minutes", default=MINUTES, show_default=True, type=float,
              help="Fine-tuning budget in minutes (training and validation).")
@click.option("--holdout", default=0.25, show_default=True, type=float,
              help="Share of the registered photos held out for validation and the report.")
@click.option("--replay", default="synth:32", show_default=True,
              help="Pairs mixed in against forgetting (a quarter of those drawn): synth:N "
                   "(N synthetic pairs of the shipped mix, rendered once and cached), training "
                   "caches (.h5, comma-separated, may follow synth:N), or none.")
@click.option("--seed", default=0, show_default=True, type=int,
              help="Seed of the held-out draw and the training order.")
@click.option("--workers", default=2, show_default=True, type=click.IntRange(min=1),
              help="Processes for the pairs of the reconstruction, threads for training.")
@click.option("--min-inliers", default=MIN_NUM_INLIERS, show_default=True, type=int,
              help="Pairs with fewer inlier matches stay out of the reconstruction (reconstruct "
                   "--min-inliers); photos with little texture (a few hundred keypoints) may "
                   "need 30-50 (docs/adapt.md).")
@click.option("--max-train-rotation", default=MAX_TRAIN_ROTATION_DEG, show_default=True, type=float,
              help="Largest rotation (degrees) between the two photos of a training pair; "
                   f"validation pairs keep {MAX_ROTATION_DEG:g}, the rule of the project's real pairs.")
@click.option("--lr-warmup", default=LR_WARMUP, show_default=True, type=int,
              help="Steps over which the learning rate ramps up from zero (0: none).")
@max_size_option
@click.option("--quiet", "-q", is_flag=True, help="No progress bars; only errors and the result line.")
def adapt(photos: Path, out_dir: Path, k_file: Path | None, weights: str, minutes: float,
          holdout: float, replay: str, seed: int, workers: int, min_inliers: int,
          max_train_rotation: float, lr_warmup: int, max_size: int, quiet: bool) -> None:
    """Fine-tune the network for one place from a folder of its photos (no poses needed).

    Reconstructs the photos (ratio+poselib, pycolmap's mapper), turns co-visible pairs into
    training pairs with pseudo ground truth, holds out photos for validation, fine-tunes the
    weights and writes OUT/weights.safetensors with a before/after report (docs/adapt.md).
    """
    from rich.console import Console

    check_output_folder(out_dir)
    settings = AdaptSettings(photos=str(photos), k_file=None if k_file is None else str(k_file),
                             weights=weights, holdout=holdout, seed=seed, max_size=max_size,
                             replay=replay, min_inliers=min_inliers, minutes=minutes,
                             workers=workers, max_train_rotation=max_train_rotation,
                             lr_warmup=lr_warmup)
    doc = run_adapt(photos, out_dir, settings, progress=not quiet,
                console=Console(stderr=True, quiet=quiet))
    if not quiet:
        Console().print((out_dir / "report.md").read_text(encoding="utf-8"))
    v = doc["evaluation"]["verdict"]
    if v["verdict"] != "better":
        click.echo(f"warning: {v['says']}", err=True)
    click.echo(f"weights in {doc['weights']}, report in {out_dir / 'report.md'}")
