#!/usr/bin/env bash
# Starts N local ranks of depth_trainer, as torchrun would (RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR,
# MASTER_PORT), and waits for all of them. batch_size in the config is per rank.
#   scripts/train_distributed.sh N --config=FILE [depth_trainer flags...]
# Rank 0's output goes to the terminal; rank r > 0 writes $LOG_DIR/rank<r>.log (default: a new
# directory under ${TMPDIR:-/tmp}). Ctrl-C reaches every rank: they stop at the same step and rank 0
# saves out_dir/last.ckpt (continue with --resume=... and the same N). MASTER_PORT picks the port
# (default: a free one); THREADS the LibTorch threads per rank (default: cores / N).
# On several machines, run depth_trainer itself on each with the same variables (deploy/k8s/).
set -euo pipefail
cd "$(dirname "$0")/.."
BUILD=${BUILD:-build}
if [ $# -lt 2 ] || ! [[ $1 =~ ^[1-9][0-9]*$ ]]; then
  echo "usage: $0 N --config=FILE [depth_trainer flags...]" >&2
  exit 2
fi
N=$1
shift
TRAINER="$BUILD/tools/depth_trainer"
[ -x "$TRAINER" ] || { echo "train_distributed: $TRAINER not built (make build)" >&2; exit 1; }

free_port() {
  /usr/bin/python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'
}
PORT=${MASTER_PORT:-$(free_port)}
THREADS=${THREADS:-$(( $(nproc) / N > 0 ? $(nproc) / N : 1 ))}
LOG_DIR=${LOG_DIR:-$(mktemp -d "${TMPDIR:-/tmp}/train_distributed.XXXXXX")}
mkdir -p "$LOG_DIR"

echo "train_distributed: $N ranks on 127.0.0.1:$PORT, $THREADS threads each; logs of ranks 1-$((N - 1)) in $LOG_DIR" >&2
pids=()
for (( r = N - 1; r >= 0; r-- )); do
  rank_env=(RANK=$r WORLD_SIZE=$N LOCAL_RANK=$r MASTER_ADDR=127.0.0.1 MASTER_PORT=$PORT)
  if [ $r -eq 0 ]; then
    env "${rank_env[@]}" "$TRAINER" --threads="$THREADS" "$@" &
  else
    env "${rank_env[@]}" "$TRAINER" --threads="$THREADS" "$@" > "$LOG_DIR/rank$r.log" 2>&1 &
  fi
  pids+=($!)
done
# The ranks agree on stopping; pass the signal to each.
trap 'kill -INT "${pids[@]}" 2>/dev/null || true' INT TERM

status=0
for pid in "${pids[@]}"; do
  code=0
  wait "$pid" || code=$?
  # A trapped signal interrupts wait; wait again for the rank itself.
  while kill -0 "$pid" 2>/dev/null; do wait "$pid" || code=$?; done
  [ "$code" -gt "$status" ] && status=$code
done
if [ "$status" -eq 130 ]; then
  echo "train_distributed: stopped; rank 0 saved last.ckpt (continue with --resume=<out_dir>/last.ckpt and $N ranks)" >&2
elif [ "$status" -ne 0 ]; then
  echo "train_distributed: a rank exited with status $status (rank logs in $LOG_DIR)" >&2
fi
exit "$status"
