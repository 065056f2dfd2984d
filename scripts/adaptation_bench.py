"""Online adaptation's cost: the round trip of one 10 Hz session frozen and adapting (the server's
default adaptation options), for each model that adapts, on one depth_server on this machine. The
load generator (`depth_client bench --fps`) runs on the same machine.

    /usr/bin/python3 scripts/adaptation_bench.py [--build build] [--frames 150] [--out out/bench]

Each model: the server runs flat out for a moment first; then one frozen session, one adapting
session, one frozen session again (the two frozen runs bracket the adapting one), each --frames
frames at --fps. Prints each run and writes out/bench/adaptation.md with p50 / p99 and the
adapting/frozen ratio of the p50s.
"""
import argparse
import os
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from contention_bench import ROOT, Server, bench  # noqa: E402
from capacity_bench import DRIVE  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--build", default=os.path.join(ROOT, "build"))
    ap.add_argument("--models", default="selfsup-recurrent,completion-recurrent")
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
            lidar = model.startswith("completion")
            if lidar and not os.path.isdir(os.path.join(a.drive, "velodyne_points")):
                print(f"adaptation_bench: {model}: skipped, no KITTI drive with LiDAR at {a.drive}")
                continue
            source = [f"--input={a.drive}", "--sparse=lines:8"] if lidar else [f"--input={a.clip}"]
            with Server(a.build, work, "server", "inherit", a.threads) as server:
                bench(a.build, server.port, [*source, f"--model={model}", "--sessions=2", "--frames=30"])
                runs = {}
                for name, extra in (("frozen", []), ("adapting", ["--adapt"]), ("frozen again", [])):
                    r = bench(a.build, server.port, [*source, f"--model={model}", "--sessions=1",
                                                     f"--frames={a.frames}", f"--fps={a.fps}", *extra])
                    runs[name] = r
                    print(f"{model}: {name:12s}: round trip p50 {r['p50_ms']:6.1f} p95 {r['p95_ms']:6.1f} "
                          f"p99 {r['p99_ms']:6.1f} ms, {r['frames_per_s']:5.1f} frames/s", flush=True)
            frozen_p50 = (runs["frozen"]["p50_ms"] + runs["frozen again"]["p50_ms"]) / 2
            rows.append((model, "camera + 8 LiDAR lines" if lidar else "camera", runs, frozen_p50))

    with open(os.path.join(a.out, "adaptation.md"), "w") as f:
        f.write(f"One {a.fps:g} Hz session, {a.frames} frames, frozen and adapting (server defaults: a step "
                f"every 5 frames on one worker thread at most half busy), {a.threads} LibTorch threads, client on "
                "the same machine.\n\n")
        f.write("| model | input | frozen p50 / p99 (ms) | adapting p50 / p99 (ms) | frozen again p50 / p99 (ms) "
                "| adapting p50 / frozen p50 |\n|---|---|---|---|---|---|\n")
        for model, kind, runs, frozen_p50 in rows:
            cells = " | ".join(f"{runs[n]['p50_ms']:.1f} / {runs[n]['p99_ms']:.1f}"
                               for n in ("frozen", "adapting", "frozen again"))
            f.write(f"| {model} | {kind} | {cells} | {runs['adapting']['p50_ms'] / frozen_p50:.2f} |\n")
    print(f"adaptation_bench: wrote {a.out}/adaptation.md")


if __name__ == "__main__":
    main()
