#!/bin/sh
# The campaign's fifth phase (issue 10): the same recipe on synthetic data rendered after the
# look-at fix (docs/training.md: before it most synthetic second views were upside
# down), with turntable objects added (`synth --style object`, the weak dino-like case):
# campaign.sh with these options in place of its own (the last value of a repeated option
# wins), started from the campaign's best weights (step 1,200) with fresh Adam moments.
# Needs, besides build-shared's real caches:
#   vsmatch dataset synth --out cache/synth_hard2_train.h5 --pairs 800 --seed 0 --style hard
#   vsmatch dataset synth --out cache/synth_object_train.h5 --pairs 300 --seed 0 --style object
# Resumes exactly from runs/upright/state.pt; options after it override.
#   sh training/upright.sh [--steps S]
# runs/campaign/best.safetensors is the campaign's step-1,200 best (training/campaign.sh makes it;
# the file itself is in the git history: git show 215d9a8:training/campaign/best.safetensors).
cd "$(dirname "$0")/.." || exit 1
CAMPAIGN_DATA=cache/synth_hard2_train.h5,cache/synth_object_train.h5,cache/strecha_train.h5*2,cache/kitti_train.h5*2,cache/middlebury_dino_train.h5*2,cache/fox_pseudo_gt_train.h5 \
exec sh training/campaign.sh --out runs/upright --steps 1000 \
  --init runs/campaign/best.safetensors --val-every 150 --seed 6 "$@"
