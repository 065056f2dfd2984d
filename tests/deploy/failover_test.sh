#!/usr/bin/env bash
# Two depth_server replicas behind nginx (session-affine gRPC proxy, deploy/proxy) sharing a real
# redis-server as their session store; depth_client streams the dashcam clip through the proxy.
#  1. SIGTERM the replica holding the session mid-stream: it hands the session off to Redis, the
#     client resumes through the proxy on the other replica, every frame is answered exactly once and
#     every depth map is byte-identical to an uninterrupted run on one replica.
#  0. New sessions (no session-id header) spread over both replicas.
#  2. SIGKILL (no drain) with snapshots every N frames: the client resumes on the other replica from
#     the last snapshot, is told how many answered frames the state lacks (at most N), and every frame
#     is still answered exactly once.
# Everything on loopback, free ports, a temporary directory this script creates and removes.
# Usage: failover_test.sh BUILD_DIR   (exit 77 = skipped: redis-server or nginx not installed, or no shared data)
set -euo pipefail
build=$(cd "${1:?usage: $0 BUILD_DIR}" && pwd)
root=$(cd "$(dirname "$0")/../.." && pwd)
clip="$root/../shared/data/video/solidWhiteRight.mp4"
[ -f "$clip" ] || { echo "failover_test: skipped: shared data missing ($clip)"; exit 77; }
frames=${FAILOVER_FRAMES:-90}
kill_after=${FAILOVER_KILL_AFTER:-30}
every=${FAILOVER_SNAPSHOT_EVERY:-5}
for tool in redis-server nginx; do
  command -v "$tool" > /dev/null || { echo "SKIP: $tool not installed (scripts/install-deps.sh)"; exit 77; }
done
[ -f "$clip" ] || { echo "SKIP: $clip missing"; exit 77; }

work=$(mktemp -d /tmp/failover_test.XXXXXX)
pids=()
cleanup() {
  # TERM first (nginx's master takes its workers down with it), KILL what is left after 3 s.
  for p in "${pids[@]}"; do kill -TERM "$p" 2> /dev/null || true; done
  for _ in $(seq 30); do
    alive=0
    for p in "${pids[@]}"; do kill -0 "$p" 2> /dev/null && alive=1; done
    [ "$alive" = 0 ] && break
    sleep 0.1
  done
  for p in "${pids[@]}"; do kill -9 "$p" 2> /dev/null || true; done
  # Only the directory mktemp made above (never whatever a caller's environment names).
  case "$work" in /tmp/failover_test.??????) rm -rf -- "$work" ;; esac
}
trap cleanup EXIT
fail() {
  echo "FAIL: $*" >&2
  for f in "$work"/*.log; do echo "--- $f" >&2; tail -n 15 "$f" >&2; done
  exit 1
}
free_port() { /usr/bin/python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }
wait_port() {  # bounded: 15 s
  for _ in $(seq 150); do
    (exec 3<> "/dev/tcp/127.0.0.1/$1") 2> /dev/null && return 0
    sleep 0.1
  done
  return 1
}

redis_port=$(free_port) proxy_port=$(free_port) port_a=$(free_port) port_b=$(free_port)
redis-server --port "$redis_port" --bind 127.0.0.1 --save "" --appendonly no --dir "$work" > "$work/redis.log" 2>&1 &
pids+=($!)
wait_port "$redis_port" || fail "redis-server did not start"
head -c 48 /dev/urandom > "$work/snapshot.key"
chmod 600 "$work/snapshot.key"

# replica NAME PORT SNAPSHOT_EVERY: starts depth_server, sets the pid in $replica_pid.
replica() {
  cat > "$work/$1.textproto" << EOF
listen: "127.0.0.1:$2"
model_dir: "$root/deploy/models"
default_model: "selfsup-recurrent"
threads: 1
max_batch: 4
session_store: "redis://127.0.0.1:$redis_port/failover"
snapshot_key_files: "$work/snapshot.key"
snapshot_every_frames: $3
drain_deadline_s: 10
EOF
  "$build/server/depth_server" --config="$work/$1.textproto" >> "$work/$1.log" 2>&1 &
  replica_pid=$!
  pids+=($replica_pid)
  wait_port "$2" || fail "replica $1 did not start"
}

stream() {  # stream TARGET OUT
  "$build/client/depth_client" stream --server="$1" --input="$clip" --max_frames="$frames" --out="$2" \
    > "$2.out" 2> "$2.err"
}

# The session's holder before any failover: the one replica whose log names it.
holder_of() {
  local found=""
  for r in a b; do grep -q "$1" "$work/$r.log" && found+=$r; done
  [ ${#found} -eq 1 ] || fail "session $1 is in the logs of replicas '$found', expected exactly one"
  echo "$found"
}

wait_frames() {  # wait_frames OUT N: until frames.csv has N rows (bounded: 60 s)
  for _ in $(seq 600); do
    [ -f "$1/frames.csv" ] && [ "$(($(wc -l < "$1/frames.csv") - 1))" -ge "$2" ] && return 0
    sleep 0.1
  done
  return 1
}

check_every_frame_once() {  # OUT
  local rows
  rows=$(tail -n +2 "$1/frames.csv" | cut -d, -f1)
  [ "$(echo "$rows" | wc -l)" -eq "$frames" ] || fail "$1: $(echo "$rows" | wc -l) answers for $frames frames"
  [ "$rows" = "$(seq 0 $((frames - 1)))" ] || fail "$1: answers not exactly once each, in order"
  [ "$(ls "$1/depth" | wc -l)" -eq "$frames" ] || fail "$1: depth maps missing"
}

start=$(date +%s)
replica a "$port_a" 0
pid_a=$replica_pid
replica b "$port_b" 0
pid_b=$replica_pid
mkdir -p "$work/nginx"
"$root/deploy/proxy/render_nginx.sh" "127.0.0.1:$proxy_port" "$work/nginx" "127.0.0.1:$port_a" "127.0.0.1:$port_b" \
  > "$work/nginx.conf"
nginx -p "$work/nginx" -e "$work/nginx/error.log" -c "$work/nginx.conf" -g 'daemon off;' > "$work/nginx.log" 2>&1 &
pids+=($!)
wait_port "$proxy_port" || fail "nginx did not start"

echo "0. new sessions spread: 16 one-frame streams through the proxy"
for i in $(seq 16); do
  "$build/client/depth_client" stream --server="127.0.0.1:$proxy_port" --input="$clip" --max_frames=1 \
    --out="$work/spread$i" > /dev/null 2>&1 || fail "one-frame stream $i through the proxy"
done
on_a=$(grep -c "opened on" "$work/a.log" || true)
on_b=$(grep -c "opened on" "$work/b.log" || true)
echo "   $on_a on replica a, $on_b on replica b"
[ "$on_a" -gt 0 ] && [ "$on_b" -gt 0 ] && [ $((on_a + on_b)) -eq 16 ] || fail "new sessions did not spread"

echo "reference: $frames frames straight to replica a"
stream "127.0.0.1:$port_a" "$work/ref" || fail "reference run: $(cat "$work/ref.err")"
check_every_frame_once "$work/ref"

echo "1. SIGTERM the holder after $kill_after frames"
stream "127.0.0.1:$proxy_port" "$work/term" &
client=$!
wait_frames "$work/term" "$kill_after" || fail "the stream through the proxy did not start"
id=$(sed -n 's/^session \([0-9a-f]*\) on .*/\1/p' "$work/term.out")
[ -n "$id" ] || fail "no session id in the client's output"
holder=$(holder_of "${id:0:8}")
[ "$holder" = a ] && victim=$pid_a || victim=$pid_b
echo "   session ${id:0:8}... is on replica $holder: SIGTERM"
kill -TERM "$victim"
wait "$client" || fail "client failed after the drain: $(tail -n 3 "$work/term.err")"
wait "$victim" || fail "replica $holder did not exit cleanly after SIGTERM"
check_every_frame_once "$work/term"
grep -q "restored from the store 1 (answered frames not in state 0)" "$work/term.out" ||
  fail "the client did not resume from the store with complete state: $(tail -n 2 "$work/term.out")"
other=$([ "$holder" = a ] && echo b || echo a)
grep -q "${id:0:8}.*loaded from the session store" "$work/$other.log" || fail "replica $other did not load the session"
for f in "$work/ref/depth/"*.png; do
  cmp -s "$f" "$work/term/depth/$(basename "$f")" || fail "depth of $(basename "$f") differs from the uninterrupted run"
done
echo "   every frame answered once, all $frames depth maps identical to the uninterrupted run"

echo "2. SIGKILL the holder after $kill_after frames, snapshots every $every frames"
# Both replicas with periodic snapshots: restart the survivor, start the drained one again.
survivor=$([ "$holder" = a ] && echo "$pid_b" || echo "$pid_a")
kill -TERM "$survivor"
wait "$survivor" || fail "the surviving replica did not drain cleanly"
sleep 10.5  # nginx retries a replica it marked failed after fail_timeout (10 s)
replica a "$port_a" "$every"
pid_a=$replica_pid
replica b "$port_b" "$every"
pid_b=$replica_pid
stream "127.0.0.1:$proxy_port" "$work/kill" &
client=$!
wait_frames "$work/kill" "$kill_after" || fail "the second stream did not start"
id=$(sed -n 's/^session \([0-9a-f]*\) on .*/\1/p' "$work/kill.out")
holder=$(holder_of "${id:0:8}")
[ "$holder" = a ] && victim=$pid_a || victim=$pid_b
echo "   session ${id:0:8}... is on replica $holder: SIGKILL"
kill -KILL "$victim"
wait "$client" || fail "client failed after the kill: $(tail -n 3 "$work/kill.err")"
check_every_frame_once "$work/kill"
lost=$(sed -n 's/.*restored from the store 1 (answered frames not in state \([0-9]*\)).*/\1/p' "$work/kill.out")
[ -n "$lost" ] || fail "the client was not resumed from the store: $(tail -n 2 "$work/kill.out")"
[ "$lost" -le "$every" ] || fail "$lost answered frames lost from the state, more than the $every between snapshots"
grep -q "state lacks the last $lost answered frames\|state complete" "$work/kill.err" ||
  fail "the client did not say what was lost"
echo "   every frame answered once; the state lacked $lost answered frames (at most $every), and the answer said so"
echo "PASS in $(($(date +%s) - start)) s"
