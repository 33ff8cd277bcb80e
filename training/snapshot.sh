#!/bin/sh
# Keep the campaign in the repository: the best validation weights become the shipped default,
# the compact resume point (weights + step, no Adam moments) and the logs go to
# training/campaign/, and all of it is committed. Run from the repository root, at most once a
# session (each commit of the 9 MB files adds them to the history again):
#   sh training/snapshot.sh [RUN_DIR]          (default runs/campaign)
set -e
RUN=${1:-runs/campaign}
DST=training/campaign
test -f "$RUN/snapshot.safetensors"
mkdir -p "$DST"
for f in snapshot.safetensors log.csv val.csv; do
  test -f "$RUN/$f" && cp "$RUN/$f" "$DST/$f.tmp" && mv "$DST/$f.tmp" "$DST/$f"
done
if test -f "$RUN/best.safetensors"; then
  cp "$RUN/best.safetensors" vsmatch/weights/vsformer_default.safetensors.tmp
  mv vsmatch/weights/vsformer_default.safetensors.tmp vsmatch/weights/vsformer_default.safetensors
fi
STEP=$(tail -1 "$RUN/log.csv" | cut -d, -f1)
git add "$DST" vsmatch/weights/vsformer_default.safetensors
git commit -q -m "weights: campaign snapshot at step $STEP (best validation weights as the default, compact resume point, logs)" \
  -- "$DST" vsmatch/weights/vsformer_default.safetensors
git log --oneline -1
