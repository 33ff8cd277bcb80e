#!/bin/sh
# Held-out evaluation of weights on the validation side of the split (vsmatch/data/split.py),
# all methods on the same SIFT-2000 NN matches. Usage (repository root):
#   sh vsmatch/weights/train_state/eval_val.sh [WEIGHTS] [OUTDIR] [METHODS]
W=${1:-default}
OUT=${2:-out/eval_val}
M=${3:-magsac,ratio+magsac,poselib,vsformer,vsformer+ransac,vsformer+magsac,vsformer+poselib}
D=../shared/data
mkdir -p "$OUT"
export OMP_NUM_THREADS=1
vsmatch eval $D/strecha/pairs_gt.txt --root $D/strecha --methods $M --weights "$W" \
  --pair-filter '^entry-P10/' --cache-dir cache/features --json "$OUT/strecha.json" -q
vsmatch eval $D/kitti/pairs_gt.txt --root $D/kitti --methods $M --weights "$W" \
  --pair-filter '/0000(3[4-9]|[4-9][0-9])\.png \S*/0000(3[4-9]|[4-9][0-9])\.png$' \
  --cache-dir cache/features --json "$OUT/kitti.json" -q
vsmatch eval $D/middlebury_dino/pairs_gt.txt --root $D/middlebury_dino --methods $M --weights "$W" \
  --pair-filter '^dino00(3[4-9]|4[0-9])\.png dino00(3[4-9]|4[0-9])\.png$' \
  --cache-dir cache/features --json "$OUT/middlebury_dino.json" -q
python - "$OUT" <<'PY'
import json, sys
from pathlib import Path
out = Path(sys.argv[1])
rows = {s: json.loads((out / f"{s}.json").read_text()) for s in ("strecha", "kitti", "middlebury_dino")}
methods = list(next(iter(rows.values()))["methods"])
print(f"{'method':18s} " + " ".join(f"{s:>16s}" for s in rows) + f" {'mean':>8s}")
summary = {}
for m in methods:
    a = [rows[s]["methods"][m]["auc5"] for s in rows]
    summary[m] = {"per_source": dict(zip(rows, a)), "mean": sum(a) / len(a)}
    print(f"{m:18s} " + " ".join(f"{v:16.3f}" for v in a) + f" {sum(a) / len(a):8.3f}")
print("pairs:", {s: r["num_pairs"] for s, r in rows.items()})
(out / "summary.json").write_text(json.dumps(summary, indent=1))
PY
