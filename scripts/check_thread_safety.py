#!/usr/bin/env python3
"""Clang's thread-safety analysis (-Wthread-safety) over the serving code: every ABSL_GUARDED_BY
member is touched only under its lock, every *_LOCKS_REQUIRED function is called with it held.

    /usr/bin/python3 scripts/check_thread_safety.py BUILD_DIR

Compiles (syntax only) each translation unit of core/serving/ and server/ with clang++-14, the
flags taken from BUILD_DIR/compile_commands.json; thread-safety warnings are errors. Exit 0 when
clean. The project itself builds with GCC, which has no such analysis.
"""
import json
import os
import shlex
import shutil
import subprocess
import sys

CHECKED = ("core/serving/", "server/")


def main():
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    build = sys.argv[1]
    clang = shutil.which("clang++-14") or shutil.which("clang++")
    if not clang:
        sys.exit("check_thread_safety: clang++-14 not found (apt install clang-14)")
    with open(os.path.join(build, "compile_commands.json")) as f:
        commands = json.load(f)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    units = [c for c in commands if os.path.relpath(c["file"], root).startswith(CHECKED)]
    if not units:
        sys.exit(f"check_thread_safety: no core/serving or server units in {build}/compile_commands.json")
    failed = 0
    for unit in units:
        args = shlex.split(unit["command"]) if "command" in unit else unit["arguments"]
        args = args[1:]  # the compiler (ccache is a launcher, not in compile_commands.json)
        kept, skip = [], False
        for a in args:
            if skip:
                skip = False
                continue
            if a in ("-o", "-MF", "-MT", "-MQ"):
                skip = True
                continue
            if a in ("-c", "-MD", "-MMD") or a.startswith("-W") or a == unit["file"]:
                continue
            kept.append(a)
        cmd = [clang, "-std=c++17", "-fsyntax-only", "-Wthread-safety", "-Werror=thread-safety", "-Wno-unknown-warning-option",
               *kept, unit["file"]]
        rel = os.path.relpath(unit["file"], root)
        result = subprocess.run(cmd, cwd=unit["directory"], capture_output=True, text=True)
        if result.returncode != 0:
            failed += 1
            print(f"check_thread_safety: {rel}: FAILED\n{result.stderr}", flush=True)
        else:
            print(f"check_thread_safety: {rel}: clean", flush=True)
    print(f"check_thread_safety: {len(units) - failed}/{len(units)} translation units clean")
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
