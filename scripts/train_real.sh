#!/usr/bin/env bash
# Trains the real-data models of docs/RESULTS.md "Real frames" (configs/real/*.textproto: KITTI drive
# 0005 + synthetic scenes, validated on drive 0009), one after another, resuming any run that was
# interrupted (out/train/real/<name>/last.ckpt) and skipping finished ones (final.ckpt).
# Usage: scripts/train_real.sh [name ...]   (default: the shipped models' runs, in the order below)
set -euo pipefail
cd "$(dirname "$0")/.."
BUILD=${BUILD:-build}
names=("$@")
[ ${#names[@]} -eq 0 ] && names=(selfsup_recurrent_contraction_e1 completion_recurrent_640_scattered
                                 selfsup_recurrent_allvideo supervised_recurrent_allvideo_ft)
mkdir -p out/train/real
for n in "${names[@]}"; do
  dir="out/train/real/$n"
  [ -f "$dir/final.ckpt" ] && { echo "train_real: $n already finished ($dir/final.ckpt)"; continue; }
  resume=()
  [ -f "$dir/last.ckpt" ] && resume=(--resume="$dir/last.ckpt")
  echo "train_real: $n started $(date -u +%FT%TZ) ${resume[*]}" | tee -a out/train/real/runs.log
  start=$(date +%s)
  "$BUILD/tools/depth_trainer" --config="configs/real/$n.textproto" "${resume[@]}" >> "out/train/real/$n.log" 2>&1
  echo "train_real: $n finished $(date -u +%FT%TZ) after $(( $(date +%s) - start )) s" | tee -a out/train/real/runs.log
done
