"""The accuracy check of a reduced-precision network path on the held-out split; records the result.

    python bench/precision_check.py [--weights default|FILE] [--precision bf16]
                                    [--cache-dir DIR] [--max-pairs N] [--record]

On the held-out pairs of ``../shared/data`` (the filters of ``training/eval_heldout.sh``:
strecha entry-P10, KITTI frames >= 34, dino views >= 0034; SIFT at --max-size 1600, the GT K) it
runs ``vsformer+poselib`` twice in this process, float32 and ``--precision``, with the same
features, and measures

* the kept-set agreement: per pair |kept_fp32 ∩ kept_candidate| / |kept_fp32|; the check uses
  the mean over all pairs (and prints the minimum), and
* the pose AUC@5 (percent) of each over all held-out pairs.

The path passes when the agreement is >= 98 % and the AUC@5 is at most 0.5 points below float32
(``vsmatch.runtime.precision.check_passes``).  ``--record`` writes the result for the weights
file's SHA-256 into ``vsmatch/runtime/precision_checks.json``, which is what ``--precision auto``
reads.  Ends with one JSON line.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

from vsmatch import evaluate as ev  # noqa: E402
from vsmatch.model import DEFAULT_WEIGHTS  # noqa: E402
from vsmatch.pairs import read_pairs  # noqa: E402
from vsmatch.runtime.precision import (CHECKS_FILE, check_passes, cpu_description, kept_agreement,  # noqa: E402
                                       weights_digest)
from vsmatch.runtime.torch_backend import TorchPruner  # noqa: E402

HELD_OUT = (  # name, folder, --pair-filter (training/eval_heldout.sh)
    ("strecha", "strecha", r"^entry-P10/"),
    ("kitti", "kitti", r"/0000(3[4-9]|[4-9][0-9])\.png \S*/0000(3[4-9]|[4-9][0-9])\.png$"),
    ("middlebury_dino", "middlebury_dino", r"^dino00(3[4-9]|4[0-9])\.png dino00(3[4-9]|4[0-9])\.png$"),
)
METHOD = "vsformer+poselib"


class KeptRecorder:
    """A pruner that records the kept set of every call (in call order) and its CPU time."""

    def __init__(self, pruner: TorchPruner) -> None:
        self.pruner, self.side_inputs = pruner, pruner.side_inputs
        self.kept: list = []
        self.cpu_s: list[float] = []

    def __call__(self, *args, **kw):
        c = time.process_time()
        out = self.pruner(*args, **kw)
        self.cpu_s.append(time.process_time() - c)
        self.kept.append(out.kept)
        return out


def run(data: Path, weights: str, precision: str, cache_dir: str, max_pairs: int | None) -> dict:
    base = TorchPruner(weights, precision="fp32")
    cand = TorchPruner(base.net, precision=precision)
    rec = {"fp32": KeptRecorder(base), precision: KeptRecorder(cand)}
    records: dict[str, list] = {k: [] for k in rec}
    for name, folder, pattern in HELD_OUT:
        root = data / folder
        pairs = ev.select_pairs(read_pairs(root / "pairs_gt.txt"), pattern, 1, max_pairs)
        for label, pruner in rec.items():
            settings = ev.EvalSettings(methods=[METHOD], weights=weights, cache_dir=cache_dir,
                                       dist=ev.resolve_distortion(root / "pairs_gt.txt", root, None),
                                       precision=label)
            records[label] += ev.run_eval(pairs, root, settings, workers=1, progress=False, pruner=pruner)
        print(f"{name}: {len(pairs)} pairs", file=sys.stderr, flush=True)
    agree = [kept_agreement(a, b) for a, b in zip(rec["fp32"].kept, rec[precision].kept)]
    auc = {k: 100 * ev.summarize_method(v, METHOD)["auc5"] for k, v in records.items()}
    return {
        "precision": precision, "pairs": len(records["fp32"]), "network_calls": len(agree),
        "kept_agreement_mean": round(statistics.fmean(agree), 4) if agree else None,
        "kept_agreement_min": round(min(agree), 4) if agree else None,
        "auc5_fp32": round(auc["fp32"], 2), f"auc5_{precision}": round(auc[precision], 2),
        "auc5_candidate": round(auc[precision], 2),
        "network_cpu_ms_median": {k: round(1e3 * statistics.median(r.cpu_s), 1) for k, r in rec.items()},
        "passed": bool(agree) and check_passes(statistics.fmean(agree), auc["fp32"], auc[precision]),
    }


def write_record(weights_file: Path, digest: str, result: dict) -> None:
    """Add ``result`` under the weights' digest to CHECKS_FILE (atomic replace)."""
    doc = json.loads(CHECKS_FILE.read_text()) if CHECKS_FILE.is_file() else {}
    entry = doc.setdefault(digest, {})
    entry["file"] = weights_file.name
    entry[result["precision"]] = {k: v for k, v in result.items() if k != "precision"}
    fd, tmp = tempfile.mkstemp(dir=CHECKS_FILE.parent, suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        json.dump(doc, fh, indent=1, sort_keys=True)
        fh.write("\n")
    os.replace(tmp, CHECKS_FILE)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", default="default")
    ap.add_argument("--precision", default="bf16", choices=["bf16"])
    ap.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data")
    ap.add_argument("--cache-dir", default=None, help="SIFT feature cache (.npz per image)")
    ap.add_argument("--max-pairs", type=int, default=None, help="per source (default: all)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--record", action="store_true", help="write the result to precision_checks.json")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    weights_file = DEFAULT_WEIGHTS if args.weights == "default" else Path(args.weights)
    digest = weights_digest(weights_file)  # before loading: a training run may replace the file
    t0 = time.perf_counter()
    result = run(args.data, args.weights, args.precision, args.cache_dir, args.max_pairs)
    result.update(cpu=cpu_description(), weights=str(weights_file), weights_sha256=digest,
                  torch=torch.__version__, threads=args.threads, max_pairs=args.max_pairs,
                  seconds=round(time.perf_counter() - t0, 1), load_average=round(os.getloadavg()[0], 2))
    print(f"{args.precision}: kept agreement mean {result['kept_agreement_mean']} (min {result['kept_agreement_min']}); "
          f"AUC@5 {result['auc5_fp32']} (fp32) vs {result['auc5_candidate']}: "
          f"{'passed' if result['passed'] else 'FAILED'}")
    if args.record and weights_digest(weights_file) != digest:
        print("not recorded: the weights file changed during the run", file=sys.stderr)
    elif args.record and args.max_pairs is None:
        write_record(weights_file, digest, result)
    elif args.record:
        print("not recorded: --max-pairs runs only part of the held-out split", file=sys.stderr)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
