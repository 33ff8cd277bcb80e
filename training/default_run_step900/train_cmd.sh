#!/bin/sh
# The default-weights run. Phase 1 (steps 0-94) used the same command without
# cache/synth_train.h5 (the synthetic cache was still being rendered); from step 94 on it is
# resumed with the synthetic data added (--resume keeps model, Adam, step and RNG states;
# At step ~160 it was resumed again with --steps 2000 (was 1200) --essential-warmup 240 (kept: 20 % of
# the first plan) --val-every 100 --val-pairs 0 (was 150 / 20): these change no training arithmetic.
# the data order is a function of (seed, step, data list)).
cd /work/main
export OMP_NUM_THREADS=1 LD_PRELOAD=/usr/lib/x86_64-linux-gnu/libtcmalloc_minimal.so.4
exec vsmatch train \
  --data cache/synth_train.h5,cache/strecha_train.h5*2,cache/kitti_train.h5*2,cache/middlebury_dino_train.h5*2,cache/fox_pseudo_gt_train.h5 \
  --val cache/strecha_val.h5,cache/kitti_val.h5,cache/middlebury_dino_val.h5 \
  --out runs/vsformer_default --steps 2000 --essential-warmup 240 --batch 4 --num-points 1000 \
  --val-every 100 --val-pairs 0 --save-every 25 --threads 1 --seed 0 --resume "$@"
