#!/usr/bin/python3
"""The server against an attacker or an unlucky operator, on loopback: real depth_server processes
of this build with the shipped models, real clients. Prints PASS or FAIL per case and writes
OUT/attack.txt (docs/RELIABILITY.md's table comes from it); exits 1 if any case failed.

  flood        400 idle TCP connections to a server whose descriptor limit is 256, held, then
               closed: a new client must be answered within 5 s (gRPC 1.51's accept loop stops at
               EMFILE; the listener watchdog rebuilds it)
  crash-loop   one client identity opens a stream and breaks it 40 times (max_sessions 16, so 8
               per identity): every start must be served
  reflection   reflection is off unless configured: the reflection service must be UNIMPLEMENTED
  wire-size    a session asking for 4096x4096 float32 answers (64 MiB, the message limit) must be
               refused at open with INVALID_ARGUMENT naming the limit
  garbage      random bytes as a StreamDepth message must end the stream with INVALID_ARGUMENT
  outage       `depth_client stream` through a server SIGTERMed after 5 frames and started again
               20 s later on the same port and state_dir: every frame must be written

Bounded: every wait has a timeout. Temporary directories are the script's own (tempfile).

    PYTHONPATH=build/python /usr/bin/python3 scripts/attack.py [--build build] [--out out/attack] [--cases flood,...]
"""
import argparse
import glob
import os
import queue
import resource
import shutil
import socket
import subprocess
import sys
import tempfile
import time

import grpc

from depth.v1 import depth_service_pb2 as pb
from depth.v1 import depth_service_pb2_grpc as rpc
from local_server import LocalServer

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MODELS = os.path.join(ROOT, "deploy", "models")
CLIP = os.path.join(ROOT, "..", "shared", "data", "kitti_raw", "2011_09_26", "2011_09_26_drive_0009_sync", "image_02",
                    "data")


def served_within(port, seconds):
    """Seconds until a fresh channel's ListModels is answered, or None."""
    start = time.monotonic()
    while time.monotonic() - start < seconds:
        channel = grpc.insecure_channel(f"127.0.0.1:{port}", [("grpc.use_local_subchannel_pool", 1)])
        try:
            rpc.DepthServiceStub(channel).ListModels(pb.ListModelsRequest(), timeout=0.5)
            return time.monotonic() - start
        except grpc.RpcError:
            pass
        finally:
            channel.close()
    return None


def config_file(tmp, text):
    path = os.path.join(tmp, "server.textproto")
    with open(path, "w") as f:
        f.write(f'model_dir: "{MODELS}"\ndefault_model: "selfsup-recurrent"\n{text}\n')
    return path


def case_flood(build, tmp):
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (max(soft, min(hard, 4096)), hard))
    with LocalServer(build, [f"--config={config_file(tmp, '')}"], os.path.join(tmp, "flood.log"), nofile=256) as s:
        if served_within(s.port, 5) is None:
            return False, "not served before the flood"
        conns = []
        for _ in range(400):
            c = socket.socket()
            c.setblocking(False)
            c.connect_ex(("127.0.0.1", s.port))
            conns.append(c)
        time.sleep(2)
        for c in conns:
            c.close()
        took = served_within(s.port, 5)
        log = open(s.log_path).read()
        hit = "Too many open files" in log
        if took is None:
            return False, f"deaf after the flood (descriptor limit hit: {hit})"
        return True, f"served {took:.1f} s after 400 connections closed (descriptor limit hit: {hit})"


def open_stream(stub, options=pb.SessionOptions(), timeout=10):
    requests = queue.Queue()
    requests.put(pb.StreamRequest(open=pb.OpenSession(options=options)))
    call = stub.StreamDepth(iter(requests.get, None), timeout=timeout)
    return call, requests, next(call)


def case_crash_loop(build, tmp):
    with LocalServer(build, [f"--config={config_file(tmp, 'max_sessions: 16 resume_ttl_s: 60')}"],
                     os.path.join(tmp, "crash.log")) as s:
        stub = rpc.DepthServiceStub(grpc.insecure_channel(f"127.0.0.1:{s.port}"))
        for start in range(40):
            try:
                call, _, first = open_stream(stub)
                if not first.HasField("session"):
                    return False, f"start {start + 1}: no session"
                call.cancel()  # the client "crashes": its session waits for a resume
            except grpc.RpcError as e:
                return False, f"start {start + 1}: {e.code().name}: {e.details()}"
        return True, "40 starts of one identity served (max_sessions 16, 8 per identity)"


def case_reflection(build, tmp):
    with LocalServer(build, [f"--config={config_file(tmp, '')}"], os.path.join(tmp, "reflection.log")) as s:
        channel = grpc.insecure_channel(f"127.0.0.1:{s.port}")
        call = channel.stream_stream("/grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo",
                                     request_serializer=None, response_deserializer=None)
        try:
            next(call(iter([b"\x3a\x00"]), timeout=5))
            return False, "reflection answered without enable_reflection"
        except grpc.RpcError as e:
            return e.code() == grpc.StatusCode.UNIMPLEMENTED, f"{e.code().name} without enable_reflection"


def case_wire_size(build, tmp):
    with LocalServer(build, [f"--config={config_file(tmp, '')}"], os.path.join(tmp, "wire.log")) as s:
        stub = rpc.DepthServiceStub(grpc.insecure_channel(f"127.0.0.1:{s.port}"))
        try:
            open_stream(stub, pb.SessionOptions(output_width=4096, output_height=4096, format=pb.DEPTH_FLOAT32))
            return False, "a 4096x4096 float32 session opened"
        except grpc.RpcError as e:
            ok = e.code() == grpc.StatusCode.INVALID_ARGUMENT and "message limit" in e.details()
            return ok, f"{e.code().name}: {e.details()[:90]}"


def case_garbage(build, tmp):
    with LocalServer(build, [f"--config={config_file(tmp, '')}"], os.path.join(tmp, "garbage.log")) as s:
        channel = grpc.insecure_channel(f"127.0.0.1:{s.port}")
        call = channel.stream_stream("/depth.v1.DepthService/StreamDepth", request_serializer=None,
                                     response_deserializer=None)
        try:
            answers = list(call(iter([os.urandom(64)]), timeout=5))
            return False, f"ended OK with {len(answers)} answers (gRPC reports an unparseable message as a half-close)"
        except grpc.RpcError as e:
            return e.code() == grpc.StatusCode.INVALID_ARGUMENT, f"{e.code().name}: {e.details()}"


def case_outage(build, tmp):
    state = os.path.join(tmp, "state")
    out = os.path.join(tmp, "outage_out")
    frames = sorted(glob.glob(os.path.join(CLIP, "*.jpg")))
    if len(frames) < 30:
        return False, f"needs the shared drive 0009 ({CLIP})"
    clip = os.path.join(tmp, "clip")
    os.makedirs(clip)
    for f in frames[:30]:
        shutil.copy(f, clip)
    config = config_file(tmp, f'state_dir: "{state}"')
    server = LocalServer(build, [f"--config={config}"], os.path.join(tmp, "outage1.log"))
    port = server.port
    client = subprocess.Popen([os.path.join(build, "client", "depth_client"), "stream", f"--server=127.0.0.1:{port}",
                               f"--input={clip}", f"--out={out}", "--realtime"],
                              stdout=open(os.path.join(tmp, "outage_client.log"), "w"), stderr=subprocess.STDOUT)
    time.sleep(1.5)  # a few frames at 10 Hz
    server.stop()  # SIGTERM: drain into state_dir
    time.sleep(20)
    server = LocalServer(build, [f"--config={config}"], os.path.join(tmp, "outage2.log"), port=port)
    try:
        rc = client.wait(timeout=120)
    except subprocess.TimeoutExpired:
        client.kill()
        rc = -1
    server.stop()
    written = len(glob.glob(os.path.join(out, "depth", "*.png"))) if os.path.isdir(out) else 0
    last = open(os.path.join(tmp, "outage_client.log")).read().strip().splitlines()[-1:] or [""]
    return rc == 0 and written == 30, f"client exit {rc}, {written} of 30 frames written after a 20 s outage: {last[0][:120]}"


CASES = {"flood": case_flood, "crash-loop": case_crash_loop, "reflection": case_reflection,
         "wire-size": case_wire_size, "garbage": case_garbage, "outage": case_outage}


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--build", default=os.path.join(ROOT, "build"))
    p.add_argument("--out", default=os.path.join(ROOT, "out", "attack"))
    p.add_argument("--cases", default=",".join(CASES))
    a = p.parse_args()
    os.makedirs(a.out, exist_ok=True)
    lines, failed = [], 0
    for name in a.cases.split(","):
        tmp = tempfile.mkdtemp(prefix=f"attack_{name}_")
        start = time.monotonic()
        try:
            ok, note = CASES[name](a.build, tmp)
        except Exception as e:  # a case that crashes is a failed case, with its reason
            ok, note = False, f"{type(e).__name__}: {e}"
        line = f"{'PASS' if ok else 'FAIL'}  {name:<11} {note} ({time.monotonic() - start:.0f} s)"
        print(line, flush=True)
        lines.append(line)
        failed += 0 if ok else 1
        shutil.rmtree(tmp, ignore_errors=True)
    with open(os.path.join(a.out, "attack.txt"), "w") as f:
        f.write("\n".join(lines) + "\n")
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
