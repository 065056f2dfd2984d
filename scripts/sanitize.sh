#!/usr/bin/env bash
# Our code under a sanitizer: builds the test suite with clang-14 and
#   address: AddressSanitizer + UndefinedBehaviorSanitizer (any UB report fails), in build-asan/
#   thread:  ThreadSanitizer, in build-tsan/
# and runs the tests chosen for it (below). LibTorch, gRPC, protobuf, OpenCV and abseil are
# Debian's, not instrumented: ASan still catches our out-of-bounds and use-after-free, TSan sees our
# threads' accesses; abseil's mutexes get their happens-before edges from tests/sanitizer/
# tsan_absl_sync.cc (suppressions and why: tests/sanitizer/). `make sanitize` runs both, whole;
# `make test` runs both too (ctest asan_suite, SANITIZE_BUILD=build/asan, whose folder the five fuzz
# targets of ctest fuzz_smoke then share; ctest tsan_serving, SANITIZE_QUICK=1,
# SANITIZE_BUILD=build/tsan).
#   scripts/sanitize.sh address|thread [test ...]      default tests: the lists below
#   SANITIZE_QUICK=1 (thread only): the server and client tests run only their concurrency cases
#   (streams, resume, drain, reload, eviction), as CI does.
#   The tests run in two lanes (2 cores), split by their times (the lists below).
#   scripts/sanitize.sh --configure address|thread DIR  (configure only; scripts/fuzz.sh uses it)
set -euo pipefail
cd "$(dirname "$0")/.."

configure() {  # kind dir
  # A folder configured before (for this sanitizer, with the fuzz targets where they belong) is kept.
  if [ -f "$2/CMakeCache.txt" ] && grep -q "^DEPTH_SANITIZE:STRING=$1\$" "$2/CMakeCache.txt" &&
     { [ "$1" != address ] || grep -q "^DEPTH_FUZZ:BOOL=ON\$" "$2/CMakeCache.txt"; }; then
    return 0
  fi
  command -v clang++-14 > /dev/null || { echo "sanitize: clang-14 is missing (scripts/install-deps.sh)" >&2; exit 1; }
  # -O1 and line tables: readable reports at a fraction of -O2 -g's build time; asserts stay on.
  # Ninja builds the many test targets at once (make's top level builds them one after another); a
  # folder configured before keeps its generator (CMake cannot change it).
  local generator=Ninja
  [ -f "$2/CMakeCache.txt" ] && generator=$(sed -n 's/^CMAKE_GENERATOR:INTERNAL=//p' "$2/CMakeCache.txt")
  cmake -S . -B "$2" -G "$generator" -DCMAKE_BUILD_TYPE=RelWithDebInfo -DCMAKE_CXX_FLAGS_RELWITHDEBINFO="-O1 -gline-tables-only" \
    -DCMAKE_C_COMPILER=clang-14 -DCMAKE_CXX_COMPILER=clang++-14 -DDEPTH_SANITIZE="$1" \
    -DDEPTH_FUZZ="$([ "$1" = address ] && echo ON || echo OFF)" > "$2.configure.log" 2>&1 ||
    { cat "$2.configure.log" >&2; exit 1; }
}

if [ "${1:-}" = --configure ]; then
  configure "$2" "$3"
  exit 0
fi
kind=${1:?usage: scripts/sanitize.sh address|thread [test ...]}
also_build=()
shift
case "$kind" in
  # Every C++ test but those whose work is LibTorch's rather than ours (trainer_test and
  # distributed_test train for minutes, reproducibility_test and precision_test run a real model for
  # hundreds of frames: far slower under ASan's allocator, and the batcher they drive is in batcher_test).
  # The first `first_lane` tests run in one lane, the rest beside them in another (balanced by their
  # run times in CI: the server tests + checkpoint_test take about as long as client_test + the rest).
  address) dir=${SANITIZE_BUILD:-build-asan}
    tests=(server_sessions_test server_inputs_test server_scale_test server_security_test server_operations_test
      checkpoint_test client_test model_test conv_lstm_test geometry_test metric_scale_test
      losses_test metrics_test kitti_raw_test depth_fill_test tensors_test synthetic_test sampler_test
      state_contraction_test session_test session_store_test session_stream_test batcher_test serving_metrics_test
      serving_core_test adaptation_test)
    # The fuzz targets share this folder (scripts/fuzz.sh): built here, where they fill the second
    # core while the large test binaries link, rather than in a build of their own afterwards.
    also_build=(fuzz_image_decode fuzz_sparse_decode fuzz_stream_request fuzz_checkpoint_parse fuzz_snapshot_import)
    first_lane=6 ;;
  # The threaded code of core/serving (the serving core and its snapshot writer, sessions, session
  # streams, the store, the batcher's workers)
  # and the gRPC layer over it (server/ and client/: reactors, drain, resume). gRPC's own hand-offs
  # inside Debian's uninstrumented libgrpc are suppressed in tests/sanitizer/tsan.supp, each pattern
  # justified there; our code's accesses stay checked (docs/RELIABILITY.md).
  thread) dir=${SANITIZE_BUILD:-build-tsan}
    tests=(server_sessions_test server_operations_test server_inputs_test server_scale_test server_security_test
      session_test session_store_test session_stream_test batcher_test serving_core_test adaptation_test client_test)
    # SANITIZE_QUICK: the gRPC tests' cases where threads meet (quick_filter below) and the serving tests.
    [ "${SANITIZE_QUICK:-0}" = 1 ] && tests=(server_sessions_test server_operations_test server_inputs_test
      session_test session_store_test session_stream_test batcher_test serving_core_test adaptation_test client_test)
    also_build=(depth_server_lib depth_client tsan_absl_sync_check tsan_grpc_check)
    first_lane=$([ "${SANITIZE_QUICK:-0}" = 1 ] && echo 3 || echo 5) ;;
  *) echo "sanitize: address or thread, not '$kind'" >&2; exit 2 ;;
esac
[ $# -gt 0 ] && tests=("$@")
configure "$kind" "$dir"
echo "sanitize: building ${#tests[@]} tests with $kind sanitizer in $dir (log: $dir.build.log)"
# The build's lines go to its log, not to CI's output, where they would push a failure's report out
# of what CI keeps; a failed build prints its last lines.
build_start=$(date +%s)
cmake --build "$dir" -j "$(nproc)" --target "${tests[@]}" "${also_build[@]}" > "$dir.build.log" 2>&1 ||
  { tail -40 "$dir.build.log" >&2; echo "sanitize: the $kind build failed ($dir.build.log)" >&2; exit 1; }
echo "sanitize: built in $(( $(date +%s) - build_start )) s ($(grep -c 'warning:' "$dir.build.log" || true) compiler warnings)"

supp="$PWD/tests/sanitizer"
# halt_on_error: the first report fails the test; leak checking stays on (suppressions justified there).
export ASAN_OPTIONS="halt_on_error=1:detect_leaks=1:abort_on_error=0"
export LSAN_OPTIONS="suppressions=$supp/lsan.supp:print_suppressions=0"
export UBSAN_OPTIONS="halt_on_error=1:print_stacktrace=1:suppressions=$supp/ubsan.supp"
export TSAN_OPTIONS="halt_on_error=1:second_deadlock_stack=1:suppressions=$supp/tsan.supp"
status=0
if [ "$kind" = thread ]; then
  # The abseil shim must keep a correctly locked counter silent and still report an unlocked one.
  if ! "$dir/tests/tsan_absl_sync_check" > "$dir/tsan_absl_sync_check.log" 2>&1; then
    echo "sanitize: TSan reports a race under a correctly held absl::Mutex: the abseil shim does not work" >&2
    exit 1
  fi
  if "$dir/tests/tsan_absl_sync_check" racy > "$dir/tsan_absl_sync_check.racy.log" 2>&1 ||
     ! grep -q "WARNING: ThreadSanitizer: data race" "$dir/tsan_absl_sync_check.racy.log"; then
    echo "sanitize: TSan missed a deliberate race: the abseil shim hides races" >&2
    exit 1
  fi
  echo "sanitize: the abseil shim passes its check (a locked counter is silent, an unlocked one reported)"
  # The gRPC suppressions must keep a correctly locked handler silent and still report a racy one
  # (two calls' callbacks on two gRPC threads; tried three times, in case one thread served all).
  if ! "$dir/tests/tsan_grpc_check" > "$dir/tsan_grpc_check.log" 2>&1; then
    echo "sanitize: TSan reports a race in a correctly locked gRPC handler ($dir/tsan_grpc_check.log):" >&2
    echo "the suppressions in tests/sanitizer/tsan.supp miss one of gRPC's hand-offs" >&2
    exit 1
  fi
  reported=0
  for attempt in 1 2 3; do
    "$dir/tests/tsan_grpc_check" racy > "$dir/tsan_grpc_check.racy.log" 2>&1 || true
    if grep -q "EchoReactor::OnReadDone(bool) .*tsan_grpc_check.cc" "$dir/tsan_grpc_check.racy.log"; then
      reported=1
      break
    fi
  done
  if [ $reported = 0 ]; then
    echo "sanitize: TSan missed a deliberate race in a gRPC handler: tests/sanitizer/tsan.supp hides races" >&2
    exit 1
  fi
  echo "sanitize: the gRPC suppressions pass their check (a locked handler is silent, a racy one reported)"
fi
# What CI runs of the gRPC tests under TSan (SANITIZE_QUICK=1): the cases where threads meet.
quick_filter() {
  case "$1" in
    server_sessions_test) echo "--gtest_filter=*OpenStreamCloseAndStateContinuity:*ResumeAfterDroppedStream*:*AResumeWhileTheDroppedFrame*:*DropOldest*:*EvictionAndCap" ;;
    server_operations_test) echo "--gtest_filter=*HealthModelsAndDrainWithSnapshotAndRestore:*DrainWithoutAStore*:*HotReload*" ;;
    server_inputs_test) echo "--gtest_filter=*BadInputsGiveClearErrors*" ;;
    client_test) echo "--gtest_filter=*ServerRestartMidStream*:*SessionLostWithTheServer*" ;;
  esac
}

run_test() {  # test
  local start filter
  start=$(date +%s)
  filter=$([ "${SANITIZE_QUICK:-0}" = 1 ] && [ "$kind" = thread ] && quick_filter "$1" || true)
  if (cd "$dir/tests" && "./$1" ${filter:+"$filter"} > "../$1.log" 2>&1); then
    echo "sanitize: $1 passed ($(( $(date +%s) - start )) s${filter:+, the cases CI runs})"
  else
    echo "sanitize: $1 FAILED under $kind sanitizer ($dir/$1.log):" >&2
    # CI keeps only this output, not the log: one line per report and failed case, then the case
    # that ran last and the first report, whole.
    grep -E "SUMMARY|FAILED" "$dir/$1.log" | head -20 >&2 || true
    grep -E "^\[ RUN      \]" "$dir/$1.log" | tail -1 >&2 || true
    # Frames without their BuildId and cut at 200 characters, so both accesses' stacks fit.
    sed -n '/^WARNING: ThreadSanitizer\|ERROR: AddressSanitizer\|runtime error/,/^SUMMARY/p' "$dir/$1.log" |
      sed -e 's/ (BuildId: [0-9a-f]*)//' | cut -c1-200 | head -120 >&2 || true
    return 1
  fi
}

if [ ${#tests[@]} -gt "$first_lane" ]; then
  # Two lanes, one after another in each: the first `first_lane` tests (led by the server tests, the
  # longest) beside the rest; two fill 2 cores.
  (status=0; for t in "${tests[@]:0:$first_lane}"; do run_test "$t" || status=1; done; exit $status) &
  first=$!
  for t in "${tests[@]:$first_lane}"; do run_test "$t" || status=1; done
  wait "$first" || status=1
else
  for t in "${tests[@]}"; do run_test "$t" || status=1; done
fi
exit $status
