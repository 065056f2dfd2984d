"""Online adaptation's cost: the round trip of one 10 Hz session frozen and adapting (the server's
default adaptation options), for each model that adapts, on one depth_server on this machine. The
load generator (`depth_client bench --fps`) runs on the same machine.

    /usr/bin/python3 scripts/adaptation_bench.py [--build build] [--frames 150] [--out out/bench]

Each model: the server runs flat out for a moment first; then one frozen session, one adapting
session, one frozen session again (the two frozen runs bracket the adapting one), each --frames
frames at --fps; then (camera-only models) an adapting session streams 30 frames and is exported:
the bytes its adaptation holds and the snapshot's size. Prints each run and writes
out/bench/adaptation.md with p50 / p99, the adapting/frozen ratio of the p50s and the sizes.
"""
import argparse
import os
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from contention_bench import ROOT, Server, bench  # noqa: E402
from capacity_bench import DRIVE, model_source  # noqa: E402


def snapshot_size(build, port, model, clip, frames=30):
    """Streams `frames` frames of the clip through one adapting session, then exports it: the
    session's adaptation_steps and adaptation_bytes (GetSession) and the snapshot's size in bytes."""
    sys.path.insert(0, os.path.join(build, "python"))
    import cv2
    import grpc
    from depth.v1 import depth_service_pb2 as pb
    from depth.v1 import depth_service_pb2_grpc as rpc

    capture = cv2.VideoCapture(clip)
    images = []
    while len(images) < frames:
        ok, bgr = capture.read()
        if not ok:
            break
        images.append(cv2.imencode(".jpg", bgr)[1].tobytes())
    options = pb.SessionOptions(model=model, format=pb.DEPTH_FLOAT16, adaptation=pb.AdaptationOptions(enabled=True))

    def requests():
        yield pb.StreamRequest(open=pb.OpenSession(options=options))
        for i, jpeg in enumerate(images):
            yield pb.StreamRequest(frame=pb.Frame(frame_index=i, timestamp_s=i / 10.0, image=pb.Image(jpeg=jpeg)))

    with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
        stub = rpc.DepthServiceStub(channel)
        session_id = None
        for response in stub.StreamDepth(requests()):
            if response.HasField("session"):
                session_id = response.session.session_id
        info = stub.GetSession(pb.GetSessionRequest(session_id=session_id))
        blob = stub.ExportSession(pb.ExportSessionRequest(session_id=session_id)).blob
        stub.CloseSession(pb.CloseSessionRequest(session_id=session_id))
    return info.adaptation_steps, info.adaptation_bytes, len(blob)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--build", default=os.path.join(ROOT, "build"))
    # selfsup-recurrent adapts once its file carries its pose network (docs/SERVING.md, "Online adaptation").
    ap.add_argument("--models", default="completion-recurrent")
    ap.add_argument("--clip", default=os.path.join(ROOT, "demo", "solid_white_right_tail.mp4"))
    ap.add_argument("--drive", default=DRIVE, help="KITTI raw drive for models that take LiDAR")
    ap.add_argument("--fps", type=float, default=10)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=os.path.join(ROOT, "out", "bench"))
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    rows = []
    with tempfile.TemporaryDirectory(prefix="adaptation_bench.") as work:
        for model in a.models.split(","):
            source = model_source(model, a.drive, a.clip)
            if source is None:
                continue
            lidar = len(source) > 1
            with Server(a.build, work, "server", "inherit", a.threads) as server:
                bench(a.build, server.port, [*source, f"--model={model}", "--sessions=2", "--frames=30"])
                runs = {}
                for name, extra in (("frozen", []), ("adapting", ["--adapt"]), ("frozen again", [])):
                    r = bench(a.build, server.port, [*source, f"--model={model}", "--sessions=1",
                                                     f"--frames={a.frames}", f"--fps={a.fps}", *extra])
                    runs[name] = r
                    print(f"{model}: {name:12s}: round trip p50 {r['p50_ms']:6.1f} p95 {r['p95_ms']:6.1f} "
                          f"p99 {r['p99_ms']:6.1f} ms, {r['frames_per_s']:5.1f} frames/s", flush=True)
                size = None if lidar else snapshot_size(a.build, server.port, model, a.clip)
            if size:
                print(f"{model}: after 30 frames: {size[0]} steps, adaptation holds {size[1] / 1e6:.1f} MB, "
                      f"snapshot {size[2] / 1e6:.2f} MB", flush=True)
            frozen_p50 = (runs["frozen"]["p50_ms"] + runs["frozen again"]["p50_ms"]) / 2
            rows.append((model, "camera + 8 LiDAR lines" if lidar else "camera", runs, frozen_p50, size))

    with open(os.path.join(a.out, "adaptation.md"), "w") as f:
        f.write(f"One {a.fps:g} Hz session, {a.frames} frames, frozen and adapting (server defaults: a step "
                f"every 5 frames on one worker thread at most half busy), {a.threads} LibTorch threads, client on "
                "the same machine.\n\n")
        f.write("| model | input | frozen p50 / p99 (ms) | adapting p50 / p99 (ms) | frozen again p50 / p99 (ms) "
                "| adapting p50 / frozen p50 | held / snapshot (MB) |\n|---|---|---|---|---|---|---|\n")
        for model, kind, runs, frozen_p50, size in rows:
            cells = " | ".join(f"{runs[n]['p50_ms']:.1f} / {runs[n]['p99_ms']:.1f}"
                               for n in ("frozen", "adapting", "frozen again"))
            held = f"{size[1] / 1e6:.1f} / {size[2] / 1e6:.2f}" if size else "-"
            f.write(f"| {model} | {kind} | {cells} | {runs['adapting']['p50_ms'] / frozen_p50:.2f} | {held} |\n")
    print(f"adaptation_bench: wrote {a.out}/adaptation.md")


if __name__ == "__main__":
    main()
