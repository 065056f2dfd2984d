#!/usr/bin/env python3
"""Example Python client for the depth service (stubs generated from proto/depth/v1/depth_service.proto).

Streams a folder of PNG/JPEG frames (for a video, extract its frames first, e.g. with
`depth_client` or any video tool) through one depth session and saves each answer as a KITTI
uint16 depth PNG (depth = value / 256 m).

    PYTHONPATH=build/python /usr/bin/python3 client/python/stream_frames.py \
        --server 127.0.0.1:50051 --input DIR --out OUT [--model NAME] [--token T]

Needs Debian's python3-grpcio and python3-protobuf; no other dependency.
"""
import argparse
import os
import sys
import time

import grpc

from depth.v1 import depth_service_pb2 as pb
from depth.v1 import depth_service_pb2_grpc as rpc


def requests(session_options, files):
    yield pb.StreamRequest(open=pb.OpenSession(options=session_options))
    for index, path in enumerate(files):
        with open(path, "rb") as f:
            data = f.read()
        image = pb.Image(png=data) if path.lower().endswith(".png") else pb.Image(jpeg=data)
        yield pb.StreamRequest(frame=pb.Frame(frame_index=index, timestamp_s=index / 10.0, image=image))


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--server", default="127.0.0.1:50051")
    parser.add_argument("--input", required=True, help="folder of .png/.jpg frames, sorted by name")
    parser.add_argument("--out", required=True)
    parser.add_argument("--model", default="")
    parser.add_argument("--token", default="")
    parser.add_argument("--max_frames", type=int, default=0)
    args = parser.parse_args()

    if not os.path.isdir(args.input):
        parser.error(f"--input {args.input} is not a directory of frames")
    files = sorted(os.path.join(args.input, n) for n in os.listdir(args.input)
                   if n.lower().endswith((".png", ".jpg", ".jpeg")))
    if args.max_frames > 0:
        files = files[: args.max_frames]
    if not files:
        parser.error(f"{args.input} holds no .png or .jpg frames")
    os.makedirs(args.out, exist_ok=True)

    metadata = [("authorization", f"Bearer {args.token}")] if args.token else []
    with grpc.insecure_channel(args.server) as channel:
        stub = rpc.DepthServiceStub(channel)
        options = pb.SessionOptions(model=args.model, format=pb.DEPTH_KITTI_PNG)
        start = time.time()
        answered = 0
        try:
            for response in stub.StreamDepth(requests(options, files), metadata=metadata):
                if response.HasField("session"):
                    s = response.session
                    print(f"session {s.session_id} on {s.model}@{s.model_version} "
                          f"({'metric' if s.metric else 'relative'} depth)")
                    continue
                depth = response.depth
                name = os.path.splitext(os.path.basename(files[depth.frame_index]))[0] + ".png"
                with open(os.path.join(args.out, name), "wb") as f:
                    f.write(depth.data)
                answered += 1
                t = depth.timing
                print(f"frame {depth.frame_index}: {depth.width}x{depth.height}, infer {t.infer_us / 1000:.1f} ms, "
                      f"batch {t.batch_size}")
        except grpc.RpcError as e:
            print(f"stream_frames: {e.code().name}: {e.details()}", file=sys.stderr)
            return 1
        elapsed = time.time() - start
        print(f"{answered} frames in {elapsed:.1f} s; depth PNGs in {args.out}")
    return 0 if answered == len(files) else 1


if __name__ == "__main__":
    sys.exit(main())
