#!/usr/bin/env python3
"""Example Python client for the depth service (stubs generated from proto/depth/v1/depth_service.proto).

Streams a video file (anything OpenCV's FFmpeg backend reads) or a folder of PNG/JPEG frames
through one depth session and saves each answer as a KITTI uint16 depth PNG (depth = value / 256 m),
named like the input frame (folders) or by frame number (videos).

    PYTHONPATH=build/python /usr/bin/python3 client/python/stream_depth.py \
        --server 127.0.0.1:50051 --input VIDEO_OR_DIR --out OUT [--model NAME] [--token T] [--max_frames N]

Needs Debian's python3-grpcio, python3-protobuf and (for video files) python3-opencv.
"""
import argparse
import os
import sys
import time

import grpc

from depth.v1 import depth_service_pb2 as pb
from depth.v1 import depth_service_pb2_grpc as rpc


def folder_frames(path, max_frames):
    """(name, Image) for each .png/.jpg in the folder, sorted by name; the files are sent as they are."""
    names = sorted(n for n in os.listdir(path) if n.lower().endswith((".png", ".jpg", ".jpeg")))
    if max_frames > 0:
        names = names[:max_frames]
    for name in names:
        with open(os.path.join(path, name), "rb") as f:
            data = f.read()
        image = pb.Image(png=data) if name.lower().endswith(".png") else pb.Image(jpeg=data)
        yield os.path.splitext(name)[0], image


def video_frames(capture, max_frames):
    """(name, Image) for each decoded video frame, re-encoded as JPEG (quality 95) for the wire."""
    import cv2

    index = 0
    while max_frames <= 0 or index < max_frames:
        ok, bgr = capture.read()
        if not ok:
            return
        ok, jpeg = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 95])
        if not ok:
            raise RuntimeError(f"could not encode frame {index}")
        yield f"{index:06d}", pb.Image(jpeg=jpeg.tobytes())
        index += 1


def open_input(parser, args):
    """The frame generator and the frames-per-second of the input (10 for folders)."""
    if os.path.isdir(args.input):
        if not any(n.lower().endswith((".png", ".jpg", ".jpeg")) for n in os.listdir(args.input)):
            parser.error(f"{args.input} holds no .png or .jpg frames")
        return folder_frames(args.input, args.max_frames), 10.0
    if not os.path.isfile(args.input):
        parser.error(f"--input {args.input} is neither a video file nor a directory of frames")
    try:
        import cv2
    except ImportError:
        parser.error("video input needs OpenCV for Python (Debian: python3-opencv)")
    capture = cv2.VideoCapture(args.input)
    if not capture.isOpened():
        parser.error(f"--input {args.input}: OpenCV cannot read it as a video")
    fps = capture.get(cv2.CAP_PROP_FPS)
    return video_frames(capture, args.max_frames), fps if fps > 0 else 10.0


def requests(session_options, frames, fps, names):
    yield pb.StreamRequest(open=pb.OpenSession(options=session_options))
    for index, (name, image) in enumerate(frames):
        names.append(name)
        yield pb.StreamRequest(frame=pb.Frame(frame_index=index, timestamp_s=index / fps, image=image))


def percentile(values, q):
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q / 100.0 * len(ordered)))] if ordered else 0.0


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--server", default="127.0.0.1:50051")
    parser.add_argument("--input", required=True, help="a video file, or a folder of .png/.jpg frames sorted by name")
    parser.add_argument("--out", required=True, help="folder for the depth PNGs")
    parser.add_argument("--model", default="", help="model name on the server (default: the server's default)")
    parser.add_argument("--token", default="", help="bearer token, when the server requires one")
    parser.add_argument("--max_frames", type=int, default=0, help="stop after this many frames (0 = all)")
    args = parser.parse_args()
    if args.max_frames < 0:
        parser.error("--max_frames must be >= 0")

    frames, fps = open_input(parser, args)
    os.makedirs(args.out, exist_ok=True)
    metadata = [("authorization", f"Bearer {args.token}")] if args.token else []
    names = []  # filled as frames are sent; an answer always follows its frame
    latencies_ms = []
    with grpc.insecure_channel(args.server) as channel:
        stub = rpc.DepthServiceStub(channel)
        options = pb.SessionOptions(model=args.model, format=pb.DEPTH_KITTI_PNG)
        start = time.time()
        try:
            for response in stub.StreamDepth(requests(options, frames, fps, names), metadata=metadata):
                if response.HasField("session"):
                    s = response.session
                    print(f"session {s.session_id} on {s.model}@{s.model_version} "
                          f"({'metric' if s.metric else 'relative'} depth)")
                    continue
                depth = response.depth
                with open(os.path.join(args.out, names[depth.frame_index] + ".png"), "wb") as f:
                    f.write(depth.data)
                t = depth.timing
                latencies_ms.append((t.decode_us + t.queue_us + t.infer_us + t.encode_us) / 1000.0)
                print(f"\rframe {depth.frame_index + 1}: {depth.width}x{depth.height}, "
                      f"server {latencies_ms[-1]:.1f} ms, batch {t.batch_size}", end="", flush=True)
        except grpc.RpcError as e:
            print(f"\nstream_depth: {e.code().name}: {e.details()}", file=sys.stderr)
            return 1
        elapsed = time.time() - start
    answered = len(latencies_ms)
    print(f"\n{answered} of {len(names)} frames in {elapsed:.1f} s ({answered / max(elapsed, 1e-9):.1f} fps); "
          f"server time p50 {percentile(latencies_ms, 50):.1f} ms, p95 {percentile(latencies_ms, 95):.1f} ms; "
          f"depth PNGs in {args.out}")
    return 0 if answered == len(names) and answered > 0 else 1


if __name__ == "__main__":
    sys.exit(main())
