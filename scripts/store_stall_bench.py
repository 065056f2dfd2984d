#!/usr/bin/python3
"""A session store that stalls must not stall the streams: a real redis-server as the store, a
snapshot after every frame (snapshot_every_frames: 1), 4 camera sessions streaming at 10 Hz in
lockstep and one stateless Predict client at 5 Hz, through three phases:

  baseline   the store answers
  sleep      `redis-cli DEBUG SLEEP 5`: Redis blocks every command for 5 s
  sigstop    Redis stopped with SIGSTOP for 8 s (its socket accepts, nothing answers), then SIGCONT

Prints per phase (by when each call started) the round trip of the streams' frames and of Predict (p50, p99, max, count) and
their p99 against the baseline's, and the server's snapshot failures; writes the table to
OUT/store_stall.md. Exits 1 when a phase's stream p99 exceeds 1.5x the baseline's or Predict's p99
exceeds 1.5x its own. Bounded: every phase and call has a timeout.

    PYTHONPATH=build/python /usr/bin/python3 scripts/store_stall_bench.py [--build build] [--out out/bench]
"""
import argparse
import glob
import os
import queue
import signal
import subprocess
import sys
import tempfile
import threading
import time

import grpc

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from depth.v1 import depth_service_pb2 as pb  # noqa: E402
from depth.v1 import depth_service_pb2_grpc as rpc  # noqa: E402
from local_server import LocalServer, free_port  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DRIVE = os.path.join(ROOT, "..", "shared", "data", "kitti_raw", "2011_09_26", "2011_09_26_drive_0009_sync")
MODEL = "selfsup-recurrent"
STREAMS, STREAM_HZ, PREDICT_HZ = 4, 10.0, 5.0


def percentile(values, q):
    if not values:
        return float("nan")
    s = sorted(values)
    return s[min(len(s) - 1, int(round(q / 100.0 * (len(s) - 1))))]


class Recorder:
    """Round trips (ms) by client kind, stamped with the phase they started in (a call that a stall
    holds is counted where it began, however long it takes)."""

    def __init__(self):
        self.phase = "warmup"
        self.samples = []  # (kind, phase, ms)
        self.lock = threading.Lock()

    def add(self, kind, phase, ms):
        with self.lock:
            self.samples.append((kind, phase, ms))

    def values(self, kind, phase):
        with self.lock:
            return [ms for k, p, ms in self.samples if k == kind and p == phase]


def stream_client(channel, jpegs, rec, stop, errors):
    requests = queue.Queue()
    requests.put(pb.StreamRequest(open=pb.OpenSession(options=pb.SessionOptions(model=MODEL, format=pb.DEPTH_FLOAT16))))
    try:
        call = rpc.DepthServiceStub(channel).StreamDepth(iter(requests.get, None), timeout=300)
        next(call)
        index, tick = 0, time.monotonic()
        while not stop.is_set():
            start, phase = time.monotonic(), rec.phase
            requests.put(pb.StreamRequest(frame=pb.Frame(frame_index=index, image=pb.Image(jpeg=jpegs[index % len(jpegs)]))))
            answer = next(call).depth
            rec.add("stream", phase, (time.monotonic() - start) * 1000)
            if answer.frame_index != index:
                raise RuntimeError(f"frame {index} answered as {answer.frame_index}")
            index += 1
            tick += 1.0 / STREAM_HZ
            time.sleep(max(0.0, tick - time.monotonic()))
        requests.put(None)
        for _ in call:
            pass
    except Exception as e:  # noqa: BLE001 - reported, the run fails
        errors.append(f"stream: {e}")


def predict_client(channel, jpegs, rec, stop, errors):
    stub = rpc.DepthServiceStub(channel)
    tick = time.monotonic()
    try:
        while not stop.is_set():
            start, phase = time.monotonic(), rec.phase
            stub.Predict(pb.PredictRequest(model=MODEL, format=pb.DEPTH_FLOAT16, frame=pb.Frame(image=pb.Image(jpeg=jpegs[0]))),
                         timeout=30)
            rec.add("predict", phase, (time.monotonic() - start) * 1000)
            tick += 1.0 / PREDICT_HZ
            time.sleep(max(0.0, tick - time.monotonic()))
    except Exception as e:  # noqa: BLE001
        errors.append(f"predict: {e}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--build", default=os.path.join(ROOT, "build"))
    ap.add_argument("--out", default=os.path.join(ROOT, "out", "bench"))
    args = ap.parse_args()
    paths = sorted(glob.glob(os.path.join(DRIVE, "image_02", "data", "*.jpg")))[:20]
    if not paths:
        sys.exit(f"store_stall_bench: no frames under {DRIVE}/image_02/data")
    jpegs = [open(p, "rb").read() for p in paths]
    os.makedirs(args.out, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="store_stall_") as tmp:
        redis_port = free_port()
        redis = subprocess.Popen(["redis-server", "--port", str(redis_port), "--save", "", "--appendonly", "no", "--enable-debug-command", "local",
                                  "--dir", tmp], stdout=subprocess.DEVNULL)
        try:
            key = os.path.join(tmp, "snapshot.key")
            with open(key, "w") as f:
                f.write("k" * 48)
            os.chmod(key, 0o600)
            config = os.path.join(tmp, "server.textproto")
            with open(config, "w") as f:
                f.write(f'model_dir: "{os.path.join(ROOT, "deploy", "models")}"\nthreads: 2\nmax_batch: 8\n'
                        f'session_store: "redis://127.0.0.1:{redis_port}"\nsnapshot_every_frames: 1\n'
                        f'snapshot_key_files: "{key}"\n')
            log = os.path.join(args.out, "store_stall_server.log")
            with LocalServer(args.build, [f"--config={config}", "--metrics_listen=off"], log) as server:
                channel = grpc.insecure_channel(f"127.0.0.1:{server.port}")
                rec, stop, errors = Recorder(), threading.Event(), []
                clients = [threading.Thread(target=stream_client, args=(channel, jpegs, rec, stop, errors))
                           for _ in range(STREAMS)]
                clients.append(threading.Thread(target=predict_client, args=(channel, jpegs, rec, stop, errors)))
                for c in clients:
                    c.start()
                time.sleep(3)
                rec.phase = "baseline"
                time.sleep(8)
                rec.phase = "sleep"
                slept = subprocess.run(["redis-cli", "-p", str(redis_port), "DEBUG", "SLEEP", "5"], timeout=30,
                                       capture_output=True, text=True)
                if slept.stdout.strip() != "OK":
                    errors.append(f"redis-cli DEBUG SLEEP 5 answered {slept.stdout.strip()!r} {slept.stderr.strip()!r}")
                rec.phase = "recover1"
                time.sleep(3)
                rec.phase = "sigstop"
                redis.send_signal(signal.SIGSTOP)
                time.sleep(8)
                redis.send_signal(signal.SIGCONT)
                rec.phase = "recover2"
                time.sleep(3)
                stop.set()
                for c in clients:
                    c.join(timeout=60)
            with open(log) as f:
                failures = sum(1 for line in f if "snapshot not stored" in line)
        finally:
            redis.send_signal(signal.SIGCONT)
            redis.terminate()
            redis.wait(timeout=10)
    rows, ok = [], not errors
    base = {k: percentile(rec.values(k, "baseline"), 99) for k in ("stream", "predict")}
    for phase in ("baseline", "sleep", "sigstop"):
        for kind in ("stream", "predict"):
            v = rec.values(kind, phase)
            p99 = percentile(v, 99)
            ratio = p99 / base[kind] if v else float("inf")  # no round trip ended in the phase: stalled
            ok = ok and ratio <= 1.5
            rows.append(f"| {phase} | {kind} | {len(v)} | {percentile(v, 50):.1f} | {p99:.1f} | "
                        f"{max(v) if v else float('nan'):.1f} | {ratio:.2f}x |")
    table = "\n".join(["| phase | client | round trips | p50 ms | p99 ms | max ms | p99 / baseline |",
                       "|---|---|---|---|---|---|---|", *rows])
    summary = f"{table}\n\nsnapshot-failure log lines (rate-limited, one per 10 s): {failures}\n"
    if errors:
        summary += "errors:\n" + "\n".join(errors) + "\n"
    print(summary)
    with open(os.path.join(args.out, "store_stall.md"), "w") as f:
        f.write(summary)
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
