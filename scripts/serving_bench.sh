#!/usr/bin/env bash
# Serving benchmark: a real depth_server on loopback with the shipped models, then
# `depth_client bench` with 1, 4, 8, 16 and 64 concurrent sessions of the dashcam clip's frames (JPEG),
# once batched (max_batch 8) and once with max_batch 1. Prints frames/s, round trip p50/p95/p99 and
# the server's own breakdown per run.
#   scripts/serving_bench.sh [FRAMES=40] [SESSIONS="1 4 8 16 64"] [BATCHES="8 1"] [PRECISION=auto]
#                            [JPEG_DECODE=reduced|full (the server's full_size_jpeg_decode)]
set -euo pipefail
cd "$(dirname "$0")/.."
BUILD=${BUILD:-build}
FRAMES=${FRAMES:-40}
SESSIONS=${SESSIONS:-"1 4 8 16 64"}
BATCHES=${BATCHES:-"8 1"}
PRECISION=${PRECISION:-auto}
JPEG_DECODE=${JPEG_DECODE:-reduced}
CLIP=${CLIP:-../shared/data/video/solidWhiteRight.mp4}
[ -f "$CLIP" ] || { echo "serving_bench: no clip at $CLIP (CLIP=...)"; exit 2; }
bench_dir=$(mktemp -d /tmp/serving_bench.XXXXXX)
server=""
# Removes only what this script put in the directory mktemp made (its config, each server's log and
# state folder), then the directory itself if it is empty.
cleanup() {
  [ -z "$server" ] || { kill -TERM "$server" 2>/dev/null || true; wait "$server" 2>/dev/null || true; }
  rm -f "$bench_dir/server.textproto"
  for b in $BATCHES; do
    rm -f "$bench_dir/server_$b.log"
    rm -rf "$bench_dir/state_$b"
  done
  rmdir "$bench_dir" 2>/dev/null || true
}
trap cleanup EXIT
echo "serving_bench: $(date -u +%FT%TZ), $(nproc) cores, clip $CLIP, $FRAMES frames per session, JPEG decode $JPEG_DECODE"
# The deployed configuration, with room for 64 sessions of one (loopback) identity.
sed -e 's/^max_sessions: .*/max_sessions: 128/' deploy/server.textproto > "$bench_dir/server.textproto"
echo "max_sessions_per_identity: 128" >> "$bench_dir/server.textproto"
case "$JPEG_DECODE" in
  reduced) ;;
  full) echo "full_size_jpeg_decode: true" >> "$bench_dir/server.textproto" ;;
  *) echo "serving_bench: JPEG_DECODE must be reduced or full"; exit 2 ;;
esac
for batch in $BATCHES; do
  log="$bench_dir/server_$batch.log"
  "$BUILD/server/depth_server" --config="$bench_dir/server.textproto" --model_dir=deploy/models --listen=127.0.0.1:0 \
    --state_dir="$bench_dir/state_$batch" --metrics_listen=off --max_batch="$batch" --precision="$PRECISION" > "$log" 2>&1 &
  server=$!
  port=""
  for _ in $(seq 300); do
    port=$(sed -n 's/.*listening on port \([0-9]*\).*/\1/p' "$log")
    [ -n "$port" ] && break
    kill -0 "$server" 2>/dev/null || break
    sleep 0.1
  done
  [ -n "$port" ] || { echo "serving_bench: depth_server did not start:"; cat "$log"; exit 1; }
  echo "== max_batch $batch: $(grep -m1 'precision' "$log" | sed 's/^depth_server: //')"
  for n in $SESSIONS; do
    echo "-- $n sessions"
    "$BUILD/client/depth_client" bench --server="127.0.0.1:$port" --input="$CLIP" --sessions="$n" --frames="$FRAMES" \
      --model=selfsup-recurrent
  done
  kill -TERM "$server"
  wait "$server" 2>/dev/null || true
  server=""
done
