#!/bin/sh
# `vsmatch adapt` on places the weights never saw, tested on photos it never saw (issue 29 part 2,
# docs/adapt.md "On places it never saw"). Repository root:
#   sh training/adapt_unseen.sh START TAG [PLACES] [-- adapt options ...]
# START: the weights adapt starts from (trained without Strecha and dino, docs/adapt.md says how);
# TAG names the run; PLACES: "strecha dino" (the default), or some of strecha, dino, castle.
#   strecha: the 20 castle-P30 photos that are not also castle-P19's -> the 59 pairs of
#            castle-P19 and entry-P10 in ../shared/data/strecha (real ground truth)
#   dino:    views 1-24 of ../shared/data/middlebury_dino -> the pairs among views 25-48
#   castle:  frames 1-20 of ViSP's rendered castle (training/external_scenes.py's visp_castle,
#            in $EXTERNAL, default runs/external) -> the pairs among frames 21-40; it needs
#            `-- --min-inliers 30` (docs/adapt.md) and starts from the shipped weights
# Every method runs on the same SIFT-2000 NN matches at --max-size 2048. Outputs:
# runs/adapt_unseen/photos/PLACE (links), runs/adapt_unseen/TAG_PLACE (adapt's DIR),
# out/adapt_unseen/start_NAME/PLACE.json (the start weights NAME.safetensors and ratio+poselib),
# out/adapt_unseen/TAG/PLACE.json (the adapted weights); then one table of both
# (training/summarize.py, with the paired intervals of adapted - start and - ratio+poselib).
cd "$(dirname "$0")/.." || exit 1
START=${1:?start weights}
TAG=${2:?run tag}
shift 2
PLACES="strecha dino"
if [ $# -gt 0 ] && [ "$1" != "--" ]; then PLACES=$1; shift; fi
[ "${1:-}" = "--" ] && shift
export OMP_NUM_THREADS=1 OMP_WAIT_POLICY=PASSIVE
D=$(cd ../shared/data && pwd)
E=${EXTERNAL:-runs/external}
R=runs/adapt_unseen
S=out/adapt_unseen/start_$(basename "$START" .safetensors)
mkdir -p "$R/photos" "$S" "out/adapt_unseen/$TAG"

prepare() {  # PLACE -> $R/photos/PLACE and $R/PLACE_K.txt
  P="$R/photos/$1"
  test -d "$P" && return 0
  mkdir -p "$P.tmp"
  case $1 in
    strecha)
      p19=$(for g in "$D"/strecha/castle-P19/images/*.jpg; do md5sum < "$g"; done)
      for f in "$D"/strecha/castle-P30/images/*.jpg; do
        echo "$p19" | grep -qxF "$(md5sum < "$f")" || ln -s "$f" "$P.tmp/$(basename "$f")"
      done
      awk '$1 ~ /^castle-P30\// {printf "%s 0 %s\n0 %s %s\n0 0 1\n", $4, $6, $5, $7; exit}' \
        "$D/strecha/cameras.txt" > "$R/strecha_K.txt" ;;
    dino)
      for i in $(seq -w 1 24); do ln -s "$D/middlebury_dino/dino00$i.png" "$P.tmp/dino00$i.png"; done
      awk '$1 == "dino0001.png" {printf "%s 0 %s\n0 %s %s\n0 0 1\n", $4, $6, $5, $7}' \
        "$D/middlebury_dino/cameras.txt" > "$R/dino_K.txt" ;;
    castle)
      E=$(cd "$E" && pwd) || exit 1
      for i in $(seq -w 1 20); do ln -s "$E/visp_castle/Image_00$i.png" "$P.tmp/Image_00$i.png"; done
      awk '!/^#/ {printf "%s %s %s\n%s %s %s\n%s %s %s\n", $5, $6, $7, $8, $9, $10, $11, $12, $13; exit}' \
        "$E/visp_castle/pairs_gt.txt" > "$R/castle_K.txt" ;;
  esac
  mv "$P.tmp" "$P"
}

test_eval() {  # PLACE WEIGHTS METHODS OUT.json
  case $1 in
    strecha) src=strecha; filter='^(castle-P19|entry-P10)/'; name=strecha ;;
    dino) src=middlebury_dino; filter='^dino00(2[5-9]|3[0-9]|4[0-8])\.png dino00(2[5-9]|3[0-9]|4[0-8])\.png$'; name=middlebury_dino ;;
    castle) src=visp_castle; filter='^Image_00(2[1-9]|3[0-9]|40)\.png Image_00(2[1-9]|3[0-9]|40)\.png$'; name=visp_castle ;;
  esac
  root=$D/$src
  [ "$1" = castle ] && root=$E/$src
  test -f "$4/$name.json" && return 0
  vsmatch eval "$root/pairs_gt.txt" --root "$root" --pair-filter "$filter" --methods "$3" \
    --weights "$2" --max-size 2048 --cache-dir cache/features --json "$4/$name.json" -q || exit 1
}

for place in $PLACES; do
  prepare "$place"
  vsmatch adapt "$R/photos/$place" --out "$R/${TAG}_$place" --K "$R/${place}_K.txt" \
    --weights "$START" --max-size 2048 --workers 1 "$@" || exit 1
  test_eval "$place" "$START" vsformer+poselib,ratio+poselib "$S"
  test_eval "$place" "$R/${TAG}_$place/weights.safetensors" vsformer+poselib "out/adapt_unseen/$TAG"
done
python training/summarize.py "$S" "out/adapt_unseen/$TAG" \
  --paired "vsformer+poselib ($(basename "$S")),vsformer+poselib ($TAG)"
python training/summarize.py "$S" "out/adapt_unseen/$TAG" \
  --paired "ratio+poselib,vsformer+poselib ($TAG)" | grep ' - '
