#!/usr/bin/env bash
# The Python example client against a spawned depth_server with an untrained tiny model.
# Args: BUILD_DIR SOURCE_DIR [SHARED_DATA_DIR]
set -euo pipefail
build=$1 src=$2 shared=${3:-${DEPTH_SHARED_DATA:-$2/../shared/data}}
# exit 77 = skipped (ctest SKIP_RETURN_CODE): its video is the shared data's.
[ -f "$shared/video/solidWhiteRight.mp4" ] || { echo "python_client_test: skipped: shared data missing ($shared/video)"; exit 77; }
tmp=$(mktemp -d)
server=""
trap '[ -n "$server" ] && kill $server 2>/dev/null; rm -rf "$tmp"' EXIT
mkdir -p "$tmp/models"
"$build/tools/depth_model_info" --setting=self_supervised --variant=recurrent --height=64 --width=96 --hidden=8 \
  --write_initialised="$tmp/models/tiny.ckpt" > /dev/null
"$build/tools/depth_data" render --out="$tmp/syn" --count=1 --frames=5 --width=192 --height=64 --lidar=false > /dev/null
"$build/server/depth_server" --model_dir="$tmp/models" --listen=127.0.0.1:0 --threads=2 > "$tmp/server.log" 2>&1 &
server=$!
for _ in $(seq 100); do
  port=$(sed -n 's/.*listening on port \([0-9]*\).*/\1/p' "$tmp/server.log")
  [ -n "$port" ] && break
  sleep 0.1
done
[ -n "$port" ] || { echo "server did not start:"; cat "$tmp/server.log"; exit 1; }
PYTHONPATH="$build/python" /usr/bin/python3 "$src/client/python/stream_depth.py" --server="127.0.0.1:$port" \
  --input="$tmp/syn/synthetic/synthetic_drive_seed0001_sync/image_02/data" --out="$tmp/depth"
n=$(ls "$tmp/depth" | wc -l)
[ "$n" -eq 5 ] || { echo "expected 5 depth PNGs from the folder, got $n"; exit 1; }
# A video file: the real dashcam clip, first 12 frames, one depth PNG each.
PYTHONPATH="$build/python" /usr/bin/python3 "$src/client/python/stream_depth.py" --server="127.0.0.1:$port" \
  --input="$shared/video/solidWhiteRight.mp4" --max_frames=12 --out="$tmp/video_depth"
nv=$(ls "$tmp/video_depth"/*.png | wc -l)
[ "$nv" -eq 12 ] || { echo "expected 12 depth PNGs from the video, got $nv"; exit 1; }
/usr/bin/python3 - "$tmp/video_depth/000011.png" <<'PY'
import sys, cv2
d = cv2.imread(sys.argv[1], cv2.IMREAD_ANYDEPTH)
assert d is not None and d.dtype.name == "uint16" and d.shape == (540, 960), (None if d is None else (d.dtype, d.shape))
assert (d > 0).mean() > 0.5, "depth PNG is mostly invalid"
PY
# Bad input is reported, not a crash.
if PYTHONPATH="$build/python" /usr/bin/python3 "$src/client/python/stream_depth.py" --server="127.0.0.1:$port" \
  --input=/nonexistent --out="$tmp/x" 2> "$tmp/err.txt"; then echo "expected a usage error"; exit 1; fi
grep -q "neither a video file nor a directory" "$tmp/err.txt"
echo "not a video" > "$tmp/fake.mp4"
if PYTHONPATH="$build/python" /usr/bin/python3 "$src/client/python/stream_depth.py" --server="127.0.0.1:$port" \
  --input="$tmp/fake.mp4" --out="$tmp/x" 2> "$tmp/err.txt"; then echo "expected a usage error"; exit 1; fi
grep -q "cannot read it as a video" "$tmp/err.txt"
echo "python client: OK ($n folder frames, $nv video frames)"
