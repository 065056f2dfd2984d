#!/usr/bin/env bash
# depth_server's OpenMP wait policy: the config's omp_wait_policy (default inherit) reaches libgomp
# by starting again with OMP_WAIT_POLICY set (it reads it only when it loads), and an
# OMP_WAIT_POLICY from the environment wins; a server with adaptive_threads answers. Real servers on
# loopback with the shipped models.
# Usage: wait_policy_test.sh BUILD_DIR SOURCE_DIR
set -euo pipefail
build=$(realpath "$1")
src=$(realpath "$2")
work=$(mktemp -d "${TMPDIR:-/tmp}/wait_policy_test.XXXXXX")
pid=
cleanup() {
  [ -n "$pid" ] && kill "$pid" 2>/dev/null && wait "$pid" 2>/dev/null
  rm -rf "$work"
}
trap cleanup EXIT
fail() { echo "wait_policy_test: FAIL: $*" >&2; exit 1; }

# check NAME EXPECTED_POLICY CONFIG_LINE ENV_POLICY: starts a server with that config line (and
# OMP_WAIT_POLICY=ENV_POLICY when given), reads its start line and its environment, stops it.
check() {
  local name=$1 expect=$2 config_line=$3 env_policy=$4
  printf 'listen: "127.0.0.1:0"\nmodel_dir: "%s/deploy/models"\nmetrics_listen: ""\n%s\n' "$src" "$config_line" \
    > "$work/$name.textproto"
  if [ -n "$env_policy" ]; then
    env OMP_WAIT_POLICY="$env_policy" "$build/server/depth_server" --config="$work/$name.textproto" \
      > "$work/$name.log" 2>&1 &
  else
    env -u OMP_WAIT_POLICY "$build/server/depth_server" --config="$work/$name.textproto" > "$work/$name.log" 2>&1 &
  fi
  pid=$!
  for _ in $(seq 1 300); do
    grep -q "listening on port" "$work/$name.log" && break
    kill -0 "$pid" 2>/dev/null || { cat "$work/$name.log" >&2; fail "$name: the server exited"; }
    sleep 0.1
  done
  grep -q "listening on port" "$work/$name.log" || fail "$name: no start line in 30 s"
  local seen
  seen=$(tr '\0' '\n' < "/proc/$pid/environ" | sed -n 's/^OMP_WAIT_POLICY=//p')
  local said="as libgomp's default"
  [ -n "$expect" ] && said=$expect
  grep -q "OpenMP waits $said" "$work/$name.log" || { cat "$work/$name.log" >&2; fail "$name: start line does not say $said"; }
  [ "$seen" = "$expect" ] || fail "$name: the server runs with OMP_WAIT_POLICY='$seen', expected $expect"
  kill "$pid"
  wait "$pid" || true
  pid=
  echo "wait_policy_test: $name: OMP_WAIT_POLICY=$seen"
}

check default "" "" ""
check passive_config PASSIVE 'omp_wait_policy: "passive"' ""
check active_config ACTIVE 'omp_wait_policy: "active"' ""
check environment_wins ACTIVE 'omp_wait_policy: "passive"' ACTIVE

# adaptive_threads: a server that sizes its passes to the free CPUs answers every frame.
printf 'listen: "127.0.0.1:0"\nmodel_dir: "%s/deploy/models"\nmetrics_listen: ""\ndefault_model: "selfsup-recurrent"\nadaptive_threads: true\n' \
  "$src" > "$work/adaptive.textproto"
"$build/server/depth_server" --config="$work/adaptive.textproto" > "$work/adaptive.log" 2>&1 &
pid=$!
port=
for _ in $(seq 1 300); do
  port=$(sed -n 's/.*listening on port \([0-9]*\).*/\1/p' "$work/adaptive.log")
  [ -n "$port" ] && break
  sleep 0.1
done
[ -n "$port" ] || { cat "$work/adaptive.log" >&2; fail "adaptive: no start line in 30 s"; }
"$build/client/depth_client" bench --server="127.0.0.1:$port" --input="$src/demo/solid_white_right_tail.mp4" \
  --sessions=2 --frames=10 > "$work/adaptive_bench.log" 2>&1 || { cat "$work/adaptive_bench.log" >&2; fail "adaptive: bench failed"; }
grep -q "^bench: sessions=2 frames=10 " "$work/adaptive_bench.log" || fail "adaptive: no bench summary"
kill "$pid"
wait "$pid" || true
pid=
echo "wait_policy_test: adaptive_threads: $(grep '^bench:' "$work/adaptive_bench.log")"

# An unknown policy is refused with the field's name, before anything starts.
printf 'listen: "127.0.0.1:0"\nmodel_dir: "%s/deploy/models"\nomp_wait_policy: "sleepy"\n' "$src" > "$work/bad.textproto"
if "$build/server/depth_server" --config="$work/bad.textproto" > "$work/bad.log" 2>&1; then
  fail "a config with omp_wait_policy: \"sleepy\" was accepted"
fi
grep -q "omp_wait_policy" "$work/bad.log" || { cat "$work/bad.log" >&2; fail "the refusal does not name omp_wait_policy"; }
echo "wait_policy_test: PASS"
