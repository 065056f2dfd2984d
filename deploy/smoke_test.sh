#!/usr/bin/env bash
# Runs the image built by deploy/build_image.sh and checks it end to end: the container starts as
# its non-root user, its HEALTHCHECK (depth_client health inside) reports healthy, depth_client on
# the host streams real frames (the dashcam clip) through the published port with a bearer token and
# gets a depth map per frame, then SIGTERM (podman stop) drains cleanly: exit code 0 and the
# server's "snapshotted ... bye".
# Usage: deploy/smoke_test.sh [TAG]   (BUILD=build: where the host's depth_client is)
set -euo pipefail
cd "$(dirname "$0")/.."
tag=${1:-recurrent-depth:latest}
build=${BUILD:-build}
clip=../shared/data/video/solidWhiteRight.mp4
podman image exists "$tag" || { echo "smoke_test: no image $tag (run deploy/build_image.sh)" >&2; exit 1; }
[ -x "$build/client/depth_client" ] || { echo "smoke_test: no $build/client/depth_client (make build)" >&2; exit 1; }
start=$(date +%s)
work=$(mktemp -d /tmp/depth_smoke.XXXXXX)
name=depth-smoke-$$
cleanup() {
  podman rm -f "$name" > /dev/null 2>&1 || true
  # Only the directory mktemp made above (never whatever a caller's environment names).
  case "$work" in /tmp/depth_smoke.??????) rm -rf -- "$work" ;; esac
}
trap cleanup EXIT
fail() {
  echo "smoke_test: FAIL: $*" >&2
  podman logs "$name" 2>&1 | tail -n 20 >&2 || true
  exit 1
}
port=$(/usr/bin/python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
token=$(head -c 24 /dev/urandom | od -An -tx1 | tr -d ' \n')
mkdir -p "$work/secrets"
echo "$token smoke-test" > "$work/secrets/tokens"
chmod 755 "$work" "$work/secrets"
chmod 644 "$work/secrets/tokens"  # read by the container's user (uid 10001)

# Published on loopback only. runc needs both ulimits here (DEVELOPERS.md).
podman --runtime runc run -d --name "$name" --ulimit nofile=1024:1024 --ulimit nproc=1024:1024 \
  -p "127.0.0.1:$port:50051" -v "$work/secrets:/run/secrets/depth:ro" \
  "$tag" --config=/etc/depth/server.textproto --tokens_file=/run/secrets/depth/tokens > /dev/null \
  2> "$work/podman_run.err" || fail "podman run: $(cat "$work/podman_run.err")"
# (Without systemd podman cannot schedule its periodic health timer and says so; the check below
# runs the image's HEALTHCHECK command itself.)
[ "$(podman exec "$name" id -u)" = 10001 ] || fail "the server does not run as the image's non-root user"

# The image's own HEALTHCHECK, until healthy (bounded: 90 s).
healthy=0
for _ in $(seq 90); do
  if podman healthcheck run "$name" > /dev/null 2> "$work/health.err"; then
    healthy=1
    break
  fi
  sleep 1
done
[ "$healthy" = 1 ] || fail "the HEALTHCHECK never passed"
echo "smoke_test: healthy after $(($(date +%s) - start)) s"
"$build/client/depth_client" health --server="127.0.0.1:$port" --token="$token" > /dev/null || fail "health from the host"
if "$build/client/depth_client" stream --server="127.0.0.1:$port" --input="$clip" --max_frames=3 \
  --out="$work/no_token" > /dev/null 2>&1; then
  fail "a stream without the token was served"
fi

frames=20
"$build/client/depth_client" stream --server="127.0.0.1:$port" --token="$token" --input="$clip" \
  --max_frames=$frames --out="$work/out" > "$work/stream.out" 2> "$work/stream.err" ||
  fail "streaming: $(tail -c 300 "$work/stream.err")"
n=$(find "$work/out/depth" -name '*.png' -size +1k | wc -l)
[ "$n" -eq "$frames" ] || fail "$n depth maps for $frames frames"
grep "frames in" "$work/stream.out"

podman stop --time 30 "$name" > /dev/null 2>&1
code=$(podman inspect --format '{{.State.ExitCode}}' "$name")
[ "$code" = 0 ] || fail "exit code $code after SIGTERM"
podman logs "$name" > "$work/server.log" 2>&1
grep -q "draining" "$work/server.log" || fail "no drain in the log"
grep -q "bye" "$work/server.log" || fail "the drain did not finish"
echo "smoke_test: PASS in $(($(date +%s) - start)) s (image $tag, $(($(podman image inspect --format '{{.Size}}' "$tag") / 1000000)) MB)"
