#!/bin/sh
# Every folder of ../shared/data with the classic and the network methods on the same SIFT-2000
# NN matches, then the held-out subsets (the validation side of vsmatch/training/split.py, the same
# filters as eval_val.sh) summarised from the same per-pair records. Repository root:
#   sh training/eval_full.sh [WEIGHTS] [OUTDIR] [WORKERS]
# A folder whose OUTDIR/NAME.json exists is not run again (delete it to redo it).
# fox_pseudo_gt is training data only (no held-out part): the network methods alone run there,
# on every 2nd pair to fit the session (its classic rows, all 396 pairs, are in the README).
W=${1:-default}
OUT=${2:-out/eval_full}
J=${3:-2}
NET=vsformer,vsformer+ransac,vsformer+magsac,vsformer+poselib
D=../shared/data
mkdir -p "$OUT"
export OMP_NUM_THREADS=1
for s in strecha kitti middlebury_dino; do
  test -f "$OUT/$s.json" && continue
  vsmatch eval $D/$s/pairs_gt.txt --root $D/$s --methods magsac,ratio+magsac,poselib,$NET \
    --weights "$W" --workers "$J" --threads 1 --cache-dir cache/features --json "$OUT/$s.json" -q || exit 1
done
test -f "$OUT/fox_pseudo_gt.json" ||
vsmatch eval $D/fox_pseudo_gt/pairs_gt.txt --root $D/fox_pseudo_gt --methods $NET --every 2 \
  --weights "$W" --workers "$J" --threads 1 --cache-dir cache/features --json "$OUT/fox_pseudo_gt.json" -q || exit 1
python - "$OUT" <<'PY'
import json, re, sys
from pathlib import Path
from vsmatch.evaluate import load_report, summarize_method
out = Path(sys.argv[1])
held_out = {  # name0 name1 filters of eval_val.sh
    "strecha": r"^entry-P10/",
    "kitti": r"/0000(3[4-9]|[4-9][0-9])\.png \S*/0000(3[4-9]|[4-9][0-9])\.png$",
    "middlebury_dino": r"^dino00(3[4-9]|4[0-9])\.png dino00(3[4-9]|4[0-9])\.png$",
}
summary = {"full": {}, "held_out": {}}
for s in ("strecha", "kitti", "middlebury_dino", "fox_pseudo_gt"):
    rep = load_report(out / f"{s}.json")
    summary["full"][s] = rep["methods"]
    if s in held_out:
        recs = [r for r in rep["pairs"] if re.search(held_out[s], f"{r['name0']} {r['name1']}")]
        summary["held_out"][s] = {m: summarize_method(recs, m) for m in rep["methods"]}
methods = list(summary["held_out"]["strecha"])
print("held-out AUC@5/10/20 (%) and median s/pair")
for m in methods:
    rows = [summary["held_out"][s][m] for s in held_out]
    mean5 = sum(r["auc5"] for r in rows) / len(rows)
    cells = "  ".join(f"{100*r['auc5']:5.1f}/{100*r['auc10']:5.1f}/{100*r['auc20']:5.1f} ({r['num_pairs']})" for r in rows)
    t = sum(r["time_per_pair"] or 0 for r in rows) / len(rows)
    print(f"{m:18s} {cells}  mean AUC@5 {100*mean5:5.1f}  s/pair {t:.3f}")
(out / "summary.json").write_text(json.dumps(summary, indent=1))
PY
