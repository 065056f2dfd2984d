#!/usr/bin/env bash
# The README cannot rot: every ```sh block of README.md runs, in order, as written, from a scratch
# folder that looks like the repository (its entries linked, `build` linked to the build folder,
# `out/` its own), and must succeed; the ```cpp block must be client/examples/stream_video.cc
# exactly; the README stays short and every file it names exists.
# Usage: readme_test.sh BUILD_DIR SOURCE_DIR
set -euo pipefail
build=$(realpath "$1")
src=$(realpath "$2")
readme="$src/README.md"

fail() { echo "readme_test: FAIL: $*" >&2; exit 1; }

lines=$(wc -l < "$readme")
[ "$lines" -le 150 ] || fail "README.md has $lines lines (at most 150: details belong in docs/)"

# Files and folders the README names (docs, images, sources, configs) exist.
for path in $(grep -oP '(?<![\w/.])(docs|client|configs|deploy|demo|core|proto|scripts|tests|tools|server)/[A-Za-z0-9_./-]+' "$readme" | sed 's/[.,:)]*$//' | sort -u); do
  [ -e "$src/$path" ] || fail "README.md names $path, which does not exist"
done

# The C++ example is the file the build compiles.
example=$(awk '/^```cpp$/{on=1; next} /^```$/{on=0} on' "$readme")
[ -n "$example" ] || fail "no \`\`\`cpp block in README.md"
diff <(printf '%s\n' "$example") "$src/client/examples/stream_video.cc" >/dev/null ||
  fail "the README's C++ example differs from client/examples/stream_video.cc"

# The commands use the config's fixed ports: say so plainly when something else holds them.
for port in 50051 9090; do
  if (exec 3<>"/dev/tcp/127.0.0.1/$port") 2>/dev/null; then
    fail "port $port on 127.0.0.1 is in use; the README's commands need it free"
  fi
done

readme_scratch=$(mktemp -d "${TMPDIR:-/tmp}/readme_test.XXXXXX")
# Only the folder mktemp made above (its links are removed, not what they point to).
remove_scratch() {
  case "$readme_scratch" in
    */readme_test.??????) rm -rf -- "$readme_scratch" ;;
  esac
}
trap remove_scratch EXIT
for entry in "$src"/* "$src"/.clang-format; do
  name=$(basename "$entry")
  case "$name" in build|out) continue ;; esac
  [ -e "$entry" ] && ln -s "$entry" "$readme_scratch/$name"
done
ln -s "$build" "$readme_scratch/build"

blocks=$(awk '/^```sh$/{on=1; n++; next} /^```$/{on=0} END{print n+0}' "$readme")
[ "$blocks" -gt 0 ] || fail "no \`\`\`sh block in README.md"
for ((b = 1; b <= blocks; ++b)); do
  awk -v want="$b" '/^```sh$/{on=1; n++; next} /^```$/{on=0} on && n==want' "$readme" > "$readme_scratch/block_$b.sh"
  echo "readme_test: block $b of $blocks:"
  sed 's/^/  | /' "$readme_scratch/block_$b.sh"
  # `wait`: a server the block started in the background and then stopped has exited.
  rc=0
  (cd "$readme_scratch" && timeout 900 bash -euo pipefail -c "$(cat "block_$b.sh"); wait") > "$readme_scratch/block_$b.log" 2>&1 || rc=$?
  if [ "$rc" -ne 0 ]; then
    tail -n 40 "$readme_scratch/block_$b.log" >&2
    fail "block $b exited with $rc"
  fi
  tail -n 5 "$readme_scratch/block_$b.log" | sed 's/^/  > /'
done

# What the blocks promise to write.
[ -f "$readme_scratch/out/demo/selfsup/depth_video.avi" ] || fail "make demo wrote no out/demo/selfsup/depth_video.avi"
[ -f "$readme_scratch/out/client/frames.csv" ] || fail "depth_client stream wrote no out/client/frames.csv"
[ -n "$(ls -A "$readme_scratch/out/py_depth" 2>/dev/null)" ] || fail "the Python example wrote nothing in out/py_depth"
echo "readme_test: PASS ($blocks blocks, README.md $lines lines)"
