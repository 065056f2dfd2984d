"""Serving on a shared machine: one camera session at 10 Hz through depth_server, alone and beside
CPU-bound neighbours (1 and 2 busy processes, a second depth_server streaming flat out), for each
OpenMP wait policy and LibTorch thread count; then two servers on one machine, each streaming flat
out, against one alone. Prints a table and writes it (markdown and CSV) under --out.

    /usr/bin/python3 scripts/contention_bench.py [--build build] [--frames 100] [--out out/bench]
        [--policies inherit,inherit+adaptive,passive,active,spin=10000] [--threads 2,1]
        [--loads none,busy1,busy2,server]

Each row: the server's forward pass (`infer_us` p50, p95) and the client's round trip (p50, p99) as
`depth_client bench --fps` measures them, and their ratio to the same configuration alone.
"""
import argparse
import os
import re
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from local_server import LocalServer  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BENCH_LINE = re.compile(r"^bench: (.*)$", re.M)


def parse_bench(text):
    m = BENCH_LINE.search(text)
    if not m:
        raise RuntimeError("depth_client bench printed no summary:\n" + text[-2000:])
    return {k: float(v) for k, v in (kv.split("=") for kv in m.group(1).split())}


def bench(build, port, args, timeout_s=600):
    cmd = [os.path.join(build, "client", "depth_client"), "bench", f"--server=127.0.0.1:{port}", *args]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{done.stdout}{done.stderr}")
    return parse_bench(done.stdout)


class Server:
    """A depth_server with the shipped models, a given OpenMP wait policy and thread count. A policy
    `spin=N` is libgomp's default policy with GOMP_SPINCOUNT=N in the server's environment; a suffix
    `+adaptive` turns on adaptive_threads."""

    def __init__(self, build, workdir, name, policy, threads, precision="auto", workers=1, max_batch=8):
        config = os.path.join(workdir, f"{name}.textproto")
        adaptive = policy.endswith("+adaptive")
        policy = policy[:-len("+adaptive")] if adaptive else policy
        spin = policy[len("spin="):] if policy.startswith("spin=") else None
        with open(config, "w") as f:
            f.write(f'model_dir: "{ROOT}/deploy/models"\ndefault_model: "selfsup-recurrent"\nthreads: {threads}\n'
                    f'max_batch: {max_batch}\nmax_queue_delay_us: 2000\nprecision: "{precision}"\n'
                    f'omp_wait_policy: "{"inherit" if spin else policy}"\nadaptive_threads: {str(adaptive).lower()}\n'
                    f'inference_workers: {workers}\n')
        # The config's policy, not the caller's environment.
        saved = {k: os.environ.pop(k, None) for k in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")}
        if spin:
            os.environ["GOMP_SPINCOUNT"] = spin
        try:
            self.server = LocalServer(build, [f"--config={config}", f"--state_dir={workdir}/{name}_state"],
                                      os.path.join(workdir, f"{name}.log"))
        finally:
            os.environ.pop("GOMP_SPINCOUNT", None)
            for k, v in saved.items():
                if v is not None:
                    os.environ[k] = v

    def __enter__(self):
        return self.server

    def __exit__(self, *exc):
        self.server.kill()


class Load:
    """CPU-bound neighbours: n busy Python processes, or a second server streamed flat out."""

    def __init__(self, kind, build, workdir, policy, threads, clip):
        self.processes, self.server = [], None
        if kind.startswith("busy"):
            for _ in range(int(kind[4:])):
                self.processes.append(subprocess.Popen(["/usr/bin/python3", "-c", "while True: pass"]))
        elif kind == "server":
            self.server = Server(build, workdir, "neighbour", policy, threads).server
            self.processes.append(subprocess.Popen(
                [os.path.join(build, "client", "depth_client"), "bench", f"--server=127.0.0.1:{self.server.port}",
                 f"--input={clip}", "--sessions=2", "--frames=100000"],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
            time.sleep(2)  # the neighbour's streams are running
        elif kind != "none":
            raise ValueError(f"unknown load {kind}")

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        for p in self.processes:
            p.kill()
            p.wait()
        if self.server:
            self.server.kill()


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--build", default=os.path.join(ROOT, "build"))
    ap.add_argument("--clip", default=os.path.join(ROOT, "demo", "solid_white_right_tail.mp4"))
    ap.add_argument("--model", default="selfsup-recurrent")
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--fps", type=float, default=10)
    ap.add_argument("--policies", default="inherit,inherit+adaptive,passive")
    ap.add_argument("--threads", default="2,1")
    ap.add_argument("--loads", default="none,busy1,busy2,server")
    ap.add_argument("--two_servers_frames", type=int, default=150, help="0: skip the two-server throughput run")
    ap.add_argument("--out", default=os.path.join(ROOT, "out", "bench"))
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    session = [f"--input={a.clip}", f"--model={a.model}", "--sessions=1", f"--frames={a.frames}", f"--fps={a.fps}"]
    rows = []
    with tempfile.TemporaryDirectory(prefix="contention_bench.") as work:
        for policy in a.policies.split(","):
            for threads in (int(t) for t in a.threads.split(",")):
                alone = None
                for load in a.loads.split(","):
                    with Server(a.build, work, "server", policy, threads) as server:
                        with Load(load, a.build, work, policy, threads, a.clip):
                            r = bench(a.build, server.port, session)
                    alone = alone or (r if load == "none" else None)
                    row = {"policy": policy, "threads": threads, "load": load, **r}
                    if alone:
                        row["infer_ratio"] = r["infer_p50_ms"] / alone["infer_p50_ms"]
                        row["p99_ratio"] = r["p99_ms"] / alone["p99_ms"]
                    rows.append(row)
                    print(f"{policy:8s} threads {threads}  {load:7s} infer p50 {r['infer_p50_ms']:6.1f} ms "
                          f"p95 {r['infer_p95_ms']:6.1f}  round trip p50 {r['p50_ms']:6.1f} p99 {r['p99_ms']:6.1f} ms"
                          + (f"  ({row['infer_ratio']:.2f}x / {row['p99_ratio']:.2f}x alone)" if alone else ""),
                          flush=True)
        throughput = []
        if a.two_servers_frames > 0:
            flat_out = [f"--input={a.clip}", f"--model={a.model}", "--sessions=2",
                        f"--frames={a.two_servers_frames}"]
            for policy in a.policies.split(","):
                threads = int(a.threads.split(",")[0])
                with Server(a.build, work, "one", policy, threads) as one:
                    single = bench(a.build, one.port, flat_out)["frames_per_s"]
                with Server(a.build, work, "a", policy, threads) as sa, Server(a.build, work, "b", policy, threads) as sb:
                    procs = [subprocess.Popen(
                        [os.path.join(a.build, "client", "depth_client"), "bench", f"--server=127.0.0.1:{s.port}",
                         *flat_out], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for s in (sa, sb)]
                    both = [parse_bench(p.communicate(timeout=900)[0])["frames_per_s"] for p in procs]
                throughput.append((policy, threads, single, both))
                print(f"{policy:8s} threads {threads}  two servers: {both[0]:.1f} and {both[1]:.1f} frames/s "
                      f"against {single:.1f} alone ({both[0] / single:.0%}, {both[1] / single:.0%})", flush=True)

    with open(os.path.join(a.out, "contention.csv"), "w") as f:
        keys = ["policy", "threads", "load", "infer_p50_ms", "infer_p95_ms", "p50_ms", "p99_ms", "infer_ratio",
                "p99_ratio", "frames_per_s"]
        f.write(",".join(keys) + "\n")
        for r in rows:
            f.write(",".join(f"{r[k]:.3f}" if isinstance(r.get(k), float) else str(r.get(k, "")) for k in keys) + "\n")
    with open(os.path.join(a.out, "contention.md"), "w") as f:
        f.write(f"One {a.fps:g} Hz session of {a.model}, {a.frames} frames of {os.path.basename(a.clip)}.\n\n")
        f.write("| wait policy | threads | beside | infer p50 (ms) | infer p95 | round trip p50 | p99 | "
                "infer p50 / alone | p99 / alone |\n|---|---|---|---|---|---|---|---|---|\n")
        for r in rows:
            f.write(f"| {r['policy']} | {r['threads']} | {r['load']} | {r['infer_p50_ms']:.1f} | "
                    f"{r['infer_p95_ms']:.1f} | {r['p50_ms']:.1f} | {r['p99_ms']:.1f} | "
                    f"{r.get('infer_ratio', 1):.2f}x | {r.get('p99_ratio', 1):.2f}x |\n")
        if throughput:
            f.write("\n| wait policy | threads | one server alone (frames/s) | two servers, each | share of alone |\n"
                    "|---|---|---|---|---|\n")
            for policy, threads, single, both in throughput:
                f.write(f"| {policy} | {threads} | {single:.1f} | {both[0]:.1f} / {both[1]:.1f} | "
                        f"{both[0] / single:.0%} / {both[1] / single:.0%} |\n")
    print(f"contention_bench: wrote {a.out}/contention.md and contention.csv")


if __name__ == "__main__":
    main()
