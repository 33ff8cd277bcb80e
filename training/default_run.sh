#!/bin/sh
# The run that made the shipped weights (vsmatch/weights/vsformer_default.safetensors):
# training/loso.sh's all-source run of the upright recipe, seed 2, from scratch, 750 steps.
# The shipped file is its step-750 snapshot halved by `python -m weights_tools half`
# (vsmatch/weights/MODEL_CARD.md says why the last step, not the "best"). Repository root:
#   sh training/default_run.sh                    # from scratch (runs/vsformer_default/)
#   sh training/default_run.sh --steps 1000 --resume-from vsmatch/weights/vsformer_default.safetensors
# The second goes on from the shipped weights (fresh Adam moments, 100 steps of learning-rate
# warm-up; the last of repeated options wins). The caches, besides build-shared's real ones:
#   vsmatch dataset build-shared --data-root ../shared/data --out-dir cache --cache-dir cache/features
#   vsmatch dataset synth --out cache/synth_hard2_train.h5 --pairs 800 --seed 0 --style hard
#   vsmatch dataset synth --out cache/synth_object_train.h5 --pairs 300 --seed 0 --style object
cd "$(dirname "$0")/.." || exit 1
export OMP_NUM_THREADS=1 OMP_WAIT_POLICY=PASSIVE
exec vsmatch train \
  --data cache/synth_hard2_train.h5,cache/synth_object_train.h5,cache/strecha_train.h5*2,cache/kitti_train.h5*2,cache/middlebury_dino_train.h5*2,cache/fox_pseudo_gt_train.h5 \
  --val cache/strecha_val.h5,cache/kitti_val.h5,cache/middlebury_dino_val.h5 \
  --out runs/vsformer_default --steps 750 --essential-warmup 50 --batch 4 --num-points 1000 \
  --side-inputs ratio,mutual --select kept_poselib --val-every 250 --val-pairs 0 --save-every 25 \
  --threads 1 --seed 2 --resume "$@"
