#!/usr/bin/env bash
# make fuzz: builds the libFuzzer targets of tests/fuzz with clang-14 (ASan + UBSan, coverage-guided)
# in build-fuzz/ and runs each for FUZZ_SECONDS (default 60) from the seeds in
# tests/fuzz/corpus/<target>. New inputs go to build-fuzz/corpus/<target> (the seeds stay as they
# are), crashes to build-fuzz/artifacts/. `make fuzz` runs all five for a minute each by default;
# `make test` runs all five for 10 s each (ctest fuzz_smoke, FUZZ_BUILD=build/asan: the folder of
# ctest asan_suite, whose libraries they link, already built).
#   scripts/fuzz.sh [target ...]     default: all five
set -euo pipefail
cd "$(dirname "$0")/.."
FUZZ_BUILD=${FUZZ_BUILD:-build-fuzz}
SECONDS_PER_TARGET=${FUZZ_SECONDS:-60}
targets=("$@")
[ ${#targets[@]} -eq 0 ] &&
  targets=(fuzz_image_decode fuzz_sparse_decode fuzz_stream_request fuzz_checkpoint_parse fuzz_snapshot_import)
# Configured as `scripts/sanitize.sh address` configures its folder (our libraries with ASan + UBSan),
# so one folder can serve both; a target builds only the libraries it links.
bash scripts/sanitize.sh --configure address "$FUZZ_BUILD"
cmake --build "$FUZZ_BUILD" -j "$(nproc)" --target "${targets[@]}"
mkdir -p "$FUZZ_BUILD/artifacts"
status=0
for t in "${targets[@]}"; do
  mkdir -p "$FUZZ_BUILD/corpus/$t"
  echo "fuzz: $t for ${SECONDS_PER_TARGET} s"
  # -rss_limit_mb bounds what one input may cost; -timeout flags an input that takes over 10 s.
  if ! "$FUZZ_BUILD/tests/fuzz/$t" -max_total_time="$SECONDS_PER_TARGET" -rss_limit_mb=2048 -timeout=10 \
      -print_final_stats=1 -artifact_prefix="$FUZZ_BUILD/artifacts/$t-" \
      "$FUZZ_BUILD/corpus/$t" "tests/fuzz/corpus/$t" 2> "$FUZZ_BUILD/$t.log"; then
    echo "fuzz: $t FAILED (see $FUZZ_BUILD/$t.log and $FUZZ_BUILD/artifacts/)" >&2
    status=1
  fi
  grep -E "stat::number_of_executed_units|stat::peak_rss_mb|cov: " "$FUZZ_BUILD/$t.log" | tail -3
done
exit $status
