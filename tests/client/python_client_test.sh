#!/usr/bin/env bash
# The Python example client against a spawned depth_server with an untrained tiny model.
# Args: BUILD_DIR SOURCE_DIR
set -euo pipefail
build=$1 src=$2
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
PYTHONPATH="$build/python" /usr/bin/python3 "$src/client/python/stream_frames.py" --server="127.0.0.1:$port" \
  --input="$tmp/syn/synthetic/synthetic_drive_seed0001_sync/image_02/data" --out="$tmp/depth"
n=$(ls "$tmp/depth" | wc -l)
[ "$n" -eq 5 ] || { echo "expected 5 depth PNGs, got $n"; exit 1; }
# Bad input is reported, not a crash.
if PYTHONPATH="$build/python" /usr/bin/python3 "$src/client/python/stream_frames.py" --server="127.0.0.1:$port" \
  --input=/nonexistent --out="$tmp/x" 2> "$tmp/err.txt"; then echo "expected a usage error"; exit 1; fi
grep -q "is not a directory" "$tmp/err.txt"
echo "python client: OK ($n frames)"
