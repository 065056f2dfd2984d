#!/usr/bin/python3
"""clang's thread-safety analysis over every serving and server source, on every build: each file is
compiled by clang++-14 with -fsyntax-only -Wthread-safety -Werror=thread-safety, with the include
paths and definitions of its entry in the build's compile_commands.json (GCC's own flags and the
precompiled header dropped). A lock taken in the wrong order, a guarded member read without its
mutex, or a *Locked function called without the lock fails the check, naming the line.

    /usr/bin/python3 tests/thread_safety_check.py BUILD_DIR SOURCE_DIR
"""
import concurrent.futures
import json
import os
import shlex
import subprocess
import sys

# Sources whose locking the analysis checks: the serving engine, the gRPC layer, the thread pool.
CHECKED = ("core/serving/", "server/", "core/util/work_pool.cc", "core/util/thread_count_chooser.cc")
DROPPED_PREFIXES = ("-fopenmp", "-O", "-W")  # GCC-only, optimisation, warnings (ours are added)


def clang_command(entry, source_dir):
    args = shlex.split(entry["command"])[1:]
    keep, skip_next = [], False
    for a in args:
        if skip_next:
            skip_next = False
            continue
        if a in ("-include", "-o", "-c"):  # the precompiled header, the object, the source (added below)
            skip_next = True
            continue
        if a.startswith(DROPPED_PREFIXES):
            continue
        keep.append(a)
    return ["clang++-14", "-std=c++17", "-fsyntax-only", "-Wthread-safety", "-Werror=thread-safety",
            "-Wno-unknown-warning-option", *keep, entry["file"]]


def main():
    build, source = sys.argv[1], os.path.realpath(sys.argv[2])
    with open(os.path.join(build, "compile_commands.json")) as f:
        entries = json.load(f)
    chosen, seen = [], set()
    for e in entries:
        rel = os.path.relpath(os.path.realpath(e["file"]), source)
        only = os.environ.get("THREAD_SAFETY_ONLY")  # one file, to try the check itself
        if only and rel != only:
            continue
        if rel.startswith(CHECKED) and rel not in seen and "/tests/" not in rel:
            seen.add(rel)
            chosen.append((rel, e))
    if len(chosen) < (1 if os.environ.get("THREAD_SAFETY_ONLY") else 15):
        sys.exit(f"thread_safety_check: only {len(chosen)} sources found in {build}/compile_commands.json")

    def check(item):
        rel, e = item
        done = subprocess.run(clang_command(e, source), cwd=e["directory"], capture_output=True, text=True)
        return rel, done.returncode, done.stderr

    failed = 0
    with concurrent.futures.ThreadPoolExecutor(max_workers=2) as pool:
        for rel, rc, err in pool.map(check, sorted(chosen)):
            print(f"thread_safety_check: {rel}: {'ok' if rc == 0 else 'FAILED'}", flush=True)
            if rc != 0:
                failed += 1
                print(err[-6000:])
    print(f"thread_safety_check: {len(chosen) - failed} of {len(chosen)} sources pass -Werror=thread-safety")
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
