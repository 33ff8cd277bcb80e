#!/bin/sh
# Keep the campaign in the repository: the compact resume point (weights + step, no Adam
# moments), the best validation weights and the logs go to training/campaign/ and are
# committed; with --ship the run's best
# validation weights also become the shipped default (only after eval_heldout.sh shows them
# better than the current default on the held-out split). Run from the repository root, at
# most once a session (each commit of a 9 MB file adds it to the history again):
#   sh training/snapshot.sh [--ship] [RUN_DIR]          (default runs/campaign)
set -e
SHIP=0
if [ "$1" = "--ship" ]; then SHIP=1; shift; fi
RUN=${1:-runs/campaign}
DST=training/campaign
test -f "$RUN/snapshot.safetensors"
mkdir -p "$DST"
for f in snapshot.safetensors best.safetensors log.csv val.csv; do
  test -f "$RUN/$f" && cp "$RUN/$f" "$DST/$f.tmp" && mv "$DST/$f.tmp" "$DST/$f"
done
if [ "$SHIP" = 1 ] && test -f "$RUN/best.safetensors"; then
  cp "$RUN/best.safetensors" vsmatch/weights/vsformer_default.safetensors.tmp
  mv vsmatch/weights/vsformer_default.safetensors.tmp vsmatch/weights/vsformer_default.safetensors
fi
STEP=$(tail -1 "$RUN/log.csv" | cut -d, -f1)
git add "$DST" vsmatch/weights/vsformer_default.safetensors
if [ "$SHIP" = 1 ]; then what="best validation weights shipped as the default, "; else what=""; fi
git commit -q -m "weights: campaign snapshot at step $STEP (${what}compact resume point, logs)" \
  -- "$DST" vsmatch/weights/vsformer_default.safetensors
git log --oneline -1
