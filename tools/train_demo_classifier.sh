#!/usr/bin/env bash
# Reproduces models/demo-classifier-s (see its MODEL_CARD.md): writes the WordNet guide noun list,
# trains the classifier (tower + NOVIC decoder) on augmented object crops and measures top-1 /
# top-5 through the runtime Classifier. Training resumes: rerun after an interruption and it
# continues from the last epoch's checkpoint (--resume).
#
#   tools/train_demo_classifier.sh [WORK_DIR]      (default build/demo-classifier-s-run)
#
# Needs tools/fetch_data.sh (data/objects), Debian wordnet-base (tools/install-deps.sh) and
# `cmake --build --preset release` with libtorch. BIN, EPOCHS, TIME_LIMIT (minutes, 0 = none) and
# MAX_STEPS (stop after that many steps of this run, at an epoch end if a multiple of 64; 0 = none)
# can be overridden from the environment.
set -euo pipefail
cd "$(dirname "$0")/.."
work=${1:-build/demo-classifier-s-run}
bin=${BIN:-build/release/bin}
epochs=${EPOCHS:-36}
max_steps=${MAX_STEPS:-0}
time_limit=${TIME_LIMIT:-0}
mkdir -p "$work"

echo "== guide nouns (WordNet 3.0: artifact#1, food#1, food#2 hyponyms, sense-tagged lemmas)"
python3 tools/make_noun_list.py --wordnet-dir /usr/share/wordnet --out "$work/wordnet_nouns.txt"

echo "== train (libtorch; OpenBLAS settings as in docs/training.md)"
resume=()
[ -f "$work/train/checkpoint/state.json" ] && resume=(--resume)
env -u OPENBLAS_CORETYPE -u OPENBLAS_L2_SIZE OMP_WAIT_POLICY=PASSIVE OPENBLAS_NUM_THREADS=2 \
  $bin/anomnovic-train classifier --data data --out "$work/train" \
  --nouns "$work/wordnet_nouns.txt" --image-size 64 --patch-size 8 --width 160 --layers 4 \
  --head-width 32 --embed-dim 128 --dec-hidden 128 --dec-heads 4 --dec-layers 2 \
  --dec-feedfwd 256 --prefix-len 2 --epochs "$epochs" --samples-per-epoch 4096 --batch 64 \
  --lr 1e-3 --seed 1 --threads 2 --time-limit "$time_limit" --max-steps "$max_steps" \
  "${resume[@]}"

echo "== evaluate through the runtime Classifier (prompt-free, beam 10, mode p)"
$bin/anomnovic-train classifier-eval --model "$work/train/model" --data data \
  --out "$work/eval.json" --beam 10 --augment-per-image 2 --seed 12345
