#!/bin/sh
# Leave-one-source-out runs (training/loso.sh) evaluated on EVERY pair of the source each one
# left out, not only on its held-out part: Strecha 154 pairs, dino 149, KITTI 193 instead of
# 26 / 39 / 57. The run never saw any image of that source, so all of its pairs are unseen: four
# to six times the pairs for the paired comparison with the classic methods. Repository root:
#   sh training/loso_unseen.sh [TAG ...]     (default _upright: runs/loso_upright_no_*)
# Every classic method runs once per source on the same SIFT-2000 NN matches
# (out/eval_classic_all/SOURCE.json); each run's best weights with vsformer+poselib go to
# out/loso${TAG}_no_X_unseen/SOURCE.json; then, per run, the table and the paired comparison
# with ratio+poselib on that source (training/summarize.py --paired). A report that exists is
# not run again (delete it to redo it). UNSEEN_EVERY=K evaluates every K-th pair only (a check);
# UNSEEN_WORKERS=2 runs each evaluation in two processes (the same results; for an idle machine).
# UNSEEN_SEEDS=1 says the TAGs are one recipe with other seeds: each source is then also
# compared by the mean over those runs (summarize.py --paired A,B1,B2,...), e.g.
#   UNSEEN_SEEDS=1 sh training/loso_unseen.sh _upright _upright_seed3 _upright_seed4
# UNSEEN_CHECKPOINT=last takes each run's last weights instead of its best: a run validated more
# than once picks "best" on a held-out split that includes the left-out source's held-out pairs,
# so only its last weights are chosen without looking at that source (reports: ..._unseen_last).
cd "$(dirname "$0")/.." || exit 1
export OMP_NUM_THREADS=1 OMP_WAIT_POLICY=PASSIVE
D=../shared/data
CLASSIC=ransac,magsac,accurate,poselib,ratio+ransac,ratio+magsac,ratio+accurate,ratio+poselib
CL=out/eval_classic_all${UNSEEN_EVERY:+_every$UNSEEN_EVERY}
case "${UNSEEN_CHECKPOINT:-best}" in
  best) SUFFIX="" ;;
  last) SUFFIX=_last ;;
  *) echo "UNSEEN_CHECKPOINT must be best or last, got $UNSEEN_CHECKPOINT" >&2; exit 2 ;;
esac
source_of() {  # run suffix -> source folder
  case "$1" in no_strecha) echo strecha ;; no_dino) echo middlebury_dino ;; no_kitti) echo kitti ;; esac
}
evaluate() {  # SOURCE METHODS WEIGHTS OUTDIR
  mkdir -p "$4"
  test -f "$4/$1.json" && return 0
  vsmatch eval "$D/$1/pairs_gt.txt" --root "$D/$1" --methods "$2" --weights "$3" \
    ${UNSEEN_EVERY:+--every "$UNSEEN_EVERY"} ${UNSEEN_WORKERS:+--workers "$UNSEEN_WORKERS"} \
    --cache-dir cache/features --json "$4/$1.json" -q || exit 1
}
for TAG in ${*:-_upright}; do
  for run in no_strecha no_dino no_kitti; do
    W="runs/loso${TAG}_$run/${UNSEEN_CHECKPOINT:-best}.safetensors"
    test -f "$W" || continue
    src=$(source_of $run)
    OUT="out/loso${TAG}_${run}_unseen${UNSEEN_EVERY:+_every$UNSEEN_EVERY}$SUFFIX"
    evaluate "$src" "$CLASSIC" default "$CL"
    evaluate "$src" vsformer+poselib "$W" "$OUT"
    echo "== loso${TAG}_$run on every $src pair"
    python training/summarize.py "$CL" "$OUT" --paired "ratio+poselib,vsformer+poselib" || exit 1
  done
done
if [ -n "${UNSEEN_SEEDS:-}" ]; then
  for run in no_strecha no_dino no_kitti; do
    src=$(source_of $run)
    dirs="" names=""
    for TAG in ${*:-_upright}; do
      OUT="out/loso${TAG}_${run}_unseen${UNSEEN_EVERY:+_every$UNSEEN_EVERY}$SUFFIX"
      test -f "$OUT/$src.json" || continue
      dirs="$dirs $OUT"
      names="$names,vsformer+poselib ($(basename "$OUT"))"
    done
    # A mean needs two runs (one alone is already paired above).
    case "$names" in *,*,*) ;; *) continue ;; esac
    echo "== the mean of the runs above on every $src pair"
    python training/summarize.py "$CL" $dirs --paired "ratio+poselib$names" | tail -1 || exit 1
  done
fi
