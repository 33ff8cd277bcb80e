"""Batch without intrinsics against batch with the true K, on the same pairs (issue 12).

For each scene of a ground-truth pairs file (``name0 name1 0 0 K0 K1 T_0to1``, names
``scene/...``), runs ``vsmatch batch`` twice on the same pairs: once with the ground-truth K
(a pairs file with K0/K1) and once with the names only (self-calibration: one focal length per
camera, estimated from the pairs, ``vsmatch.batch.selfcal``). Prints per scene the focal error
of the self-calibrated camera and the median pose error (max of the rotation and translation
direction errors, degrees) and AUC@5 of both runs; ends with one JSON line.

    python bench/selfcal_accuracy.py --pairs ../shared/data/strecha/pairs_gt.txt --out /tmp/selfcal
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vsmatch.batch import BatchSettings, run_batch  # noqa: E402
from vsmatch.pairs import read_pairs  # noqa: E402
from vsmatch.evaluate import median_or_inf, pose_auc  # noqa: E402
from vsmatch.geometry import pose_error_deg  # noqa: E402


def _fmt(v: float) -> str:
    return " ".join(f"{x:.9g}" for x in np.asarray(v, np.float64).ravel())


def pose_errors(report, pairs) -> list[float | None]:
    """Pose error (degrees) of every pair of a batch run on ``pairs`` (in that order), None
    for a failed pair; the result files are the ones the run's records name."""
    done = {r["pair"]: report.out / r["result"] for r in report.records if r["status"] == "ok"}
    errs: list[float | None] = []
    for i, p in enumerate(pairs):
        if i not in done:
            errs.append(None)
            continue
        with np.load(done[i]) as z:
            T = np.asarray(p.T_0to1, np.float64)
            errs.append(pose_error_deg(z["R"], z["t"], T[:3, :3], T[:3, 3]))
    return errs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True, help="scratch folder for the runs")
    ap.add_argument("--every", type=int, default=1, help="take every k-th pair of each scene")
    ap.add_argument("--workers", type=int, default=1)
    a = ap.parse_args()
    root = a.pairs.parent
    by_scene: dict[str, list] = {}
    for p in read_pairs(a.pairs):
        by_scene.setdefault(p.name0.split("/")[0], []).append(p)
    rows, t0 = [], time.perf_counter()
    all_errs: dict[str, list] = {"calibrated": [], "self-calibrated": []}
    all_ferr: list[float] = []
    for scene, pairs in sorted(by_scene.items()):
        pairs = pairs[:: a.every]
        folder = root / scene / "images"
        runs = {}
        for mode in ("calibrated", "self-calibrated"):
            pf = a.out / f"{scene}_{mode}.txt"
            pf.parent.mkdir(parents=True, exist_ok=True)
            lines = []
            for p in pairs:
                n0, n1 = Path(p.name0).name, Path(p.name1).name
                lines.append(f"{n0} {n1}" + (f" 0 0 {_fmt(p.K0)} {_fmt(p.K1)} {_fmt(p.T_0to1)}"
                                              if mode == "calibrated" else ""))
            pf.write_text("\n".join(lines) + "\n")
            out = a.out / f"{scene}_{mode}"
            t = time.perf_counter()
            rep = run_batch(pf, out, root=folder, settings=BatchSettings(), workers=a.workers)
            runs[mode] = (rep, time.perf_counter() - t)
        cams = json.loads((runs["self-calibrated"][0].out / "cameras.json").read_text())
        gt_f = {Path(p.name0).name: (p.K0[0][0] + p.K0[1][1]) / 2 for p in pairs}
        gt_f.update({Path(p.name1).name: (p.K1[0][0] + p.K1[1][1]) / 2 for p in pairs})
        ferr = [abs((e["K"][0][0]) / gt_f[n] - 1) * 100 for n, e in cams["images"].items() if "K" in e]
        all_ferr += ferr
        row = {"scene": scene, "pairs": len(pairs),
               "focal_error_pct": float(np.median(ferr)),
               "sources": sorted({e.get("source") for e in cams["images"].values()})}
        for mode, (rep, secs) in runs.items():
            errs = pose_errors(rep, pairs)
            all_errs[mode] += errs
            row[mode] = {"median_deg": median_or_inf(errs), "auc5": pose_auc(errs, (5,))[0] * 100,
                         "failed": sum(e is None for e in errs), "seconds": secs}
        rows.append(row)
        print(f"{scene:12s} {len(pairs):3d} pairs  focal err {row['focal_error_pct']:5.2f} %  "
              f"median err calibrated {row['calibrated']['median_deg']:.3f} deg, "
              f"self-calibrated {row['self-calibrated']['median_deg']:.3f} deg  "
              f"(AUC@5 {row['calibrated']['auc5']:.1f} / {row['self-calibrated']['auc5']:.1f})",
              flush=True)
    total = {m: {"median_deg": median_or_inf(e), "auc5": pose_auc(e, (5,))[0] * 100,
                 "failed": sum(x is None for x in e)} for m, e in all_errs.items()}
    print(f"all {len(all_errs['calibrated'])} pairs: median focal error "
          f"{np.median(all_ferr):.2f} % over {len(all_ferr)} images; median pose error "
          f"calibrated {total['calibrated']['median_deg']:.3f} deg, self-calibrated "
          f"{total['self-calibrated']['median_deg']:.3f} deg (difference "
          f"{total['self-calibrated']['median_deg'] - total['calibrated']['median_deg']:+.3f})")
    print(json.dumps({"bench": "selfcal_accuracy", "pairs_file": str(a.pairs), "every": a.every,
                      "scenes": rows, "all": total,
                      "median_focal_error_pct": float(np.median(all_ferr)),
                      "seconds": time.perf_counter() - t0}))


if __name__ == "__main__":
    main()
