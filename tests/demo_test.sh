#!/usr/bin/env bash
# `make demo` end to end on a short clip, with the shipped models in deploy/models: both streams
# write one depth PNG per frame and a side-by-side video with as many frames.
# Args: BUILD_DIR SOURCE_DIR
set -euo pipefail
build=$(cd "$1" && pwd) src=$2
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
cd "$src"
BUILD="$build" DEMO_OUT="$tmp/demo" FRAMES=6 bash scripts/demo.sh > "$tmp/demo.log" 2>&1 || { cat "$tmp/demo.log"; exit 1; }
for s in selfsup completion; do
  n=$(ls "$tmp/demo/$s/depth"/*.png | wc -l)
  [ "$n" -eq 6 ] || { echo "$s: expected 6 depth PNGs, got $n"; cat "$tmp/demo.log"; exit 1; }
  /usr/bin/python3 - "$tmp/demo/$s/depth_video.avi" <<'PY'
import sys, cv2
cap = cv2.VideoCapture(sys.argv[1])
n = 0
while cap.read()[0]:
    n += 1
assert n == 6, f"{sys.argv[1]}: {n} frames, expected 6"
PY
done
grep -q "server stopped" "$tmp/demo.log"
# The completion model's depth is metric: the median of its PNGs lies in a street's range.
/usr/bin/python3 - "$tmp/demo/completion/depth" <<'PY'
import sys, os, cv2, numpy as np
d = cv2.imread(os.path.join(sys.argv[1], sorted(os.listdir(sys.argv[1]))[-1]), cv2.IMREAD_ANYDEPTH).astype(np.float32) / 256
med = float(np.median(d[d > 0]))
assert 2.0 < med < 60.0, f"median depth {med:.2f} m"
print(f"completion median depth {med:.1f} m")
PY
# A folder the demo did not write is refused and left as it was (OUT in the environment is ignored).
mkdir -p "$tmp/user"
echo keep > "$tmp/user/precious.txt"
if OUT="$tmp/demo" DEMO_OUT="$tmp/user" BUILD="$build" FRAMES=1 bash scripts/demo.sh > "$tmp/refused.log" 2>&1; then
  echo "demo overwrote a folder it did not create"; exit 1
fi
grep -q "was not written by the demo" "$tmp/refused.log"
[ "$(cat "$tmp/user/precious.txt")" = keep ]
echo "demo: OK"
