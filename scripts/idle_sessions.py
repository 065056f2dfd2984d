#!/usr/bin/python3
"""Memory per session of a real depth_server, on loopback.

Starts build/server/depth_server with the shipped models on a free port (a temporary config: room
for the sessions, no creation rate limit, sessions kept for an hour), then:
  1. opens N sessions that each stream one 1242x375 frame (drive 0005's first image, JPEG) and read
     its float32 answer, then end their stream: idle sessions, resumable, each keeping the answer
     for replay; the server's RSS is sampled every --every sessions;
  2. creates M sessions that never stream (CreateSession);
  3. checks every session is still held (GetSession) and that a sample of the idle ones, resumed
     awaiting their frame, get the same answer replayed byte for byte.
Prints RSS per idle and per never-streamed session (the slope of RSS over the count) and writes
OUT/idle_rss.csv. Bounded: every call has a deadline. With --speed_mps the frame carries odometry, so
each idle session also keeps that frame for the next one's motion alignment.

    PYTHONPATH=build/python /usr/bin/python3 scripts/idle_sessions.py [--sessions 10000] [--speed_mps 10] [--out out/bench]
"""
import argparse
import os
import random
import sys
import tempfile
import time
import zlib

import cv2
import grpc

from depth.v1 import depth_service_pb2 as pb
from depth.v1 import depth_service_pb2_grpc as rpc
from local_server import LocalServer

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MODEL = "selfsup-recurrent"
FRAME = os.path.join(ROOT, "..", "shared", "data", "kitti_raw", "2011_09_26", "2011_09_26_drive_0005_sync",
                     "image_02", "data", "0000000000.jpg")


def slope(points):
    """Least-squares slope of (x, y) points."""
    n = len(points)
    mx = sum(x for x, _ in points) / n
    my = sum(y for _, y in points) / n
    sxx = sum((x - mx) ** 2 for x, _ in points)
    return sum((x - mx) * (y - my) for x, y in points) / sxx if sxx else 0.0


def one_frame_session(stub, jpeg, speed_mps=None):
    """Opens a session, streams one frame, reads the answer, ends the stream. Returns (info, answer)."""
    frame = pb.Frame(frame_index=0, image=pb.Image(jpeg=jpeg))
    if speed_mps is not None:
        frame.speed_mps = speed_mps
    requests = [pb.StreamRequest(open=pb.OpenSession(options=pb.SessionOptions(model=MODEL))),
                pb.StreamRequest(frame=frame)]
    responses = list(stub.StreamDepth(iter(requests), timeout=60))
    if len(responses) != 2 or not responses[0].HasField("session") or not responses[1].HasField("depth"):
        raise RuntimeError(f"unexpected stream: {[r.WhichOneof('kind') for r in responses]}")
    return responses[0].session, responses[1]


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--build", default=os.path.join(ROOT, "build"))
    p.add_argument("--sessions", type=int, default=10000)
    p.add_argument("--never_streamed", type=int, default=2000)
    p.add_argument("--every", type=int, default=500)
    p.add_argument("--replays", type=int, default=20)
    p.add_argument("--speed_mps", type=float, default=None, help="odometry with the frame (kept for alignment)")
    p.add_argument("--out", default=os.path.join(ROOT, "out", "bench"))
    a = p.parse_args()
    os.makedirs(a.out, exist_ok=True)
    if not os.path.exists(FRAME):
        sys.exit(f"idle_sessions: no frame at {FRAME}")
    jpeg = open(FRAME, "rb").read()
    total = a.sessions + a.never_streamed
    with tempfile.TemporaryDirectory(prefix="idle_sessions.") as tmp:
        config = os.path.join(tmp, "server.textproto")
        with open(config, "w") as f:
            f.write(f'model_dir: "{os.path.join(ROOT, "deploy", "models")}"\n'
                    f'default_model: "{MODEL}"\nthreads: 2\nmax_batch: 8\n'
                    f"max_sessions: {total + 16}\nmax_sessions_per_identity: {total + 16}\n"
                    "session_creations_per_second: 0\nidle_timeout_s: 3600\nresume_ttl_s: 3600\n")
        try:
            server = LocalServer(a.build, [f"--config={config}", "--metrics_listen=off"],
                                 os.path.join(a.out, "idle_sessions_server.log"))
        except RuntimeError as e:
            sys.exit(f"idle_sessions: {e}")
        try:
            port = server.port
            channel = grpc.insecure_channel(f"127.0.0.1:{port}", [("grpc.max_receive_message_length", 64 << 20)])
            stub = rpc.DepthServiceStub(channel)
            # Warm up (first forward passes, allocator pools) on sessions that are closed again.
            for _ in range(20):
                info, _ = one_frame_session(stub, jpeg)
                stub.CloseSession(pb.CloseSessionRequest(session_id=info.session_id), timeout=10)
            base = server.rss_mb()
            rows = [("idle", 0, base)]
            kept = []  # (info, crc of the answer)
            t0 = time.monotonic()
            for i in range(1, a.sessions + 1):
                info, answer = one_frame_session(stub, jpeg, a.speed_mps)
                if random.random() < 4 * a.replays / a.sessions:
                    kept.append((info, zlib.crc32(answer.SerializeToString())))
                if i % a.every == 0 or i == a.sessions:
                    rows.append(("idle", i, server.rss_mb()))
                    print(f"idle_sessions: {i} idle sessions, RSS {rows[-1][2]:.0f} MB "
                          f"({time.monotonic() - t0:.0f} s)", flush=True)
            idle_rss = server.rss_mb()
            for i in range(1, a.never_streamed + 1):
                stub.CreateSession(pb.CreateSessionRequest(options=pb.SessionOptions(model=MODEL)), timeout=10)
                if i % a.every == 0 or i == a.never_streamed:
                    rows.append(("never_streamed", i, server.rss_mb()))
            # Every session is still held; a sample of the idle ones replays its answer exactly.
            listed = 0
            for info, _ in kept:
                stub.GetSession(pb.GetSessionRequest(session_id=info.session_id), timeout=10)
                listed += 1
            replayed = 0
            for info, crc in random.sample(kept, min(a.replays, len(kept))):
                resume = pb.StreamRequest(resume=pb.ResumeSession(session_id=info.session_id,
                                                                  resume_token=info.resume_token,
                                                                  awaiting_frame_index=0))
                responses = list(stub.StreamDepth(iter([resume]), timeout=60))
                if len(responses) == 2 and zlib.crc32(responses[1].SerializeToString()) == crc:
                    replayed += 1
            held = server.alive()
        finally:
            server.stop()
    with open(os.path.join(a.out, "idle_rss.csv"), "w") as f:
        f.write("kind,sessions,rss_mb\n")
        for kind, n, mb in rows:
            f.write(f"{kind},{n},{mb:.1f}\n")
    idle = [(n, mb) for kind, n, mb in rows if kind == "idle"]
    never = [(n, mb - idle_rss) for kind, n, mb in rows if kind == "never_streamed"] + [(0, 0.0)]
    odometry = f", odometry {a.speed_mps} m/s" if a.speed_mps is not None else ""
    print(f"idle_sessions: {a.sessions} idle sessions (one 1242x375 float32 answer each{odometry}): RSS {base:.0f} -> "
          f"{idle_rss:.0f} MB, {1024 * slope(idle):.0f} KB per idle session (slope); {a.never_streamed} "
          f"never-streamed sessions: {1024 * slope(never):.1f} KB each; server alive: {held}; "
          f"{listed}/{len(kept)} sampled sessions held, {replayed}/{min(a.replays, len(kept))} replays "
          "byte-identical")
    if not held or listed != len(kept) or replayed != min(a.replays, len(kept)):
        sys.exit(1)


if __name__ == "__main__":
    main()
