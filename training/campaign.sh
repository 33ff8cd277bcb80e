#!/bin/sh
# The side-input training campaign (issue 10): VSFormer with the Lowe ratio and the mutual-NN
# flag as side inputs, started from the step-900 weights (side columns at zero: the
# same function at step 0), trained at N = 2000 as at inference, the best kept+PoseLib
# validation checkpoint kept. Resumes exactly from runs/campaign/state.pt (see docs/training.md).
# The step-900 weights are no longer the shipped ones; they are in the git history:
#   git show 35e1d10:vsmatch/weights/vsformer_default.safetensors > runs/step900.safetensors
#   sh training/campaign.sh            # start or resume (CAMPAIGN_INIT: the --init weights)
cd "$(dirname "$0")/.." || exit 1
export OMP_NUM_THREADS=1 OMP_WAIT_POLICY=PASSIVE
DATA=${CAMPAIGN_DATA:-cache/synth_hard_train.h5,cache/strecha_train.h5*2,cache/kitti_train.h5*2,cache/middlebury_dino_train.h5*2,cache/fox_pseudo_gt_train.h5}
exec vsmatch train \
  --data "$DATA" \
  --val cache/strecha_val.h5,cache/kitti_val.h5,cache/middlebury_dino_val.h5 \
  --out runs/campaign --steps 6000 --essential-warmup 0 --batch 4 --num-points 2000 \
  --side-inputs ratio,mutual --init "${CAMPAIGN_INIT:-runs/step900.safetensors}" \
  --select kept_poselib --val-every 100 --val-pairs 0 --save-every 25 --threads 1 --seed 1 \
  --resume "$@"
