#!/usr/bin/env bash
# Turns the trained recurrent self-supervised and completion models (scripts/train_results.sh, configs
# configs/{selfsup,completion}_recurrent.textproto) into the shipped serving checkpoints
# deploy/models/<name>.ckpt: depth network only, int8 storage (docs/RESULTS.md has the measured cost).
# Usage: scripts/ship_models.sh [VERSION]   (default: the date of the training checkpoint)
set -euo pipefail
cd "$(dirname "$0")/.."
BUILD=${BUILD:-build}
mkdir -p deploy/models
for pair in selfsup_recurrent:selfsup-recurrent completion_recurrent:completion-recurrent; do
  run=${pair%%:*} name=${pair##*:}
  ckpt="out/train/$run/final.ckpt"
  [ -f "$ckpt" ] || { echo "ship_models: $ckpt is missing: run scripts/train_results.sh first"; exit 1; }
  version=${1:-$(date -u -r "$ckpt" +%Y-%m-%d)}
  "$BUILD/tools/depth_model_info" --checkpoint="$ckpt" --export_serving="deploy/models/$name.ckpt" --precision=int8 \
    --model_version="$name-$version" | head -1
done
ls -l deploy/models/*.ckpt
