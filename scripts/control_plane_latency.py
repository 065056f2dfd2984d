#!/usr/bin/env python3
"""Latency of the control plane (GetSession, a /metrics scrape) while streams keep the batcher busy.

What it checks: a GetSession or a scrape must not wait for a forward pass (as it would if a session
had a single mutex). Starts nothing itself; point it at a running depth_server:

    PYTHONPATH=build/python /usr/bin/python3 scripts/control_plane_latency.py \
        --server 127.0.0.1:50051 --metrics 127.0.0.1:9090 --frames DIR [--streams 4] [--probes 200] [--interval_ms 100]

DIR holds .png/.jpg frames (e.g. a KITTI image_02/data folder), streamed in a loop by each stream
into its own session of the default model. Prints p50/p95/p99/max of each probe, idle and busy.
"""
import argparse
import os
import statistics
import sys
import threading
import time
import urllib.request

import grpc

from depth.v1 import depth_service_pb2 as pb
from depth.v1 import depth_service_pb2_grpc as rpc


def load_frames(folder, limit=20):
    names = sorted(n for n in os.listdir(folder) if n.lower().endswith((".png", ".jpg", ".jpeg")))[:limit]
    if not names:
        sys.exit(f"control_plane_latency: {folder} holds no .png/.jpg frames")
    frames = []
    for n in names:
        with open(os.path.join(folder, n), "rb") as f:
            data = f.read()
        frames.append(pb.Image(png=data) if n.lower().endswith(".png") else pb.Image(jpeg=data))
    return frames


def stream_forever(stub, frames, stop, counts, ids, i):
    def requests():
        yield pb.StreamRequest(open=pb.OpenSession(options=pb.SessionOptions()))
        index = 0
        while not stop.is_set():
            yield pb.StreamRequest(frame=pb.Frame(frame_index=index, image=frames[index % len(frames)]))
            index += 1

    for response in stub.StreamDepth(requests()):
        if response.HasField("session"):
            ids[i] = response.session.session_id
        if response.HasField("depth"):
            counts[i] += 1
        if stop.is_set():
            break


def percentiles(ms):
    ms = sorted(ms)
    pick = lambda q: ms[min(len(ms) - 1, int(q * len(ms)))]
    return f"p50 {pick(0.5):7.2f}  p95 {pick(0.95):7.2f}  p99 {pick(0.99):7.2f}  max {ms[-1]:7.2f} ms"


def probe(stub, session_id, metrics, probes, interval_s):
    """One GetSession (and one scrape) every interval_s, so that the probing load does not depend on the answer."""
    get_ms, scrape_ms = [], []
    next_start = time.perf_counter()
    for _ in range(probes):
        time.sleep(max(0.0, next_start - time.perf_counter()))
        next_start += interval_s
        t = time.perf_counter()
        stub.GetSession(pb.GetSessionRequest(session_id=session_id))
        get_ms.append((time.perf_counter() - t) * 1e3)
        if metrics:
            t = time.perf_counter()
            urllib.request.urlopen(f"http://{metrics}/metrics", timeout=10).read()
            scrape_ms.append((time.perf_counter() - t) * 1e3)
    return get_ms, scrape_ms


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--server", required=True)
    p.add_argument("--metrics", default="", help="host:port of /metrics (empty: skip scrapes)")
    p.add_argument("--frames", required=True)
    p.add_argument("--streams", type=int, default=4)
    p.add_argument("--probes", type=int, default=200)
    p.add_argument("--interval_ms", type=float, default=100, help="one probe every this many ms")
    args = p.parse_args()

    frames = load_frames(args.frames)
    channel = grpc.insecure_channel(args.server, options=[("grpc.max_receive_message_length", 64 << 20)])
    stub = rpc.DepthServiceStub(channel)
    idle = stub.CreateSession(pb.CreateSessionRequest(options=pb.SessionOptions())).session_id
    get_idle, scrape_idle = probe(stub, idle, args.metrics, args.probes // 4, args.interval_ms / 1e3)
    stub.CloseSession(pb.CloseSessionRequest(session_id=idle))

    # The probed session is one of the busy ones: its state is in a forward pass much of the time.
    stop = threading.Event()
    counts, ids = [0] * args.streams, [""] * args.streams
    threads = [threading.Thread(target=stream_forever, args=(stub, frames, stop, counts, ids, i), daemon=True)
               for i in range(args.streams)]
    for t in threads:
        t.start()
    while sum(counts) < 2 * args.streams:  # every stream is answering
        time.sleep(0.05)
    start, before = time.perf_counter(), sum(counts)
    get_busy, scrape_busy = probe(stub, ids[0], args.metrics, args.probes, args.interval_ms / 1e3)
    fps = (sum(counts) - before) / (time.perf_counter() - start)
    stop.set()
    for t in threads:
        t.join(timeout=30)
    print(f"GetSession, idle server      : {percentiles(get_idle)}")
    print(f"GetSession, {args.streams} busy streams  : {percentiles(get_busy)}   ({fps:.1f} frames/s streamed)")
    if args.metrics:
        print(f"/metrics,   idle server      : {percentiles(scrape_idle)}")
        print(f"/metrics,   {args.streams} busy streams  : {percentiles(scrape_busy)}")


if __name__ == "__main__":
    main()
