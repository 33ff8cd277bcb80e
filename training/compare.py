"""Paired comparison of weights on the held-out validation caches (issue 10's noise question).

    python training/compare.py A.safetensors B.safetensors [C ...] [--val V1.h5,V2.h5,...]
                               [--errors-dir out/compare] [--resamples 2000]

Every weights file is validated as ``vsmatch train`` does (``vsmatch.training.train.validation_errors``:
each pair at its full N; the network's E and PoseLib on the kept matches), its per-pair errors
kept in ``--errors-dir`` (keyed by the file's SHA-256, so a rerun costs nothing). Then each file
after the first is compared with the first on the same pairs: mean AUC@5 over the sources for
both figures, the difference with its 95 % paired bootstrap interval
(``vsmatch.evaluate.paired_auc_difference``) and the pairs won / lost. The last line is one JSON
object with every figure.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
VAL = "cache/strecha_val.h5,cache/kitti_val.h5,cache/middlebury_dino_val.h5"
FIGURES = ("kept_poselib", "e_hat")


def errors_for(weights: Path, val: list[str], errors_dir: Path) -> dict:
    """{source: {"e_hat": [...], "kept_poselib": [...]}} for ``weights``, computed once."""
    import torch

    from vsmatch.training.cache import PairCache
    from vsmatch.model import load
    from vsmatch.training.train import validation_errors

    digest = hashlib.sha256(weights.read_bytes()).hexdigest()[:16]
    key = hashlib.sha256(("|".join(val)).encode()).hexdigest()[:8]
    path = errors_dir / f"{digest}_{key}.json"
    if path.exists():
        return json.loads(path.read_text())
    torch.set_num_threads(1)
    errs = validation_errors(load(str(weights)), [PairCache.open(v) for v in val], max_pairs=0)
    errors_dir.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(errs, allow_nan=True))
    os.replace(tmp, path)  # atomic: an interrupted run leaves no half file
    return errs


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("weights", nargs="+", type=Path)
    ap.add_argument("--val", default=VAL)
    ap.add_argument("--errors-dir", type=Path, default=REPO / "out" / "compare")
    ap.add_argument("--resamples", type=int, default=2000)
    args = ap.parse_args(argv)
    if len(args.weights) < 2:
        ap.error("give at least two weights files: the first is the baseline")
    from vsmatch.evaluate import paired_auc_difference, pose_auc

    val = [v for v in args.val.split(",") if v]
    errs = [(str(w), errors_for(w, val, args.errors_dir)) for w in args.weights]
    base, base_errs = errs[0]
    rows = []
    for n, (w, e) in enumerate(errs):
        row = {"weights": w}
        for fig in FIGURES:
            per = {s: 100 * pose_auc(v[fig])[0] for s, v in e.items()}
            row[fig] = {"mean": sum(per.values()) / len(per), **per}
            if n:
                d = paired_auc_difference({s: v[fig] for s, v in base_errs.items()},
                                          {s: v[fig] for s, v in e.items()}, resamples=args.resamples)
                row[fig]["vs_first"] = {k: 100 * v if k in ("diff", "lo", "hi") else v for k, v in d.items()}
        rows.append(row)
        line = f"{'/'.join(Path(w).parts[-2:]):>30}"
        for fig in FIGURES:
            r = row[fig]
            line += f"  {fig} {r['mean']:5.1f} (" + " ".join(f"{r[s]:5.1f}" for s in e) + ")"
            if "vs_first" in r:
                v = r["vs_first"]
                line += f" {v['diff']:+5.1f} [{v['lo']:+5.1f}, {v['hi']:+5.1f}] {v['wins']}/{v['losses']}"
        print(line)
    print(json.dumps({"compare": rows, "sources": list(base_errs), "baseline": base}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
