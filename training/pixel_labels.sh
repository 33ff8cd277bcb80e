#!/bin/sh
# The campaign's sixth phase (issue 10): the fifth phase (training/upright.sh: same data, same
# start, same seed, so the same batches) with the classification labels at 2 px instead of the
# official 1e-4 in normalised units (docs/training.md, `--label-px`; 33 px on dino).
# Its validation at equal steps is the A/B of the label threshold.
# Resumes exactly from runs/pixel/state.pt; options after it override.
#   sh training/pixel_labels.sh [--steps S]
# runs/campaign/best.safetensors is the campaign's step-1,200 best (training/campaign.sh makes it;
# the file itself is in the git history: git show 215d9a8:training/campaign/best.safetensors).
cd "$(dirname "$0")/.." || exit 1
CAMPAIGN_DATA=cache/synth_hard2_train.h5,cache/synth_object_train.h5,cache/strecha_train.h5*2,cache/kitti_train.h5*2,cache/middlebury_dino_train.h5*2,cache/fox_pseudo_gt_train.h5 \
exec sh training/campaign.sh --out runs/pixel --steps 1000 \
  --init runs/campaign/best.safetensors --val-every 150 --seed 6 --label-px 2 "$@"
