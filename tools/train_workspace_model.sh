#!/usr/bin/env bash
# Reproduces models/workspace-mae-s (see its MODEL_CARD.md): renders the plain workspace train,
# validation and test sets, trains the MAE, tunes the localization thresholds on the validation
# set and measures class-agnostic COCO AP on the test set. Every step resumes: rerun after an
# interruption and finished work is skipped (renders) or continued (training, --resume).
#
#   tools/train_workspace_model.sh [WORK_DIR]      (default build/workspace-mae-s-run)
#
# Needs tools/fetch_data.sh to have run and `cmake --build --preset release`. Takes a few hours
# on 2 cores; EPOCHS (first schedule, 40), EPOCHS2 and EPOCHS3 (the continuations, 70 and 100),
# GAP_STAGES (the fine-tunes with the boundary gap, gap:epochs:seed[:options] each, default
# "2:20:1 3:20:2 4:20:3 5:20:4 5:20:6:d3 5:20:8:z"; empty skips them), PRESET and VARIANT can be
# overridden from the environment.
set -euo pipefail
cd "$(dirname "$0")/.."
work=${1:-build/workspace-mae-s-run}
epochs=${EPOCHS:-40}
epochs2=${EPOCHS2:-70}
epochs3=${EPOCHS3:-100}
gap_stages=${GAP_STAGES-2:20:1 3:20:2 4:20:3 5:20:4 5:20:6:d3 5:20:8:z}
preset=${PRESET:-s}
variant=${VARIANT:-plain}
bin=build/release/bin
mkdir -p "$work"

echo "== render: train (1536 clean frames at 640x480), val (300 scenes), test (200 scenes)"
$bin/anomnovic-train workspace --split train --count 1536 --seed 1 --resolution 640x480 \
  --variant "$variant" --out "$work/train" --threads 2
$bin/anomnovic-train workspace --split test --count 300 --seed 11 --variant "$variant" \
  --out "$work/val" --threads 2
$bin/anomnovic-train workspace --split test --count 200 --seed 3 --variant "$variant" \
  --out "$work/test" --threads 2

echo "== train (libtorch; OpenBLAS settings as in docs/training.md)"
# Three schedules, as the shipped model was trained (its MODEL_CARD.md): EPOCHS epochs, then a
# warm restart of the cosine continued to EPOCHS2 epochs, then resumed on an EPOCHS3-epoch
# schedule. A finished stage only re-exports the model.
train() {
  local resume=()
  [ -f "$work/mae/checkpoint/state.json" ] && resume=(--resume)
  env -u OPENBLAS_CORETYPE -u OPENBLAS_L2_SIZE OMP_WAIT_POLICY=PASSIVE OPENBLAS_NUM_THREADS=2 \
    $bin/anomnovic-train mae --train "$work/train" --out "$work/mae" --preset "$preset" \
    --epochs "$1" --warmup-epochs 3 --batch 32 --blr 4e-3 --seed 1 --threads 2 "${resume[@]}"
}
done_epochs=0
if [ -f "$work/mae/checkpoint/state.json" ]; then
  done_epochs=$(sed -n 's/^ *"epochs_done": *\([0-9]*\).*/\1/p' "$work/mae/checkpoint/state.json")
fi
[ "$done_epochs" -lt "$epochs" ] && train "$epochs"
[ "$done_epochs" -lt "$epochs2" ] && [ "$epochs2" -gt "$epochs" ] && train "$epochs2"
[ "$epochs3" -gt "$epochs2" ] && train "$epochs3"
# Then fine-tunes, each from the previous weights with a fresh optimizer and schedule, the anomaly
# target separating touching objects by a gap (--boundary-px; docs/training.md). GAP_STAGES lists
# them as gap:epochs:seed[:options], in order; options, comma-separated: dN grows the decoder to N
# blocks from this stage on (--dec-depth N --init-grow: the new blocks start as the identity), z
# trains for the 2x-zoomed window ensemble (crops down to a quarter of the frame, pasted objects
# up to 96 px, the train images cached at 640x480).
model="$work/mae/model"
stage=0
depth=()
for spec in $gap_stages; do
  IFS=: read -r gap gep gseed gopts <<<"$spec"
  if [ -z "$gseed" ]; then
    echo "train_workspace_model.sh: GAP_STAGES entry '$spec': expected gap:epochs:seed[:options]" >&2
    exit 2
  fi
  extra=()
  IFS=, read -r -a words <<<"$gopts"
  for w in "${words[@]}"; do
    case "$w" in
      d[0-9]*) depth=(--dec-depth "${w#d}") extra+=(--init-grow) ;;
      z) extra+=(--crop-area-min 0.25 --paste-size-max 96 --cache-size 640x480) ;;
      *)
        echo "train_workspace_model.sh: GAP_STAGES entry '$spec': unknown option '$w' (dN, z)" >&2
        exit 2
        ;;
    esac
  done
  stage=$((stage + 1))
  out="$work/mae-gap$stage"
  resume=()
  [ -f "$out/checkpoint/state.json" ] && resume=(--resume)
  env -u OPENBLAS_CORETYPE -u OPENBLAS_L2_SIZE OMP_WAIT_POLICY=PASSIVE OPENBLAS_NUM_THREADS=2 \
    $bin/anomnovic-train mae --train "$work/train" --out "$out" --preset "$preset" \
    --epochs "$gep" --warmup-epochs 1 --batch 32 --blr 1.6e-3 --seed "$gseed" --threads 2 \
    --init-weights "$model" --boundary-px "$gap" "${depth[@]}" "${extra[@]}" "${resume[@]}"
  model="$out/model"
done

echo "== tune the localization thresholds on the validation set"
# localize.json: the MAE window ensemble (2 x 2 sub-patch shifts on a 2x zoomed map, 16 MAE
# passes a frame; docs/localization.md; zoom 2 needs the z stage's crops, weights trained only on
# the default crops do better at --zoom 1.41); localize-plain.json: one MAE pass, for tight latency.
# Each ends with the learned box score (step 11), kept if it wins in 2-fold cross-validation, then
# the threshold variants, the pool trees, the box refinement and the learned ranking (step 12),
# each chosen or kept by the same cross-validation.
$bin/anomnovic-train localize --mae "$model" --set "$work/val" --shifts 2 --zoom 2 \
  --passes 3 --out "$model/localize.json" --report "$work/localize_report.json" \
  --threads 2
$bin/anomnovic-train localize --mae "$model" --set "$work/val" --shifts 1 --zoom 1 \
  --passes 3 --out "$model/localize-plain.json" \
  --report "$work/localize_plain_report.json" --threads 2

echo "== evaluate on the test set"
$bin/anomnovic detect --mae "$model" --images "$work/test/images" \
  --out "$work/test_dets.json" --threads 2
$bin/anomnovic eval --gt "$work/test/gt.json" --dets "$work/test_dets.json" --class-agnostic \
  --json "$work/test_eval.json" --plots "$work/test_plots"
echo "model: $model (copy config.json, model.safetensors, localize.json, localize-plain.json to models/)"
