#!/usr/bin/env bash
# depth_server is the serving core and the gRPC layer only: neither the trainer (core/train, with its
# c10d Gloo process group) nor the evaluator is linked into it (the losses are: online adaptation's
# objective, through core/adapt). Checked on the link line (no such library) and on the binary's
# symbols (none of theirs, defined or referenced).
# Usage: tests/server/link_check.sh BUILD_DIR
set -euo pipefail
build=$1
link="$build/server/CMakeFiles/depth_server.dir/link.txt"
binary="$build/server/depth_server"
[ -f "$link" ] && [ -x "$binary" ] || { echo "link_check: $link or $binary missing (build depth_server)"; exit 1; }
fail=0
for lib in libdepth_train_lib.a libdepth_eval_lib.a; do
  if grep -q "$lib" "$link"; then echo "link_check: FAIL: depth_server links $lib"; fail=1; fi
done
symbols=$(nm -C "$binary" | grep -cE 'depth::(Trainer|DistributedGroup|DepthPredictor|MedianDepthBaseline|EvaluateSequence)|c10d::ProcessGroupGloo' || true)
if [ "$symbols" -ne 0 ]; then
  echo "link_check: FAIL: depth_server holds $symbols symbols of the trainer, Gloo or the evaluator:"
  nm -C "$binary" | grep -E 'depth::(Trainer|DistributedGroup|DepthPredictor|MedianDepthBaseline|EvaluateSequence)|c10d::ProcessGroupGloo' | head -5
  fail=1
fi
# The check itself can fail: the trainer binary does hold them.
if [ "$(nm -C "$build/tools/depth_trainer" | grep -cE 'depth::Trainer|c10d::ProcessGroupGloo' || true)" -eq 0 ]; then
  echo "link_check: FAIL: depth_trainer shows no trainer symbols either: the pattern checks nothing"
  fail=1
fi
[ "$fail" -eq 0 ] && echo "link_check: PASS: depth_server links neither the trainer nor Gloo (libraries: $(grep -o 'libdepth_[a-z]*_lib.a' "$link" | sort -u | tr '\n' ' '))"
exit "$fail"
