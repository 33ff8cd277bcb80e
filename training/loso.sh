#!/bin/sh
# Leave-one-source-out: how much does a source gain from being in training? The same short
# recipe from scratch (no --init: the shipped weights have seen every source), once with all
# sources ("all") and once without each of strecha, middlebury_dino and kitti, then every run's
# best weights evaluated on that source's held-out part and on strecha_full:
#   sh training/loso.sh [STEPS]        (default 1500 steps of batch 4 at N = 1000)
# The synthetic part is cache/synth_hard_train.h5 (docs/training.md: dataset synth --style hard),
# or LOSO_SYNTH (a --data list); LOSO_TAG names the runs, LOSO_ONLY picks some of them, e.g.
#   LOSO_SYNTH=cache/synth_hard2_train.h5,cache/synth_object_train.h5 LOSO_TAG=_upright \
#   LOSO_ONLY=no_dino sh training/loso.sh 250
# LOSO_ARGS adds vsmatch train options to every run (e.g. LOSO_ARGS="--label-px 2").
# Outputs: runs/loso${LOSO_TAG}_{all,no_strecha,no_dino,no_kitti}/ and out/loso${LOSO_TAG}_*/ (reports).
cd "$(dirname "$0")/.." || exit 1
export OMP_NUM_THREADS=1 OMP_WAIT_POLICY=PASSIVE
STEPS=${1:-1500}
SYN=${LOSO_SYNTH:-cache/synth_hard_train.h5}
TAG=${LOSO_TAG:-}
ONLY=${LOSO_ONLY:-all no_strecha no_dino no_kitti}
S=cache/strecha_train.h5*2
K=cache/kitti_train.h5*2
D=cache/middlebury_dino_train.h5*2
F=cache/fox_pseudo_gt_train.h5
VAL=cache/strecha_val.h5,cache/kitti_val.h5,cache/middlebury_dino_val.h5
run() {  # NAME DATA
  case " $ONLY " in *" $1 "*) ;; *) return 0 ;; esac
  vsmatch train --data "$2" --val "$VAL" --out "runs/loso${TAG}_$1" --steps "$STEPS" --batch 4 \
    --num-points 1000 --side-inputs ratio,mutual --select kept_poselib --val-every 250 \
    --val-pairs 0 --save-every 25 --threads 1 --seed 2 --resume ${LOSO_ARGS:-} || exit 1
  sh training/eval_heldout.sh "runs/loso${TAG}_$1/best.safetensors" "out/loso${TAG}_$1" vsformer+poselib
}
run all "$SYN,$S,$K,$D,$F"
run no_strecha "$SYN,$K,$D,$F"
run no_dino "$SYN,$S,$K,$F"
run no_kitti "$SYN,$S,$D,$F"
python training/summarize.py $(for r in $ONLY; do echo "out/loso${TAG}_$r"; done)
