#!/bin/sh
# Held-out evaluation (the validation side of vsmatch/training/split.py: strecha entry-P10, KITTI
# frames >= 34, dino views >= 0034) plus strecha_full (entry-P10 at 3072x2048), every method
# on the same SIFT-2000 NN matches. Repository root:
#   sh training/eval_heldout.sh [WEIGHTS] [OUTDIR] [METHODS] [MAX_SIZE]
# METHODS: "classic" (every classic method), "network" (every vsformer method; the default),
# or a comma-separated list. Each source's report is OUTDIR/NAME.json; a summary table
# (AUC@5/10/20 in %, median s/pair of the method after matching) is printed and written to
# training/summarize.py DIR [DIR ...] merges several runs (e.g. classic and network) into one table.
W=${1:-default}
OUT=${2:-out/eval_heldout}
M=${3:-network}
MS=${4:-1024}
case "$M" in
  classic) M=ransac,magsac,accurate,poselib,ratio+ransac,ratio+magsac,ratio+accurate,ratio+poselib ;;
  network) M=vsformer,vsformer+ransac,vsformer+magsac,vsformer+accurate,vsformer+poselib ;;
esac
D=../shared/data
mkdir -p "$OUT"
export OMP_NUM_THREADS=1
run() {  # NAME FOLDER FILTER
  test -f "$OUT/$1.json" && return 0
  vsmatch eval $D/$2/pairs_gt.txt --root $D/$2 --methods $M --weights "$W" --max-size "$MS" \
    ${3:+--pair-filter "$3"} --cache-dir cache/features --json "$OUT/$1.json" -q || exit 1
}
run strecha strecha '^entry-P10/'
run kitti kitti '/0000(3[4-9]|[4-9][0-9])\.png \S*/0000(3[4-9]|[4-9][0-9])\.png$'
run middlebury_dino middlebury_dino '^dino00(3[4-9]|4[0-9])\.png dino00(3[4-9]|4[0-9])\.png$'
run strecha_full strecha_full ''
python training/summarize.py "$OUT"
