"""``vsmatch export-onnx``: the pruner as an ONNX graph, checked against PyTorch."""
from __future__ import annotations

from pathlib import Path

import click

from vsmatch.cli.app import main
from vsmatch.cli.options import check_network_files
from vsmatch.errors import InputError
from vsmatch.export.request import check_request


@main.command("export-onnx")
@click.option("--weights", default="default", show_default=True,
              help="VSFormer weights: 'default' or a .safetensors/.pth file.")
@click.option("--out", "out_file", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="The .onnx file to write (one self-contained graph).")
@click.option("--opset", default=18, show_default=True, type=int, help="ONNX opset (18-23).")
@click.option("--check-sizes", default="2000,1500", show_default=True,
              help="Comma-separated N of the synthetic pairs the graph is checked on.")
@click.option("--tolerance", default=1e-3, show_default=True, type=float,
              help="Max |difference| of scores and E against PyTorch (decisions replayed).")
@click.option("--weightless", is_flag=True,
              help="Write the graph without its parameters (inputs named by their state-dict "
                   "keys), checked filled with --weights: what --backend auto fills from the "
                   "weights of the same configuration.")
@click.option("--quiet", "-q", is_flag=True, help="Print nothing but errors.")
def export_onnx(weights: str, out_file: Path, opset: int, check_sizes: str, tolerance: float,
                weightless: bool, quiet: bool) -> None:
    """Export the pruner to ONNX (dynamic N), run it with onnxruntime and compare with PyTorch."""
    from rich.console import Console
    from rich.table import Table

    try:
        sizes = tuple(int(s) for s in check_sizes.split(",") if s.strip())
    except ValueError:
        raise InputError(f"--check-sizes must be comma-separated integers, got {check_sizes!r}") from None
    if not tolerance > 0:
        raise InputError(f"--tolerance must be positive, got {tolerance}")
    # a bad argument is one line before torch loads
    check_network_files("vsformer", weights, "torch", None)
    check_request(out_file, opset, sizes)

    from vsmatch.export import export_onnx as write_graph  # imports torch: only this command needs it

    rep = write_graph(weights, out_file, opset=opset, check_sizes=sizes, tolerance=tolerance,
                      weightless=weightless)
    if quiet:
        return
    console = Console()
    if not console.is_terminal:
        console = Console(width=120)
    console.print(f"wrote {rep.path}: {rep.size_bytes / 2**20:.1f} MiB ({rep.size_bytes:,} bytes), "
                  f"opset {rep.opset}, {rep.variant} VSFormer, weights {rep.weights}, "
                  f"exported in {rep.export_seconds:.0f} s")
    t = Table(title="onnxruntime vs PyTorch (eigh) on synthetic pairs")
    for col in ("N", "kept", "kept = torch", "max |Δscore|", "max |ΔE|", "replayed |Δscore|",
                "replayed |ΔE|"):
        t.add_column(col, justify="right")
    for c in rep.checks:
        same = "yes" if c.kept_identical else f"{c.kept_overlap}/{c.kept} (set)"
        t.add_row(str(c.n), f"{c.pruned1}->{c.kept}", same, f"{c.scores_max_diff:.1e}",
                  f"{c.E_max_diff:.1e}", f"{c.replay_scores_max_diff:.1e}",
                  f"{c.replay_E_max_diff:.1e}")
    console.print(t)
    console.print("replayed: PyTorch rerun with the graph's kNN and pruning decisions; every "
                  "decision was within float32 margins of PyTorch's own. check passed.")
