#!/usr/bin/env bash
# depth_server's OpenMP wait policy: the config's omp_wait_policy (default inherit) reaches libgomp
# by starting again with OMP_WAIT_POLICY set (it reads it only when it loads), and an
# OMP_WAIT_POLICY from the environment wins; a server with adaptive_threads answers. Real servers on
# loopback with the shipped models.
# Usage: wait_policy_test.sh BUILD_DIR SOURCE_DIR
set -euo pipefail
build=$(realpath "$1")
src=$(realpath "$2")
wait_policy_scratch=$(mktemp -d "${TMPDIR:-/tmp}/wait_policy_test.XXXXXX")
pid=
cleanup() {
  [ -n "$pid" ] && kill "$pid" 2>/dev/null && wait "$pid" 2>/dev/null
  # Only the folder mktemp made above, whatever the environment holds.
  case "$wait_policy_scratch" in
    */wait_policy_test.??????) rm -rf -- "$wait_policy_scratch" ;;
  esac
}
trap cleanup EXIT
fail() { echo "wait_policy_test: FAIL: $*" >&2; exit 1; }

# start NAME CONFIG_LINES ENV_POLICY: starts a server with those config lines (OMP_WAIT_POLICY unset,
# or ENV_POLICY when given) and waits for its start line; sets pid and port.
start() {
  local name=$1 config_lines=$2 env_policy=$3 dir=$wait_policy_scratch
  printf 'listen: "127.0.0.1:0"\nmodel_dir: "%s/deploy/models"\nmetrics_listen: ""\n%s\n' "$src" "$config_lines" \
    > "$dir/$name.textproto"
  local environment=(-u OMP_WAIT_POLICY)
  [ -n "$env_policy" ] && environment=(OMP_WAIT_POLICY="$env_policy")
  env "${environment[@]}" "$build/server/depth_server" --config="$dir/$name.textproto" > "$dir/$name.log" 2>&1 &
  pid=$!
  port=
  for _ in $(seq 1 300); do
    port=$(sed -n 's/.*listening on port \([0-9]*\).*/\1/p' "$dir/$name.log")
    [ -n "$port" ] && return
    kill -0 "$pid" 2>/dev/null || { cat "$dir/$name.log" >&2; fail "$name: the server exited"; }
    sleep 0.1
  done
  fail "$name: no start line in 30 s"
}

stop() {
  kill "$pid"
  wait "$pid" || true
  pid=
}

# check NAME EXPECTED_POLICY CONFIG_LINE ENV_POLICY: the server's start line and environment say
# EXPECTED_POLICY (empty: none set, libgomp's default).
check() {
  local name=$1 expect=$2
  start "$name" "$3" "$4"
  local seen said="as libgomp's default"
  seen=$(tr '\0' '\n' < "/proc/$pid/environ" | sed -n 's/^OMP_WAIT_POLICY=//p')
  [ -n "$expect" ] && said=$expect
  grep -q "OpenMP waits $said" "$wait_policy_scratch/$name.log" ||
    { cat "$wait_policy_scratch/$name.log" >&2; fail "$name: start line does not say $said"; }
  [ "$seen" = "$expect" ] || fail "$name: the server runs with OMP_WAIT_POLICY='$seen', expected $expect"
  stop
  echo "wait_policy_test: $name: OMP_WAIT_POLICY=$seen"
}

check default "" "" ""
check passive_config PASSIVE 'omp_wait_policy: "passive"' ""
check active_config ACTIVE 'omp_wait_policy: "active"' ""
check environment_wins ACTIVE 'omp_wait_policy: "passive"' ACTIVE

# adaptive_threads: a server that sizes its passes to the free CPUs answers every frame.
start adaptive "$(printf 'default_model: "selfsup-recurrent"\nadaptive_threads: true')" ""
"$build/client/depth_client" bench --server="127.0.0.1:$port" --input="$src/demo/solid_white_right_tail.mp4" \
  --sessions=2 --frames=10 > "$wait_policy_scratch/adaptive_bench.log" 2>&1 ||
  { cat "$wait_policy_scratch/adaptive_bench.log" >&2; fail "adaptive: bench failed"; }
grep -q "^bench: sessions=2 frames=10 " "$wait_policy_scratch/adaptive_bench.log" || fail "adaptive: no bench summary"
stop
echo "wait_policy_test: adaptive_threads: $(grep '^bench:' "$wait_policy_scratch/adaptive_bench.log")"

# An unknown policy is refused with the field's name, before anything starts.
printf 'listen: "127.0.0.1:0"\nmodel_dir: "%s/deploy/models"\nomp_wait_policy: "sleepy"\n' "$src" > "$wait_policy_scratch/bad.textproto"
if "$build/server/depth_server" --config="$wait_policy_scratch/bad.textproto" > "$wait_policy_scratch/bad.log" 2>&1; then
  fail "a config with omp_wait_policy: \"sleepy\" was accepted"
fi
grep -q "omp_wait_policy" "$wait_policy_scratch/bad.log" || { cat "$wait_policy_scratch/bad.log" >&2; fail "the refusal does not name omp_wait_policy"; }
echo "wait_policy_test: PASS"
