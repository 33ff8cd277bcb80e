#!/bin/sh
# Side-input ablation at equal training (issue 10): loso.sh's "all" recipe (every source, from
# scratch, batch 4 at N = 1000, seed 2) once more without --side-inputs, evaluated the same way;
# compare out/loso_all (ratio and mutual as side inputs) with out/loso_all_noside:
#   sh training/ablation_side.sh [STEPS]      (the same STEPS as loso.sh's run)
cd "$(dirname "$0")/.." || exit 1
export OMP_NUM_THREADS=1 OMP_WAIT_POLICY=PASSIVE
STEPS=${1:-1500}
DATA=cache/synth_hard_train.h5,cache/strecha_train.h5*2,cache/kitti_train.h5*2,cache/middlebury_dino_train.h5*2,cache/fox_pseudo_gt_train.h5
VAL=cache/strecha_val.h5,cache/kitti_val.h5,cache/middlebury_dino_val.h5
vsmatch train --data "$DATA" --val "$VAL" --out runs/loso_all_noside --steps "$STEPS" --batch 4 \
  --num-points 1000 --select kept_poselib --val-every 250 \
  --val-pairs 0 --save-every 25 --threads 1 --seed 2 --resume || exit 1
sh training/eval_heldout.sh runs/loso_all_noside/best.safetensors out/loso_all_noside vsformer+poselib
python training/summarize.py out/loso_all out/loso_all_noside
