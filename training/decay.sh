#!/bin/sh
# The campaign's fourth phase (issue 10): the two changes the plateau of training/campaign.sh
# pointed to, together — a cosine decay of the learning rate (1.25e-4 -> 0) and the essential
# loss at weight 1.0 instead of the official 0.5 (the network's own E is what lags) — started
# from the campaign's best validation weights (step 1,200) with fresh Adam moments, on the
# campaign's data: campaign.sh with these options in place of its own (the last value of a
# repeated option wins). Resumes exactly from runs/decay/state.pt; options after it override.
#   sh training/decay.sh [--steps S]
# runs/campaign/best.safetensors is the campaign's step-1,200 best (training/campaign.sh makes it;
# the file itself is in the git history: git show 215d9a8:training/campaign/best.safetensors).
cd "$(dirname "$0")/.." || exit 1
exec sh training/campaign.sh --out runs/decay --steps 600 --essential-weight 1.0 \
  --lr-schedule cosine --init runs/campaign/best.safetensors --val-every 200 --seed 3 "$@"
