#!/usr/bin/python3
"""Load and soak of a real depth_server on loopback: normal clients beside hostile ones.

Starts build/server/depth_server with the shipped models on a free port, then at once:
  - N normal clients, each streaming F frames of the dashcam clip (one session each, BLOCK policy:
    send a frame, wait for its answer), checking every answer arrives once and in order;
  - clients that open a stream, send frames and never read an answer;
  - clients that open a session and then sit idle on the stream;
  - a decompression-bomb mix: PNGs declaring 20000 x 20000 pixels, sent again and again (each must
    be refused with INVALID_ARGUMENT before any decoding).
It samples the server's RSS every 0.5 s, and from its /metrics what tcmalloc holds (bytes allocated,
freed bytes kept mapped: RSS alone cannot tell a leak from an allocator's high-water mark), and
writes OUT/rss.csv, OUT/rss.png (all three over time) and
OUT/summary.txt: errors by class, frames answered exactly once in order, the normal clients'
round trip p50/p99, throughput, RSS after warm-up and at the end. Bounded: every wait has a timeout.

    PYTHONPATH=build/python /usr/bin/python3 scripts/soak.py [--streams 64 --frames 300] [--out out/soak]
"""
import argparse
import os
import struct
import sys
import threading
import time
import urllib.request
import zlib

import cv2
import grpc
import numpy as np

from depth.v1 import depth_service_pb2 as pb
from depth.v1 import depth_service_pb2_grpc as rpc
from local_server import LocalServer, free_port

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MODEL = "selfsup-recurrent"  # a camera-only model: the clip has no sparse depth


def bomb_png(width=20000, height=20000):
    """A small PNG whose header declares width x height RGB pixels (the data is a few rows only)."""
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    rows = zlib.compress(b"\x00" * (1 + 3 * width), 9)  # one filter byte and one row of zeros
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", rows) + chunk(b"IEND", b"")


class Stats:
    def __init__(self):
        self.lock = threading.Lock()
        self.errors = {}
        self.latencies = []
        self.answered = 0
        self.in_order_clients = 0
        self.bombs_refused = 0

    def error(self, what):
        with self.lock:
            self.errors[what] = self.errors.get(what, 0) + 1


def normal_client(channel, frames, stats, deadline_s):
    stub = rpc.DepthServiceStub(channel)
    opened = pb.StreamRequest(open=pb.OpenSession(options=pb.SessionOptions(model=MODEL, format=pb.DEPTH_KITTI_PNG)))
    lock = threading.Condition()
    queue = [opened]
    done = [False]

    def gen():
        while True:
            with lock:
                while not queue and not done[0]:
                    lock.wait(timeout=1.0)
                if done[0] and not queue:
                    return
                item = queue.pop(0)
            yield item

    indices = []
    try:
        responses = stub.StreamDepth(gen(), timeout=deadline_s)
        first = next(responses)
        if not first.HasField("session"):
            stats.error("normal: no session info")
            return
        for i, jpeg in enumerate(frames):
            t0 = time.monotonic()
            with lock:
                queue.append(pb.StreamRequest(frame=pb.Frame(frame_index=i, image=pb.Image(jpeg=jpeg))))
                lock.notify()
            r = next(responses)
            ms = (time.monotonic() - t0) * 1000.0
            indices.append(r.depth.frame_index)
            with stats.lock:
                stats.latencies.append(ms)
                stats.answered += 1
        with lock:
            done[0] = True
            lock.notify()
        for _ in responses:
            pass
    except grpc.RpcError as e:
        stats.error(f"normal: {e.code().name}")
    except StopIteration:
        stats.error("normal: stream ended early")
    if indices == list(range(len(frames))):
        with stats.lock:
            stats.in_order_clients += 1
    else:
        stats.error("normal: answers not exactly once in order")


def never_reading_client(channel, frames, stop):
    """Opens a stream, sends frames and never reads an answer (BLOCK: the server stops reading)."""
    stub = rpc.DepthServiceStub(channel)

    def gen():
        yield pb.StreamRequest(open=pb.OpenSession(options=pb.SessionOptions(model=MODEL)))
        for i, jpeg in enumerate(frames):
            if stop.is_set():
                return
            yield pb.StreamRequest(frame=pb.Frame(frame_index=i, image=pb.Image(jpeg=jpeg)))
        stop.wait(timeout=3600)

    call = stub.StreamDepth(gen())
    stop.wait(timeout=3600)
    call.cancel()


def idle_client(channel, stop):
    stub = rpc.DepthServiceStub(channel)

    def gen():
        yield pb.StreamRequest(open=pb.OpenSession(options=pb.SessionOptions(model=MODEL)))
        stop.wait(timeout=3600)

    call = stub.StreamDepth(gen())
    try:
        next(call)  # the session info; then nothing
    except grpc.RpcError:
        pass
    stop.wait(timeout=3600)
    call.cancel()


def bomb_client(channel, stop, stats):
    """One session, resumed again and again with a bomb frame (a refused frame ends the stream but
    leaves the session for its client to resume, as a real client would)."""
    stub = rpc.DepthServiceStub(channel)
    bomb = bomb_png()
    first = pb.StreamRequest(open=pb.OpenSession(options=pb.SessionOptions(model=MODEL)))
    while not stop.is_set():
        reqs = [first, pb.StreamRequest(frame=pb.Frame(frame_index=0, image=pb.Image(png=bomb)))]
        try:
            call = stub.StreamDepth(iter(reqs), timeout=30)
            info = next(call).session
            first = pb.StreamRequest(resume=pb.ResumeSession(session_id=info.session_id,
                                                             resume_token=info.resume_token or
                                                             first.resume.resume_token))
            for _ in call:
                pass
            stats.error("bomb: accepted")
            continue
        except StopIteration:
            stats.error("bomb: stream ended without a status")
            continue
        except grpc.RpcError as e:
            if e.code() == grpc.StatusCode.INVALID_ARGUMENT:
                with stats.lock:
                    stats.bombs_refused += 1
            else:
                stats.error(f"bomb: {e.code().name}")
        stop.wait(timeout=0.05)


def read_heap(metrics_port):
    """(allocated MB, free-but-mapped MB, sessions held) from the server's /metrics; NaN if unreadable."""
    values = {}
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=2) as r:
            for line in r.read().decode().splitlines():
                name, _, value = line.partition(" ")
                if name in ("depth_heap_allocated_bytes", "depth_heap_free_bytes", "depth_active_sessions"):
                    values[name] = float(value)
    except OSError:
        pass
    nan = float("nan")
    return (values.get("depth_heap_allocated_bytes", nan) / 2**20, values.get("depth_heap_free_bytes", nan) / 2**20,
            values.get("depth_active_sessions", nan))


SERIES = [(1, "RSS", (200, 60, 0)), (2, "allocated (tcmalloc)", (40, 150, 40)), (3, "freed, kept mapped", (0, 130, 230))]


def plot(samples, path, marks):
    """RSS and tcmalloc's allocated and kept-free bytes over time as a PNG (OpenCV drawing: no
    plotting library on this machine)."""
    w, h, m = 900, 420, 60
    img = np.full((h, w, 3), 255, np.uint8)
    t = [s[0] for s in samples]
    r = [s[1] for s in samples]
    t_max, r_max = max(t[-1], 1e-6), max(max(r) * 1.15, 1.0)
    cv2.rectangle(img, (m, 20), (w - 20, h - m), (0, 0, 0), 1)

    def xy(tt, rr):
        return int(m + (w - 20 - m) * tt / t_max), int(h - m - (h - m - 20) * rr / r_max)

    for k in range(5):
        rr = r_max * k / 4
        cv2.putText(img, f"{rr:.0f}", (5, xy(0, rr)[1] + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
        tt = t_max * k / 4
        cv2.putText(img, f"{tt:.0f}s", (xy(tt, 0)[0] - 10, h - m + 20), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    for column, label, colour in SERIES:
        for a, b in zip(samples, samples[1:]):
            if a[column] == a[column] and b[column] == b[column]:  # skip NaN (metrics not read)
                cv2.line(img, xy(a[0], a[column]), xy(b[0], b[column]), colour, 2)
    for k, (_, label, colour) in enumerate(SERIES):
        cv2.putText(img, label, (w - 230, 60 + 18 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1)
    for tt, label in marks:
        x = xy(tt, 0)[0]
        cv2.line(img, (x, 20), (x, h - m), (120, 120, 120), 1)
        cv2.putText(img, label, (x + 3, 35), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (90, 90, 90), 1)
    cv2.putText(img, "depth_server memory (MB) over time, soak run", (m, h - 15), cv2.FONT_HERSHEY_SIMPLEX, 0.55,
                (0, 0, 0), 1)
    cv2.imwrite(path, img)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--build", default=os.path.join(ROOT, "build"))
    p.add_argument("--streams", type=int, default=64)
    p.add_argument("--frames", type=int, default=300)
    p.add_argument("--never_reading", type=int, default=8)
    p.add_argument("--idle", type=int, default=16)
    p.add_argument("--bombs", type=int, default=4)
    p.add_argument("--clip", default=os.path.join(ROOT, "..", "shared", "data", "video", "solidWhiteRight.mp4"))
    p.add_argument("--out", default=os.path.join(ROOT, "out", "soak"))
    p.add_argument("--timeout_s", type=float, default=1800)
    a = p.parse_args()
    os.makedirs(a.out, exist_ok=True)

    cap = cv2.VideoCapture(a.clip)
    frames = []
    while len(frames) < a.frames:
        ok, bgr = cap.read()
        if not ok:
            if not frames:
                sys.exit(f"soak: cannot read {a.clip}")
            cap.set(cv2.CAP_PROP_POS_FRAMES, 0)  # loop the clip
            continue
        frames.append(cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes())

    total = a.streams + a.never_reading + a.idle + a.bombs
    try:
        metrics_port = free_port()
        server = LocalServer(a.build, [f"--model_dir={os.path.join(ROOT, 'deploy', 'models')}", "--threads=2",
                                       "--max_batch=8", f"--metrics_listen=127.0.0.1:{metrics_port}"],
                             os.path.join(a.out, "server.log"))
    except RuntimeError as e:
        sys.exit(f"soak: {e}")
    port = server.port
    try:
        channel_args = [("grpc.max_receive_message_length", 64 << 20)]
        samples, marks = [], []
        t_start = time.monotonic()
        sampling = threading.Event()

        def sample():
            while not sampling.is_set():
                samples.append((time.monotonic() - t_start, server.rss_mb(), *read_heap(metrics_port)))
                sampling.wait(timeout=0.5)

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        time.sleep(2)
        stats, stop = Stats(), threading.Event()
        # Each client its own channel (its own HTTP/2 connection), as separate vehicles would have.
        threads = []
        for _ in range(a.never_reading):
            threads.append(threading.Thread(target=never_reading_client,
                                            args=(grpc.insecure_channel(f"127.0.0.1:{port}", channel_args),
                                                  frames, stop), daemon=True))
        for _ in range(a.idle):
            threads.append(threading.Thread(target=idle_client,
                                            args=(grpc.insecure_channel(f"127.0.0.1:{port}", channel_args), stop),
                                            daemon=True))
        for _ in range(a.bombs):
            threads.append(threading.Thread(target=bomb_client,
                                            args=(grpc.insecure_channel(f"127.0.0.1:{port}", channel_args), stop,
                                                  stats), daemon=True))
        normal = [threading.Thread(target=normal_client,
                                   args=(grpc.insecure_channel(f"127.0.0.1:{port}", channel_args), frames, stats,
                                         a.timeout_s), daemon=True) for _ in range(a.streams)]
        marks.append((time.monotonic() - t_start, "clients start"))
        for t in threads + normal:
            t.start()
        t_load = time.monotonic()
        for t in normal:
            t.join(timeout=max(1.0, a.timeout_s - (time.monotonic() - t_load)))
        load_s = time.monotonic() - t_load
        marks.append((time.monotonic() - t_start, "normal clients done"))
        stop.set()
        time.sleep(3)
        marks.append((time.monotonic() - t_start, "all closed"))
        time.sleep(5)
        sampling.set()
        sampler.join()
    finally:
        server.stop()

    with open(os.path.join(a.out, "rss.csv"), "w") as f:
        f.write("seconds,rss_mb,allocated_mb,free_mapped_mb,sessions\n")
        for t, r, allocated, free, held in samples:
            f.write(f"{t:.2f},{r:.1f},{allocated:.1f},{free:.1f},{held:.0f}\n")
    plot(samples, os.path.join(a.out, "rss.png"), marks)
    lat = sorted(stats.latencies)
    pct = (lambda q: lat[min(len(lat) - 1, int(q / 100.0 * len(lat)))]) if lat else (lambda q: float("nan"))
    warm = [r for t, r, *_ in samples if marks[0][0] + 10 <= t <= marks[1][0]]
    in_load = [x for x in samples if marks[0][0] + 10 <= x[0] <= marks[1][0]]

    def heap_line(label, x):
        return f"{label}: RSS {x[1]:.0f} MB, allocated {x[2]:.0f} MB, freed but mapped {x[3]:.0f} MB, {x[4]:.0f} sessions"
    lines = [
        f"soak {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}: {a.streams} normal streams x {a.frames} frames, "
        f"{a.never_reading} never-reading, {a.idle} idle, {a.bombs} bomb clients ({total} in all)",
        f"normal frames answered: {stats.answered} of {a.streams * a.frames}; clients with every answer once in "
        f"order: {stats.in_order_clients} of {a.streams}",
        f"round trip p50 {pct(50):.0f} ms, p99 {pct(99):.0f} ms; {stats.answered / max(load_s, 1e-9):.1f} frames/s "
        f"over {load_s:.0f} s",
        f"bombs refused with INVALID_ARGUMENT: {stats.bombs_refused}",
        f"errors: {stats.errors if stats.errors else 'none'}",
        f"server RSS: {samples[0][1]:.0f} MB idle, {min(warm) if warm else 0:.0f}-{max(warm) if warm else 0:.0f} MB "
        f"under load after 10 s, {max(x[1] for x in samples):.0f} MB peak, {samples[-1][1]:.0f} MB after the clients left",
    ]
    if in_load:
        lines += [heap_line("10 s into the load", in_load[0]), heap_line("end of the load", in_load[-1])]
    lines.append(heap_line("after the clients left", samples[-1]))
    with open(os.path.join(a.out, "summary.txt"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    ok = not stats.errors and stats.in_order_clients == a.streams
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
