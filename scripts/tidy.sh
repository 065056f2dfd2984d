#!/usr/bin/env bash
# clang-tidy-14 with the top-level .clang-tidy over the given files (default: core/serving and
# server/), using BUILD_DIR/compile_commands.json. Prints the findings; exit 1 if there are any.
#   scripts/tidy.sh BUILD_DIR [file.cc ...]
set -euo pipefail
cd "$(dirname "$0")/.."
build=${1:?usage: scripts/tidy.sh BUILD_DIR [file.cc ...]}
shift
files=("$@")
[ ${#files[@]} -eq 0 ] && mapfile -t files < <(git ls-files 'core/serving/*.cc' 'server/*.cc')
status=0
for f in "${files[@]}"; do
  echo "tidy: $f"
  # compile_commands.json has no -std (GCC 12 defaults to C++17; clang 14 does not).
  out=$(clang-tidy-14 -p "$build" --quiet --extra-arg=-std=c++17 "$f" 2>/dev/null | grep -E "^/.*(warning|error):" || true)
  if [ -n "$out" ]; then
    echo "$out"
    status=1
  fi
done
exit $status
