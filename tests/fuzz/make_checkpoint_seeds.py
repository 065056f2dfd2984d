#!/usr/bin/env python3
"""Writes the seeds of fuzz_checkpoint_parse to tests/fuzz/corpus/fuzz_checkpoint_parse/: small
checkpoint files (proto/depth/v1/checkpoint.proto framing: magic, format version, header length,
header, payload) without their trailing CRC-32, which the fuzz target appends. A real model is
megabytes; these hold a valid header and a few tensors of every stored type.

    /usr/bin/python3 tests/fuzz/make_checkpoint_seeds.py
"""
import os
import struct
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def main():
    with tempfile.TemporaryDirectory() as gen:
        subprocess.run(["protoc", f"-I{ROOT}/proto", f"--python_out={gen}", "depth/v1/checkpoint.proto",
                        "depth/v1/model.proto"], check=True)
        sys.path.insert(0, gen)
        from depth.v1 import checkpoint_pb2, model_pb2
        out = os.path.join(ROOT, "tests/fuzz/corpus/fuzz_checkpoint_parse")
        os.makedirs(out, exist_ok=True)

        def write(name, header, payload):
            body = header.SerializeToString()
            data = b"RDEPTHCK" + struct.pack("<IQ", 1, len(body)) + body + payload
            with open(os.path.join(out, name), "wb") as f:
                f.write(data)

        header = checkpoint_pb2.CheckpointHeader()
        m = header.model
        m.setting = model_pb2.COMPLETION
        m.variant = model_pb2.RECURRENT
        m.input_height, m.input_width, m.lstm_hidden_channels = 64, 96, 8
        header.training.model_version = "seed"
        payload = b""

        def add(name, dtype, shape, data, **extra):
            nonlocal payload
            rec = header.tensors.add(name=name, dtype=dtype, shape=shape, offset=len(payload), size_bytes=len(data))
            for k, v in extra.items():
                if k == "channel_scales":
                    rec.channel_scales.extend(v)
                else:
                    setattr(rec, k, v)
            payload += data

        add("depth.encoder.w", checkpoint_pb2.FLOAT32, [2, 3], struct.pack("<6f", *range(6)))
        add("depth.decoder.b", checkpoint_pb2.FLOAT16, [4], struct.pack("<4e", 0.5, -1, 2, 0))
        add("depth.q_channel", checkpoint_pb2.INT8, [2, 2], bytes([1, 255, 127, 0]), channel_scales=[0.5, 0.25])
        add("depth.q_tensor", checkpoint_pb2.INT8, [3], bytes([3, 2, 1]), scale=0.125)
        add("extra.step", checkpoint_pb2.INT64, [1], struct.pack("<q", 1400))
        add("extra.bf16", checkpoint_pb2.BFLOAT16, [2], b"\x80\x3f\x00\x40")
        write("tensors_of_every_type", header, payload)
        del header.tensors[:]
        header.has_pose_net = True
        write("header_only", header, b"")
        print(f"seeds written to {out}")


if __name__ == "__main__":
    main()
