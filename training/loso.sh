#!/bin/sh
# Leave-one-source-out: how much does a source gain from being in training? The same short
# recipe from scratch (no --init: the shipped weights have seen every source), once with all
# sources ("all") and once without each of strecha and middlebury_dino, then every run's best
# weights evaluated on that source's held-out part and on strecha_full:
#   sh training/loso.sh [STEPS]        (default 1500 steps of batch 4 at N = 1000)
# The synthetic part is cache/synth_hard_train.h5 (docs/training.md: dataset synth --style hard).
# Outputs: runs/loso_{all,no_strecha,no_dino}/ and out/loso_*/ (eval_heldout.sh reports).
cd "$(dirname "$0")/.." || exit 1
export OMP_NUM_THREADS=1 OMP_WAIT_POLICY=PASSIVE
STEPS=${1:-1500}
SYN=cache/synth_hard_train.h5
S=cache/strecha_train.h5*2
K=cache/kitti_train.h5*2
D=cache/middlebury_dino_train.h5*2
F=cache/fox_pseudo_gt_train.h5
VAL=cache/strecha_val.h5,cache/kitti_val.h5,cache/middlebury_dino_val.h5
run() {  # NAME DATA
  vsmatch train --data "$2" --val "$VAL" --out "runs/loso_$1" --steps "$STEPS" --batch 4 \
    --num-points 1000 --side-inputs ratio,mutual --select kept_poselib --val-every 250 \
    --val-pairs 0 --save-every 25 --threads 1 --seed 2 --resume || exit 1
  sh training/eval_heldout.sh "runs/loso_$1/best.safetensors" "out/loso_$1" vsformer+poselib
}
run all "$SYN,$S,$K,$D,$F"
run no_strecha "$SYN,$K,$D,$F"
run no_dino "$SYN,$S,$K,$F"
python training/summarize.py out/loso_all out/loso_no_strecha out/loso_no_dino
