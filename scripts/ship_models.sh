#!/usr/bin/env bash
# Turns trained checkpoints into the shipped serving checkpoints deploy/models/<name>.ckpt: depth
# network only, int8 storage (docs/RESULTS.md has the measured cost). Which run ships is decided by
# the rule in docs/RESULTS.md ("Real frames: rules fixed before the runs").
# Usage: scripts/ship_models.sh NAME=CHECKPOINT [NAME=CHECKPOINT ...]
#   e.g. scripts/ship_models.sh completion-recurrent=out/train/real/completion_recurrent/final.ckpt
# The model version is NAME-<date and UTC time of the checkpoint> (two runs of one day ship as two
# versions: a session keeps the version it opened on, and its state is only valid for those weights).
set -euo pipefail
cd "$(dirname "$0")/.."
BUILD=${BUILD:-build}
[ $# -gt 0 ] || { echo "usage: scripts/ship_models.sh NAME=CHECKPOINT ..."; exit 2; }
mkdir -p deploy/models
for pair in "$@"; do
  name=${pair%%=*} ckpt=${pair#*=}
  [ -n "$name" ] && [ "$name" != "$pair" ] || { echo "ship_models: '$pair' is not NAME=CHECKPOINT"; exit 2; }
  [ -f "$ckpt" ] || { echo "ship_models: $ckpt is missing"; exit 1; }
  version=$(date -u -r "$ckpt" +%Y-%m-%dT%H%MZ)
  "$BUILD/tools/depth_model_info" --checkpoint="$ckpt" --export_serving="deploy/models/$name.ckpt" --precision=int8 \
    --model_version="$name-$version" | head -1
done
ls -l deploy/models/*.ckpt
