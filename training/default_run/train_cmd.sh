#!/bin/sh
# The run that made the shipped weights (vsmatch/weights/vsformer_default.safetensors, since
# 2026-12-18): training/loso.sh's all-source run of the upright recipe (LOSO_SYNTH=
# cache/synth_hard2_train.h5,cache/synth_object_train.h5), seed 2, from scratch. It ran as
# runs/loso_upright_all (steps 0-250), then was continued exactly from its state.pt to 500 and
# 750 steps (runs/loso_upright_long_all, runs/loso_upright_long750_all: the same command with
# more --steps). --essential-warmup 50 is what the first plan's default (20 % of 250) gave; the
# later plans' defaults (100, 150) changed nothing, the loss being on by then. The logs of all
# 750 steps are next to this file. Shipped: the step-750 snapshot, halved by
# `python -m weights_tools half` (the model card says why the last step, not the "best").
#
# From scratch:     sh training/default_run/train_cmd.sh
# On from the shipped weights (fresh Adam moments, 100 steps of learning-rate warm-up):
#   sh training/default_run/train_cmd.sh --steps 1000 \
#     --resume-from vsmatch/weights/vsformer_default.safetensors
# (the last of repeated options wins). The caches, besides build-shared's real ones:
#   vsmatch dataset build-shared --data-root ../shared/data --out-dir cache --cache-dir cache/features
#   vsmatch dataset synth --out cache/synth_hard2_train.h5 --pairs 800 --seed 0 --style hard
#   vsmatch dataset synth --out cache/synth_object_train.h5 --pairs 300 --seed 0 --style object
cd "$(dirname "$0")/../.." || exit 1
export OMP_NUM_THREADS=1 OMP_WAIT_POLICY=PASSIVE
exec vsmatch train \
  --data cache/synth_hard2_train.h5,cache/synth_object_train.h5,cache/strecha_train.h5*2,cache/kitti_train.h5*2,cache/middlebury_dino_train.h5*2,cache/fox_pseudo_gt_train.h5 \
  --val cache/strecha_val.h5,cache/kitti_val.h5,cache/middlebury_dino_val.h5 \
  --out runs/vsformer_default --steps 750 --essential-warmup 50 --batch 4 --num-points 1000 \
  --side-inputs ratio,mutual --select kept_poselib --val-every 250 --val-pairs 0 --save-every 25 \
  --threads 1 --seed 2 --resume "$@"
