"""``vsmatch eval``: every method on pairs with ground truth (the function shadows the
builtin ``eval``, which this module does not use: commands are named for their command)."""
from __future__ import annotations

from pathlib import Path

import click

from vsmatch import evaluate as ev
from vsmatch.calibration import require_matplotlib
from vsmatch.cli.app import main
from vsmatch.cli.options import check_network_files, max_size_option, network_options, precision_option
from vsmatch.files import check_output_file


@main.command("eval")
@click.argument("pairs_file", type=click.Path(path_type=Path))
@click.option("--root", required=True, type=click.Path(path_type=Path),
              help="Folder the image names in PAIRS_FILE are relative to.")
@click.option("--methods", default="ransac,magsac,poselib,ratio+magsac,vsformer+poselib", show_default=True,
              # = ",".join(evaluate.DEFAULT_METHODS), spelled out to keep the CLI import light
              help="Comma-separated methods, all run on the same NN matches "
                   "(also vsformer, vsformer+ransac, vsformer+poselib, ...).")
@network_options
@click.option("--threshold", default=1.0, show_default=True, type=float,
              help="Robust estimators' inlier threshold in pixels.")
@click.option("--cameras", type=click.Path(path_type=Path), default=None,
              help="cameras.txt whose '#' header notes the distortion (default: ROOT/cameras.txt).")
@click.option("--intrinsics", type=click.Choice(["gt", "exif", "estimated"]), default="gt",
              show_default=True,
              help="K the estimators get: the pairs file's (gt); EXIF, else estimated from the "
                   "pair (exif, as 'pair' without --K); always estimated from the pair "
                   "(estimated). The GT K still labels inliers and measures the focal error.")
@click.option("--pair-filter", default=None, help="Keep pairs whose 'name0 name1' matches this regex.")
@click.option("--every", default=1, show_default=True, type=int, help="Take every K-th pair.")
@click.option("--max-pairs", default=None, type=int, help="Stop after N pairs (after --every).")
@click.option("--workers", default=1, show_default=True, type=int,
              help="Processes (each loads the model once); results equal --workers 1.")
@click.option("--threads", default=1, show_default=True, type=int,
              help="torch threads per process for the network (its E changes in the last "
                   "digits with this, never with --workers).")
@click.option("--cache-dir", type=click.Path(path_type=Path), default=None,
              help="Keep SIFT features on disk between runs (.npz per image).")
@click.option("--json", "json_out", type=click.Path(path_type=Path), default=None,
              help="Write the report (summaries and per-pair errors) as JSON.")
@click.option("--plot", "plot_out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write the confidence's reliability diagram (PNG; needs matplotlib).")
@max_size_option
@precision_option
@click.option("--quiet", "-q", is_flag=True, help="No progress bar and no table.")
def eval(pairs_file: Path, root: Path, methods: str, weights: str, backend: str,
             onnx_file: Path | None, device: str, threshold: float, cameras: Path | None,
             pair_filter: str | None, every: int, max_pairs: int | None, workers: int,
             threads: int, cache_dir: Path | None, json_out: Path | None, max_size: int,
             quiet: bool, intrinsics: str = "gt", precision: str = "auto",
             plot_out: Path | None = None) -> None:
    """Evaluate methods on a pairs file with ground truth (AUC, mAP, errors, P/R/F, time)."""
    from rich.console import Console

    method_list = ev.parse_methods(methods)
    for out_file in (json_out, plot_out):
        if out_file is not None:
            check_output_file(out_file)
    if plot_out is not None:
        require_matplotlib()  # before the run, not after it
    if any(m.startswith("vsformer") for m in method_list):
        check_network_files(None, weights, backend, onnx_file, precision, device)
    # Progress on stderr, the table on stdout; a log file gets the full-width table.
    err_console = Console(stderr=True)
    report = ev.evaluate_file(
        pairs_file, root, method_list, weights=weights, backend=backend, device=device,
        onnx=onnx_file, threshold=threshold, cameras=cameras, pair_filter=pair_filter,
        every=every, max_pairs=max_pairs, workers=workers, threads=threads, cache_dir=cache_dir,
        progress=not quiet, console=err_console, max_size=max_size, intrinsics=intrinsics,
        precision=precision,
    )
    if json_out is not None:
        ev.write_report(report, json_out)
    if plot_out is not None:
        ev.plot_calibration(report, plot_out)
    if not quiet:
        out = Console()
        if not out.is_terminal:
            out = Console(width=160)
        title = f"{pairs_file} ({report['num_pairs']} pairs)"
        out.print(ev.render_table(report, title=title))
        out.print(ev.render_calibration(report))
