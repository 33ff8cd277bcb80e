#!/bin/sh
# The campaign's fourth phase (issue 10): the two changes the plateau of training/campaign.sh
# pointed to, together — a cosine decay of the learning rate (1.25e-4 -> 0) and the essential
# loss at weight 1.0 instead of the official 0.5 (the network's own E is what lags) — started
# from the campaign's best validation weights (step 1,200) with fresh Adam moments, on the
# campaign's data. Resumes exactly from runs/decay/state.pt; options after it override these.
#   sh training/decay.sh [--steps S]
cd "$(dirname "$0")/.." || exit 1
export OMP_NUM_THREADS=1 OMP_WAIT_POLICY=PASSIVE
DATA=${CAMPAIGN_DATA:-cache/synth_hard_train.h5,cache/strecha_train.h5*2,cache/kitti_train.h5*2,cache/middlebury_dino_train.h5*2,cache/fox_pseudo_gt_train.h5}
exec vsmatch train \
  --data "$DATA" \
  --val cache/strecha_val.h5,cache/kitti_val.h5,cache/middlebury_dino_val.h5 \
  --out runs/decay --steps 600 --essential-warmup 0 --essential-weight 1.0 --lr-schedule cosine \
  --batch 4 --num-points 2000 --side-inputs ratio,mutual --init training/campaign/best.safetensors \
  --select kept_poselib --val-every 200 --val-pairs 0 --save-every 25 --threads 1 --seed 3 \
  --resume "$@"
