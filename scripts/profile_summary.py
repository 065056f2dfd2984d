#!/usr/bin/env python3
"""Sums a Chrome trace written by `depth_bench --profile` by op: self time (an op's time minus the
ops it called), calls and share of the traced time. Usage: profile_summary.py TRACE.json [--top N]"""
import argparse
import collections
import json


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("trace")
    parser.add_argument("--top", type=int, default=15)
    args = parser.parse_args()
    with open(args.trace) as f:
        events = [e for e in json.load(f) if e.get("ph") == "X"]
    # Per thread, events nest by time: an event's self time excludes its direct children.
    by_thread = collections.defaultdict(list)
    for e in events:
        by_thread[e.get("tid", 0)].append(e)
    self_us = collections.Counter()
    calls = collections.Counter()
    for evs in by_thread.values():
        evs.sort(key=lambda e: (e["ts"], -e["dur"]))
        stack = []  # (end, name)
        for e in evs:
            while stack and stack[-1][0] <= e["ts"]:
                stack.pop()
            if stack:
                self_us[stack[-1][1]] -= e["dur"]
            self_us[e["name"]] += e["dur"]
            calls[e["name"]] += 1
            stack.append((e["ts"] + e["dur"], e["name"]))
    total = sum(self_us.values())
    print(f"{'op':<40} {'self ms':>9} {'share':>6} {'calls':>6}")
    for name, us in self_us.most_common(args.top):
        print(f"{name:<40} {us / 1000:9.2f} {100 * us / total:5.1f}% {calls[name]:6d}")
    print(f"{'total traced':<40} {total / 1000:9.2f}")


if __name__ == "__main__":
    main()
