#!/bin/sh
# A seventh arm of the campaign (issue 10): the fifth phase (training/upright.sh: same data,
# start, seed and batches) with the essential loss's virtual points over the box of each
# pair's matches (--virtual-points matches) instead of the official [-1, 1) grid, which on
# dino's narrow lens (matches within +-0.09) lies almost wholly outside the image.
# The question: does the network's own E (validation auc5) stop failing on Strecha and dino?
# Resumes exactly from runs/virtual/state.pt; options after it override.
#   sh training/virtual_grid.sh [--steps S]
# runs/campaign/best.safetensors is the campaign's step-1,200 best (training/campaign.sh makes it;
# the file itself is in the git history: git show 215d9a8:training/campaign/best.safetensors).
cd "$(dirname "$0")/.." || exit 1
CAMPAIGN_DATA=cache/synth_hard2_train.h5,cache/synth_object_train.h5,cache/strecha_train.h5*2,cache/kitti_train.h5*2,cache/middlebury_dino_train.h5*2,cache/fox_pseudo_gt_train.h5 \
exec sh training/campaign.sh --out runs/virtual --steps 1000 \
  --init runs/campaign/best.safetensors --val-every 150 --seed 6 --virtual-points matches "$@"
