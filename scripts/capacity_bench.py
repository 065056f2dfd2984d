"""Capacity: how many concurrent 10 Hz sessions one depth_server on this machine serves with a
round-trip p99 at most --p99_ms, for each shipped model (camera-only on the demo clip, completion
with 8 LiDAR lines of a KITTI drive). The load generator (`depth_client bench --fps`) runs on the
same machine, so the figure is what the machine does for server and clients together.

    /usr/bin/python3 scripts/capacity_bench.py [--build build] [--frames 80] [--out out/bench]
        [--threads 2] [--workers 1] [--max_batch 8] [--depth_format float32]

--threads, --workers and --max_batch are the server's `threads`, `inference_workers` (forward passes in
parallel, each on `threads`) and `max_batch`; --depth_format the answers' encoding (float32, float16, kitti_png), at the frame's size.

For each model: one server, run flat out for a moment first; then sessions are doubled from --start
until p99 exceeds the bound (or fewer than 90 % of the frames asked for are answered), and the largest
passing count is found by bisection. Prints each try and writes out/bench/capacity.md.
"""
import argparse
import os
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from contention_bench import ROOT, Server, bench  # noqa: E402

DRIVE = os.path.join(os.environ.get("DEPTH_SHARED_DATA", os.path.join(ROOT, "..", "shared", "data")),
                     "kitti_raw", "2011_09_26", "2011_09_26_drive_0009_sync")


def model_source(model, drive, clip):
    """depth_client's input flags for a shipped model: completion models stream the KITTI drive with 8
    LiDAR lines, the others the clip; None (with a line saying why) when the drive has no LiDAR."""
    if not model.startswith("completion"):
        return [f"--input={clip}"]
    if not os.path.isdir(os.path.join(drive, "velodyne_points")):
        print(f"{os.path.basename(sys.argv[0])}: {model}: skipped, no KITTI drive with LiDAR at {drive}")
        return None
    return [f"--input={drive}", "--sparse=lines:8"]


def largest_passing(a, model, source, port, tries):
    """The most sessions that pass, doubling from a.start and then bisecting; each try's summary in tries."""
    # A server that has run a while: its first seconds (first passes on each thread, buffers
    # growing) are not what it serves at for hours.
    bench(a.build, port, [*source, f"--model={model}", "--sessions=8", "--frames=30"])

    def passes(n):
        r = bench(a.build, port, [*source, f"--model={model}", f"--sessions={n}", f"--frames={a.frames}",
                                  f"--fps={a.fps}", f"--depth_format={a.depth_format}"])
        tries[n] = r
        ok = r["p99_ms"] <= a.p99_ms and r["frames_per_s"] >= 0.9 * n * a.fps
        print(f"{model}: {n:3d} sessions: {r['frames_per_s']:6.1f} frames/s, round trip p50 {r['p50_ms']:6.1f} "
              f"p99 {r['p99_ms']:6.1f} ms, mean batch {r['mean_batch']:.2f}: {'pass' if ok else 'FAIL'}", flush=True)
        return ok

    good, bad, n = 0, a.max + 1, a.start
    while n <= a.max:
        if not passes(n):
            bad = n
            break
        good, n = n, n * 2
    while bad - good > 1:
        mid = (good + bad) // 2
        if passes(mid):
            good = mid
        else:
            bad = mid
    return good


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--build", default=os.path.join(ROOT, "build"))
    ap.add_argument("--models", default="selfsup-recurrent,supervised-recurrent,completion-recurrent")
    ap.add_argument("--clip", default=os.path.join(ROOT, "demo", "solid_white_right_tail.mp4"))
    ap.add_argument("--drive", default=DRIVE, help="KITTI raw drive for models that take LiDAR")
    ap.add_argument("--fps", type=float, default=10)
    ap.add_argument("--frames", type=int, default=80, help="frames per session per try")
    ap.add_argument("--p99_ms", type=float, default=100)
    ap.add_argument("--start", type=int, default=4)
    ap.add_argument("--max", type=int, default=128)
    ap.add_argument("--threads", type=int, default=2, help="the server's LibTorch threads per forward pass")
    ap.add_argument("--workers", type=int, default=1, help="the server's inference_workers")
    ap.add_argument("--max_batch", type=int, default=8, help="the server's max_batch")
    ap.add_argument("--depth_format", default="float32", help="answer encoding: float32, float16, kitti_png")
    ap.add_argument("--policy", default="inherit", help="omp_wait_policy (the server default: inherit)")
    ap.add_argument("--precision", default="auto", help="the server's precision: auto (its default), int8, bf16, fp32")
    ap.add_argument("--out", default=os.path.join(ROOT, "out", "bench"))
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    results = []
    with tempfile.TemporaryDirectory(prefix="capacity_bench.") as work:
        for model in a.models.split(","):
            source = model_source(model, a.drive, a.clip)
            if source is None:
                continue
            lidar = len(source) > 1
            tries = {}
            with Server(a.build, work, "server", a.policy, a.threads, a.precision, a.workers, a.max_batch) as server:
                good = largest_passing(a, model, source, server.port, tries)
            results.append((model, "camera + 8 LiDAR lines" if lidar else "camera", good, tries.get(good)))
            print(f"capacity_bench: {model}: {good} sessions at {a.fps:g} Hz with p99 <= {a.p99_ms:g} ms", flush=True)

    with open(os.path.join(a.out, "capacity.md"), "w") as f:
        f.write(f"Concurrent {a.fps:g} Hz sessions with round-trip p99 <= {a.p99_ms:g} ms ({a.workers} inference "
                f"worker(s) of {a.threads} LibTorch threads, max_batch {a.max_batch}, OpenMP {a.policy}, "
                f"{a.depth_format} answers at the frame's size, client on the same machine).\n\n")
        f.write("| model | input | sessions | frames/s | round trip p50 (ms) | p99 (ms) | mean batch |\n"
                "|---|---|---|---|---|---|---|\n")
        for model, kind, good, r in results:
            if r:
                f.write(f"| {model} | {kind} | {good} | {r['frames_per_s']:.1f} | {r['p50_ms']:.1f} | "
                        f"{r['p99_ms']:.1f} | {r['mean_batch']:.2f} |\n")
            else:
                f.write(f"| {model} | {kind} | 0 | - | - | - | - |\n")
    print(f"capacity_bench: wrote {a.out}/capacity.md")


if __name__ == "__main__":
    main()
