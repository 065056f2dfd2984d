#!/usr/bin/env bash
# The completion models of docs/RESULTS.md under different sparse inputs on a held-out synthetic
# sequence: rand-N for N in 100..2000 and L lines for L in 4..64.
set -euo pipefail
cd "$(dirname "$0")/.."
BUILD=${BUILD:-build}
mkdir -p out/eval/sweep
for p in rand100 rand200 rand500 rand1000 rand2000 lines4 lines8 lines16 lines32 lines64; do
  "$BUILD/tools/depth_eval" --checkpoints=out/train/completion_image/final.ckpt,out/train/completion_recurrent/final.ckpt \
    --labels="completion image-based,completion recurrent" --synthetic_seeds=901 --synthetic_frames=60 \
    --sparse="$p" --threads=2 2>/dev/null | grep -E "all|held-out" | sed "s/^/$p  /" | tee -a out/eval/sweep/sweep.txt
done
