#!/usr/bin/python3
"""Faults, scripted: real depth_server processes on loopback, real frames, one run.

Every scenario streams the same frames (drive 0009's first --frames camera images, float32 depth)
in lockstep (send a frame, wait for its answer) and compares each answer byte for byte with an
uninterrupted reference session on a server of its own:

  client-kill   a client process is SIGKILLed mid-stream; another process resumes the session with
                its id and token within the resume TTL and asks for the answer it was waiting for:
                every frame answered once, identical to the reference (exact continuation).
  sigterm       the server gets SIGTERM while a frame's answer is on its way; it drains (snapshot
                with the last answer) and a new server starts on the same port and state_dir; the
                client resumes, gets the awaited answer replayed, goes on: identical to the reference.
  sigkill       the server is SIGKILLed under `depth_client stream` (no drain, no snapshot) and
                restarted: the CLI continues on a fresh session, says so, and writes every frame.
  bad-reload    a truncated and a bit-flipped checkpoint land in the model directory of a running
                server (hot reload every second): both are skipped with a log line naming the file,
                the loaded version keeps serving the open session and a new one, identical to the
                reference.

Writes OUT/summary.txt (and prints it); exits 1 if any check failed. Bounded: every wait has a
timeout. Temporary model and state directories are the script's own (tempfile), removed by it.

    PYTHONPATH=build/python /usr/bin/python3 scripts/faults.py [--build build] [--frames 24] [--out out/faults]
"""
import argparse
import glob
import json
import os
import queue
import shutil
import signal
import subprocess
import sys
import tempfile
import time

import grpc

from depth.v1 import depth_service_pb2 as pb
from depth.v1 import depth_service_pb2_grpc as rpc
from local_server import LocalServer

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DRIVE = os.path.join(ROOT, "..", "shared", "data", "kitti_raw", "2011_09_26", "2011_09_26_drive_0009_sync")
MODEL = "selfsup-recurrent"
OPTIONS = pb.SessionOptions(model=MODEL, format=pb.DEPTH_FLOAT32)


def frames(n):
    if not os.path.isdir(DRIVE):
        print(f"faults: skipped: shared data missing ({DRIVE})")
        sys.exit(77)  # ctest's SKIP_RETURN_CODE
    paths = sorted(glob.glob(os.path.join(DRIVE, "image_02", "data", "*.jpg")))[:n]
    if len(paths) < n:
        sys.exit(f"faults: need {n} frames in {DRIVE}/image_02/data, found {len(paths)}")
    return [open(p, "rb").read() for p in paths]


def frame_request(index, jpeg):
    return pb.StreamRequest(frame=pb.Frame(frame_index=index, timestamp_s=0.1 * index, image=pb.Image(jpeg=jpeg)))


def channel_to(port):
    return grpc.insecure_channel(f"127.0.0.1:{port}", [("grpc.max_receive_message_length", 64 << 20)])


class Stream:
    """One StreamDepth call in lockstep. `first` is the open or resume request; `info` its answer and
    `replayed` the awaited answer a resume got back (None when the server had not answered it)."""

    def __init__(self, channel, first, awaiting=None, timeout_s=120):
        self._requests = queue.Queue()
        self._requests.put(first)
        self._call = rpc.DepthServiceStub(channel).StreamDepth(iter(self._requests.get, None), timeout=timeout_s)
        self.info = next(self._call).session
        self.replayed = None
        if awaiting is not None and self.info.next_frame_index > awaiting:
            self.replayed = next(self._call).depth

    def step(self, index, jpeg):
        self._requests.put(frame_request(index, jpeg))
        answer = next(self._call).depth
        if answer.frame_index != index:
            raise RuntimeError(f"asked for frame {index}, got {answer.frame_index}")
        return answer

    def send_only(self, index, jpeg):
        self._requests.put(frame_request(index, jpeg))

    def close(self):
        self._requests.put(None)
        for _ in self._call:
            pass

    def cancel(self):
        self._call.cancel()


def resume_request(info, awaiting):
    return pb.StreamRequest(resume=pb.ResumeSession(session_id=info["session_id"], resume_token=info["resume_token"],
                                                    awaiting_frame_index=awaiting))


def finish_resumed(stream, answers, jpegs):
    """A resumed stream's replayed answer, then the frames from where the server says it stands."""
    if stream.replayed is not None:
        answers.setdefault(stream.replayed.frame_index, []).append(stream.replayed.data)
    for i in range(stream.info.next_frame_index, len(jpegs)):
        answers.setdefault(i, []).append(stream.step(i, jpegs[i]).data)
    stream.close()


def write_config(path, model_dir, extra=""):
    with open(path, "w") as f:
        f.write(f'model_dir: "{model_dir}"\ndefault_model: "{MODEL}"\nthreads: 2\nmax_batch: 8\n'
                f"max_sessions: 16\nresume_ttl_s: 120\ndrain_deadline_s: 20\n{extra}")
    return path


def start_server(build, config, log, port=None):
    return LocalServer(build, [f"--config={config}", "--metrics_listen=off"], log, port=port)


def wait_for(predicate, timeout_s, what):
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise RuntimeError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.05)


class Report:
    def __init__(self):
        self.lines, self.failed = [], 0

    def check(self, scenario, ok, what):
        self.lines.append(f"{'PASS' if ok else 'FAIL'}  {scenario:<11} {what}")
        print(self.lines[-1], flush=True)
        self.failed += 0 if ok else 1

    def note(self, scenario, what):
        self.lines.append(f"      {scenario:<11} {what}")
        print(self.lines[-1], flush=True)


def compare(report, scenario, answers, reference):
    """answers: frame index -> list of data bytes received for it (a frame answered twice is a fault)."""
    missing = [i for i in range(len(reference)) if not answers.get(i)]
    twice = [i for i, a in answers.items() if len(a) > 1]
    differ = [i for i, a in answers.items() if a and a[0] != reference[i]]
    report.check(scenario, not missing and not twice and not differ,
                 f"{len(reference)} frames: missing {missing or 'none'}, answered twice {twice or 'none'}, "
                 f"different from the uninterrupted session {differ or 'none'}")


def reference_answers(build, tmp, jpegs, model_dir, out):
    with start_server(build, write_config(os.path.join(tmp, "reference.textproto"), model_dir),
                      os.path.join(out, "reference_server.log")) as server:
        s = Stream(channel_to(server.port), pb.StreamRequest(open=pb.OpenSession(options=OPTIONS)))
        answers = [s.step(i, jpeg).data for i, jpeg in enumerate(jpegs)]
        s.close()
    return answers


def child_client(port, jpegs, workdir):
    """The process that gets killed: opens a session, writes its id and token, then each answer."""
    s = Stream(channel_to(port), pb.StreamRequest(open=pb.OpenSession(options=OPTIONS)))
    with open(os.path.join(workdir, "session.json.tmp"), "w") as f:
        json.dump({"session_id": s.info.session_id, "resume_token": s.info.resume_token}, f)
    os.rename(os.path.join(workdir, "session.json.tmp"), os.path.join(workdir, "session.json"))
    for i, jpeg in enumerate(jpegs):
        data = s.step(i, jpeg).data
        with open(os.path.join(workdir, f"{i}.tmp"), "wb") as f:
            f.write(data)
        os.rename(os.path.join(workdir, f"{i}.tmp"), os.path.join(workdir, f"{i}.bin"))
    s.close()


def scenario_client_kill(a, report, tmp, jpegs, reference):
    name = "client-kill"
    work = os.path.join(tmp, "child")
    os.makedirs(work)
    with start_server(a.build, write_config(os.path.join(tmp, "client_kill.textproto"), a.model_dir),
                      os.path.join(a.out, "client_kill_server.log")) as server:
        child = subprocess.Popen([sys.executable, os.path.abspath(__file__), "--child_client", work,
                                  "--port", str(server.port), "--frames", str(len(jpegs))],
                                 env=dict(os.environ))
        kill_after = len(jpegs) // 2
        wait_for(lambda: os.path.exists(os.path.join(work, f"{kill_after}.bin")) or child.poll() is not None, 120,
                 f"the client's answer to frame {kill_after}")
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=10)
        answers = {}
        for i in range(len(jpegs)):
            p = os.path.join(work, f"{i}.bin")
            if os.path.exists(p):
                answers[i] = [open(p, "rb").read()]
        received = max(answers) if answers else -1
        report.note(name, f"client SIGKILLed after it had stored {len(answers)} answers (frames 0..{received})")
        info = json.load(open(os.path.join(work, "session.json")))
        s = Stream(channel_to(server.port), resume_request(info, received + 1), awaiting=received + 1)
        report.note(name, f"resumed by another process: next_frame_index {s.info.next_frame_index}, "
                          f"awaited frame {received + 1} {'replayed' if s.replayed else 'not answered yet: sent again'}")
        finish_resumed(s, answers, jpegs)
    compare(report, name, answers, reference)


def scenario_sigterm(a, report, tmp, jpegs, reference):
    name = "sigterm"
    state = os.path.join(tmp, "sigterm_state")
    config = write_config(os.path.join(tmp, "sigterm.textproto"), a.model_dir, f'state_dir: "{state}"\n')
    first = start_server(a.build, config, os.path.join(a.out, "sigterm_server_1.log"))
    port = first.port
    s = Stream(channel_to(port), pb.StreamRequest(open=pb.OpenSession(options=OPTIONS)))
    info = {"session_id": s.info.session_id, "resume_token": s.info.resume_token}
    awaited = len(jpegs) // 2
    answers = {i: [s.step(i, jpegs[i]).data] for i in range(awaited)}
    # Frame `awaited` is sent; its answer is computed while SIGTERM arrives and never read by the
    # client (its stream breaks first): the restarted server must hand it over.
    s.send_only(awaited, jpegs[awaited])
    time.sleep(2.0)
    t0 = time.monotonic()
    code = first.stop()
    report.check(name, code == 0, f"SIGTERM: server drained and exited with {code} in {time.monotonic() - t0:.1f} s")
    s.cancel()
    snapshots = os.listdir(state) if os.path.isdir(state) else []
    report.note(name, f"state_dir after the drain: {len([n for n in snapshots if n != 'snapshot.key'])} snapshot(s)")
    with start_server(a.build, config, os.path.join(a.out, "sigterm_server_2.log"), port=port) as second:
        r = Stream(channel_to(second.port), resume_request(info, awaited), awaiting=awaited)
        # The awaited answer is replayed, or (a server too busy to have read the frame before the
        # signal) the frame is asked for again: either way nothing is lost.
        consistent = (r.replayed is not None and r.replayed.frame_index == awaited) or (
            r.replayed is None and r.info.next_frame_index == awaited)
        report.check(name, r.info.restored_from_store and consistent,
                     f"restarted on the same port: restored_from_store {r.info.restored_from_store}, awaited frame "
                     f"{awaited} {'replayed' if r.replayed else 'not answered before the signal: sent again'}, "
                     f"next_frame_index {r.info.next_frame_index}")
        finish_resumed(r, answers, jpegs)
    compare(report, name, answers, reference)


def scenario_sigkill(a, report, tmp, jpegs):
    name = "sigkill"
    config = write_config(os.path.join(tmp, "sigkill.textproto"), a.model_dir)
    server = start_server(a.build, config, os.path.join(a.out, "sigkill_server_1.log"))
    port = server.port
    out = os.path.join(tmp, "cli")
    log = open(os.path.join(a.out, "sigkill_client.log"), "w")
    cli = subprocess.Popen([os.path.join(a.build, "client", "depth_client"), "stream", f"--server=127.0.0.1:{port}",
                            f"--input={DRIVE}", f"--max_frames={len(jpegs)}", f"--out={out}", f"--model={MODEL}"],
                           stdout=log, stderr=subprocess.STDOUT)
    depth_dir = os.path.join(out, "depth")
    half = len(jpegs) // 2
    wait_for(lambda: (os.path.isdir(depth_dir) and len(os.listdir(depth_dir)) >= half) or cli.poll() is not None,
             120, f"{half} answers from depth_client")
    server.kill()
    report.note(name, f"server SIGKILLed after the CLI had written {len(os.listdir(depth_dir))} frames")
    t0 = time.monotonic()
    with start_server(a.build, config, os.path.join(a.out, "sigkill_server_2.log"), port=port):
        report.note(name, f"restarted on the same port in {time.monotonic() - t0:.1f} s")
        try:
            code = cli.wait(timeout=180)
        except subprocess.TimeoutExpired:
            cli.kill()
            code = "timeout"
    log.close()
    text = open(os.path.join(a.out, "sigkill_client.log")).read()
    warning = [line for line in text.splitlines() if "was lost" in line]
    written = len(os.listdir(depth_dir))
    report.check(name, code == 0 and written == len(jpegs) and len(warning) == 1,
                 f"depth_client exited {code}, wrote {written}/{len(jpegs)} frames, said: "
                 f"{warning[0].strip() if warning else 'NOTHING about the lost session'}")


def scenario_bad_reload(a, report, tmp, jpegs, reference):
    name = "bad-reload"
    models = os.path.join(tmp, "models")
    os.makedirs(models)
    good = os.path.join(models, f"{MODEL}.ckpt")
    shutil.copyfile(os.path.join(a.model_dir, f"{MODEL}.ckpt"), good)
    config = write_config(os.path.join(tmp, "reload.textproto"), models, "reload_interval_s: 1\n")
    log = os.path.join(a.out, "bad_reload_server.log")
    with start_server(a.build, config, log) as server:
        channel = channel_to(server.port)
        stub = rpc.DepthServiceStub(channel)
        versions = lambda: [list(m.loaded_versions) for m in stub.ListModels(pb.ListModelsRequest(), timeout=10).models
                            if m.name == MODEL]
        before = versions()
        s = Stream(channel, pb.StreamRequest(open=pb.OpenSession(options=OPTIONS)))
        half = len(jpegs) // 2
        answers = {i: [s.step(i, jpegs[i]).data] for i in range(half)}
        blob = open(good, "rb").read()
        truncated = os.path.join(models, f"{MODEL}@truncated.ckpt")
        flipped = os.path.join(models, f"{MODEL}@bitflip.ckpt")
        with open(truncated + ".part", "wb") as f:
            f.write(blob[: len(blob) // 2])
        corrupt = bytearray(blob)
        corrupt[len(corrupt) // 2] ^= 0x40
        with open(flipped + ".part", "wb") as f:
            f.write(bytes(corrupt))
        os.rename(truncated + ".part", truncated)  # whole files appear at once, as a deployment's rename does
        os.rename(flipped + ".part", flipped)
        wait_for(lambda: all(p in open(log).read() for p in (truncated, flipped)), 30, "the reload to look at both")
        # model registry: skipping "<path>": <why>
        skipped = [line.strip().split('"', 2) for line in open(log) if "skipping" in line]
        report.check(name, sorted(os.path.basename(s[1]) for s in skipped if len(s) == 3) == sorted(
            os.path.basename(p) for p in (truncated, flipped)), "both files skipped, named in the log: " + "; ".join(
            f"{os.path.basename(s[1])}{s[2].replace(s[1], '...')[:90]}" for s in skipped if len(s) == 3))
        after = versions()
        report.check(name, after == before, f"loaded versions before {before}, after {after}")
        for i in range(half, len(jpegs)):
            answers.setdefault(i, []).append(s.step(i, jpegs[i]).data)
        s.close()
        fresh = Stream(channel, pb.StreamRequest(open=pb.OpenSession(options=OPTIONS)))
        first = fresh.step(0, jpegs[0]).data
        fresh.close()
        report.check(name, server.alive() and first == reference[0],
                     f"server alive, a new session's first answer identical to the reference: {first == reference[0]}")
    compare(report, name, answers, reference)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--build", default=os.path.join(ROOT, "build"))
    p.add_argument("--model_dir", default=os.path.join(ROOT, "deploy", "models"))
    p.add_argument("--frames", type=int, default=24)
    p.add_argument("--out", default=os.path.join(ROOT, "out", "faults"))
    p.add_argument("--child_client", help=argparse.SUPPRESS)
    p.add_argument("--port", type=int, help=argparse.SUPPRESS)
    a = p.parse_args()
    jpegs = frames(a.frames)
    if a.child_client:
        child_client(a.port, jpegs, a.child_client)
        return 0
    os.makedirs(a.out, exist_ok=True)
    report = Report()
    started = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="faults.") as tmp:
        reference = reference_answers(a.build, tmp, jpegs, a.model_dir, a.out)
        report.note("reference", f"{len(reference)} frames of drive 0009 through one uninterrupted session ({MODEL})")
        for run in (lambda: scenario_client_kill(a, report, tmp, jpegs, reference),
                    lambda: scenario_sigterm(a, report, tmp, jpegs, reference),
                    lambda: scenario_sigkill(a, report, tmp, jpegs),
                    lambda: scenario_bad_reload(a, report, tmp, jpegs, reference)):
            try:
                run()
            except (RuntimeError, grpc.RpcError, StopIteration, OSError) as e:
                report.check("error", False, f"{type(e).__name__}: {e}")
    summary = [f"faults.py, {started}, {time.monotonic() - t0:.0f} s, {a.frames} frames per session",
               *report.lines, f"{report.failed} check(s) failed"]
    with open(os.path.join(a.out, "summary.txt"), "w") as f:
        f.write("\n".join(summary) + "\n")
    print(summary[-1])
    return 1 if report.failed else 0


if __name__ == "__main__":
    sys.exit(main())
