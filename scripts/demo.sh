#!/usr/bin/env bash
# make demo: starts depth_server with the shipped default models (deploy/models), streams a clip
# through depth_client and writes the depth maps, a side-by-side depth video and a latency summary
# under out/demo (DEMO_OUT=dir to choose), then stops the server.
#   make demo                     the repository's real dashcam clip (demo/) through the camera-only model,
#                                 and a synthetic drive with LiDAR through the completion model
#   make demo VIDEO=clip.mp4      a video file, self-supervised model (relative depth, no LiDAR)
#   make demo KITTI=drive_dir     a KITTI raw drive, completion model with 8 LiDAR lines
# FRAMES=N limits the frames streamed (default 60).
set -euo pipefail
cd "$(dirname "$0")/.."
BUILD=${BUILD:-build}
# Not $OUT: a generic variable a user may have set for something else.
OUT=${DEMO_OUT:-out/demo}
FRAMES=${FRAMES:-60}
VIDEO=${VIDEO:-}
KITTI=${KITTI:-}
SELFSUP_MODEL=selfsup-recurrent
COMPLETION_MODEL=completion-recurrent
MODELS=${MODELS:-deploy/models}

for m in "$SELFSUP_MODEL" "$COMPLETION_MODEL"; do
  [ -f "$MODELS/$m.ckpt" ] || { echo "demo: $MODELS/$m.ckpt is missing (see deploy/models/README.md)"; exit 1; }
done
[ -z "$VIDEO" ] || [ -f "$VIDEO" ] || { echo "demo: VIDEO=$VIDEO is not a file"; exit 2; }
[ -z "$KITTI" ] || [ -d "$KITTI/image_02/data" ] || { echo "demo: KITTI=$KITTI is not a KITTI raw drive (no image_02/data)"; exit 2; }

# Only ever delete what an earlier demo wrote: the folder must be new, empty or carry our marker,
# and then only the entries this script creates are removed.
MARKER="$OUT/.depth_demo_output"
if [ -d "$OUT" ] && [ -n "$(ls -A "$OUT")" ] && [ ! -f "$MARKER" ]; then
  echo "demo: $OUT exists, is not empty and was not written by the demo; choose another DEMO_OUT"
  exit 2
fi
mkdir -p "$OUT"
for entry in clip selfsup completion video kitti server_state server.log; do
  rm -rf "${OUT:?}/$entry"
done
touch "$MARKER"
server_log="$OUT/server.log"
"$BUILD/server/depth_server" --config=deploy/server.textproto --model_dir="$MODELS" --listen=127.0.0.1:0 \
  --state_dir="$OUT/server_state" --metrics_listen=off > "$server_log" 2>&1 &
server=$!
trap 'kill -TERM $server 2>/dev/null || true; wait $server 2>/dev/null || true' EXIT
port=""
for _ in $(seq 300); do
  port=$(sed -n 's/.*listening on port \([0-9]*\).*/\1/p' "$server_log")
  [ -n "$port" ] && break
  kill -0 $server 2>/dev/null || break
  sleep 0.1
done
[ -n "$port" ] || { echo "demo: depth_server did not start:"; cat "$server_log"; exit 1; }
echo "demo: $(grep 'listening on port' "$server_log" | sed 's/^depth_server: //')"

stream() {  # name input model [extra flags]
  local name=$1 input=$2 model=$3
  shift 3
  echo "demo: streaming $input through $model -> $OUT/$name"
  "$BUILD/client/depth_client" stream --server="127.0.0.1:$port" --input="$input" --model="$model" \
    --max_frames="$FRAMES" --out="$OUT/$name" "$@"
}

if [ -n "$VIDEO" ]; then
  stream video "$VIDEO" "$SELFSUP_MODEL"
elif [ -n "$KITTI" ]; then
  stream kitti "$KITTI" "$COMPLETION_MODEL" --sparse=lines:8
else
  # Real video of a camera the models never saw, with its (guessed) camera: the server maps it into
  # the model's own camera instead of squashing it.
  stream selfsup demo/solid_white_right_tail.mp4 "$SELFSUP_MODEL" --camera=configs/cameras/solid_white_right.textproto
  echo "demo: rendering a synthetic drive with LiDAR ($FRAMES frames, 640x192, seed 4242) -> $OUT/clip"
  "$BUILD/tools/depth_data" render --out="$OUT/clip" --count=1 --frames="$FRAMES" --width=640 --height=192 \
    --seed=4242 > /dev/null
  drive=$(ls -d "$OUT"/clip/*/*_sync | head -1)
  stream completion "$drive" "$COMPLETION_MODEL" --sparse=lines:8
fi

kill -TERM $server
wait $server 2>/dev/null || true
trap - EXIT
echo "demo: server stopped. Outputs:"
for d in "$OUT"/*/; do
  if [ -f "$d/depth_video.avi" ]; then
    echo "  $d: depth/*.png ($(ls "$d/depth" | wc -l) KITTI uint16 PNGs), depth_video.avi, frames.csv"
  fi
done
