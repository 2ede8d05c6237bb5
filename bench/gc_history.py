"""What the robots' command histories cost Python's garbage collector, and the history's own calls.

    python -m ffcomp.bench.gc_history [--robots 1000] [--capacity 2048] [--repeats 7] [--json FILE]

A full collection holds the GIL, so every predict that arrives during one waits for it to end. It
walks every element of every tracked container, including containers of untracked floats. This
bench fills ``robots`` histories to ``capacity`` commands (ssl_omni's shapes: a state of 6 floats,
Δv of 3) and times full collections (median of ``repeats``):

* with nothing held (the process's own objects);
* with ffcomp's ``CommandHistory`` (service/pairing.py);
* with the same commands in five ``deque`` columns, the layout the history had before: the
  reference for what the layout saves.

It also times the history's calls at capacity (median µs per call): add, match (nearest stamp),
find by seq + build the Command, and ``recent`` over 8 s of commands at 100 Hz.
"""
from __future__ import annotations

import argparse
import gc
import statistics
import sys
import time
from collections import deque
from typing import Any

import numpy as np

from ffcomp.bench.service import write_json
from ffcomp.service.pairing import CommandHistory

STATE, DELTA_V = 6, 3
DT = 0.01


def _full_collection_ms(repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        gc.collect()
        times.append(time.perf_counter() - t)
    return statistics.median(times) * 1e3


def _filled(capacity: int) -> CommandHistory:
    h = CommandHistory(capacity)
    state, dv = np.zeros(STATE), (0.0,) * DELTA_V
    for i in range(capacity):
        h.add_values(i * DT, i, state, dv)
    return h


def _deque_columns(capacity: int) -> tuple[deque, ...]:
    state, dv = np.zeros(STATE), (0.0,) * DELTA_V
    return (deque(i * DT for i in range(capacity)), deque(range(capacity)), deque(state.copy() for _ in range(capacity)),
            deque(dv for _ in range(capacity)), deque(False for _ in range(capacity)))


def full_collections(robots: int, capacity: int, repeats: int) -> dict[str, float]:
    gc.collect()
    out = {"nothing_held_ms": _full_collection_ms(repeats)}
    held: list[Any] = [_filled(capacity) for _ in range(robots)]
    out["command_history_ms"] = _full_collection_ms(repeats)
    del held
    gc.collect()
    held = [_deque_columns(capacity) for _ in range(robots)]
    out["deque_columns_ms"] = _full_collection_ms(repeats)
    del held
    gc.collect()
    return {k: round(v, 2) for k, v in out.items()}


def calls(capacity: int, repeats: int, n: int = 20_000) -> dict[str, float]:
    per: dict[str, list[float]] = {}
    state, dv = np.zeros(STATE), (0.0,) * DELTA_V
    for _ in range(repeats):
        h = _filled(capacity)
        base = capacity
        t0 = time.perf_counter()
        for i in range(base, base + n):
            h.add_values(i * DT, i, state, dv)
        t1 = time.perf_counter()
        newest = base + n - 1
        for i in range(n):
            h.match((newest - 10) * DT + 0.1, 0.1, 0.005)
        t2 = time.perf_counter()
        for i in range(n):
            j = h.find_seq(newest - 10 - i % 5)
            h.command(j)
        t3 = time.perf_counter()
        for _ in range(200):
            h.recent((newest - 800) * DT, DELTA_V)
        t4 = time.perf_counter()
        for key, seconds, count in (("add_us", t1 - t0, n), ("match_us", t2 - t1, n),
                                    ("find_seq_and_command_us", t3 - t2, n), ("recent_8s_us", t4 - t3, 200)):
            per.setdefault(key, []).append(seconds / count * 1e6)
    return {k: round(statistics.median(v), 2) for k, v in per.items()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m ffcomp.bench.gc_history", description=__doc__.split("\n")[0])
    p.add_argument("--robots", type=int, default=1000)
    p.add_argument("--capacity", type=int, default=2048, help="commands per history (ssl_omni: 2048)")
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--json", metavar="FILE")
    args = p.parse_args(argv)
    res = {"robots": args.robots, "capacity": args.capacity, "full_collection": full_collections(args.robots, args.capacity, args.repeats),
           "calls": calls(args.capacity, args.repeats)}
    fc = res["full_collection"]
    print(f"full collection, {args.robots} robots x {args.capacity} commands (median of {args.repeats}):")
    print(f"  {'nothing held':24s} {fc['nothing_held_ms']:8.2f} ms")
    print(f"  {'CommandHistory':24s} {fc['command_history_ms']:8.2f} ms")
    print(f"  {'five deque columns':24s} {fc['deque_columns_ms']:8.2f} ms")
    print("CommandHistory calls at capacity (median us per call):")
    for k, v in res["calls"].items():
        print(f"  {k:24s} {v:8.2f}")
    write_json(args.json, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
