#!/bin/sh
# Copy the training run's best weights and resumable state into the repository and commit
# them (replacing the previous snapshot). Run from the repository root:
#   sh vsmatch/weights/train_state/snapshot.sh [RUN_DIR]   (default runs/vsformer_default)
# To continue the run elsewhere: mkdir -p runs/vsformer_default &&
#   cp vsmatch/weights/train_state/{state.pt,log.csv,val.csv} runs/vsformer_default/ &&
#   sh runs/... (the command in vsmatch/weights/MODEL_CARD.md) --resume
set -e
RUN=${1:-runs/vsformer_default}
DST=vsmatch/weights
test -f "$RUN/state.pt"
cp "$RUN/state.pt" "$DST/train_state/state.pt.tmp" && mv "$DST/train_state/state.pt.tmp" "$DST/train_state/state.pt"
cp "$RUN/log.csv" "$DST/train_state/log.csv"
test -f "$RUN/val.csv" && cp "$RUN/val.csv" "$DST/train_state/val.csv"
if test -f "$RUN/best.safetensors"; then
  cp "$RUN/best.safetensors" "$DST/vsformer_default.safetensors.tmp"
  mv "$DST/vsformer_default.safetensors.tmp" "$DST/vsformer_default.safetensors"
fi
STEP=$(tail -1 "$RUN/log.csv" | cut -d, -f1)
for i in 1 2 3 4 5; do
  if git add $DST/train_state/state.pt $DST/train_state/log.csv $DST/train_state/snapshot.sh \
       $(test -f $DST/train_state/val.csv && echo $DST/train_state/val.csv) \
       $(test -f $DST/vsformer_default.safetensors && echo $DST/vsformer_default.safetensors) &&
     git commit -q -m "weights: training snapshot at step $STEP (best weights + resumable state)" \
       -- $DST/train_state $(test -f $DST/vsformer_default.safetensors && echo $DST/vsformer_default.safetensors); then
    break
  fi
  sleep 2
done
git log --oneline -1
