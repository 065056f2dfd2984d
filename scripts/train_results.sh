#!/usr/bin/env bash
# Trains the six models of docs/RESULTS.md (3 settings x image-based/recurrent, configs/*.textproto)
# and evaluates each pair on held-out synthetic sequences and the shared KITTI drive.
# Usage: scripts/train_results.sh [setting ...]   (settings: supervised selfsup completion)
set -euo pipefail
cd "$(dirname "$0")/.."
BUILD=${BUILD:-build}
DRIVE=${DRIVE:-../shared/data/kitti_raw/2011_09_26/2011_09_26_drive_sfnd_sync}
settings=("$@")
[ ${#settings[@]} -eq 0 ] && settings=(supervised selfsup completion)
mkdir -p out/train out/eval
for s in "${settings[@]}"; do
  for v in recurrent image; do
    if [ ! -f "out/train/${s}_${v}/final.ckpt" ]; then
      /usr/bin/time -f "%e s wall" "$BUILD/tools/depth_trainer" --config="configs/${s}_${v}.textproto" \
        2>&1 | tr '\r' '\n' | grep -v '^\[stage' | tee "out/train/${s}_${v}.log"
    fi
  done
  extra=()
  [ "$s" = selfsup ] && extra=(--median_scaling=both)
  "$BUILD/tools/depth_eval" --checkpoints="out/train/${s}_image/final.ckpt,out/train/${s}_recurrent/final.ckpt" \
    --labels="${s} image-based,${s} recurrent" --synthetic_seeds=901,902 --synthetic_frames=60 \
    --kitti_drive="$DRIVE" --out_dir="out/eval/${s}" --threads=2 "${extra[@]}" 2>/dev/null | tee "out/eval/${s}.txt"
done
