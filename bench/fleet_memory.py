"""Where a server's memory goes with many robots (issue #16): RSS and tracemalloc, two passes.

    python -m ffcomp.bench.fleet_memory [--robots 1000] [--steps 300] [--top 8] [--no-trace] [--json FILE]

In one process, without Zenoh: a Server (shipped default fleet, recording off) whose handlers'
own code paths are called directly (``_predict`` + ``_remember`` as the predict callback does,
``_observe`` as the observe callback does; the learning worker runs as when serving). Pass 1 sends
``steps`` predicts and observes per robot (the observe pairs with the command tau earlier);
pass 2 sends the same motion again, its stamps continuing the sender's clock (no new robot). Reported: RSS after each pass and the
tracemalloc lines that grew most in each pass (tracemalloc's own bookkeeping inflates RSS: take
RSS figures from a --no-trace run). What it found, and the bound on what is left (the command
history: robots x the class's ``history``), is in docs/measurements.md.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
import tracemalloc
from typing import Any


def _rss_mb() -> float:
    with open("/proc/self/status", encoding="ascii") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _pass(server: Any, n_robots: int, steps: int, first: int = 0) -> None:
    """``steps`` predicts and observes per robot, stamped from step ``first`` on: a later pass
    continues the sender's clock (stamps that went back would be a clock step, which clears the
    histories) and repeats the same motion."""
    from ffcomp.schemas import codec

    delay = 10  # steps of 10 ms = tau of the ssl_omni preset
    for i in range(n_robots):
        robot = f"r{i:04d}"
        for k in range(steps):
            t = (first + k) * 0.01
            v = [0.8 * math.sin(k * 0.01), 0.5 * math.cos(k * 0.01), 0.3]
            req = codec.decode_predict_request(codec.encode_predict_request(t, first + k, v, [0.0, 0.0, 0.0]))
            slot, state, dv, _ = server._predict(robot, req)
            server._remember(slot, req, state, dv)
            if k >= delay:
                tm = (k - delay) * 0.01  # the motion of the command tau earlier
                obs = codec.decode_observe(codec.encode_observe(t, [0.9 * math.sin(tm), 0.45 * math.cos(tm), 0.25]))
                server._observe(robot, obs, None)
        deadline = time.monotonic() + 30.0
        while server.worker.queued() > 2000 and time.monotonic() < deadline:  # never drop: pace the producer
            time.sleep(0.005)
        if i % 200 == 199:
            print(f"  {i + 1} robots", file=sys.stderr, flush=True)
    deadline = time.monotonic() + 120.0
    while server.worker.queued() and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.2)


def _top(before: Any, after: Any, n: int) -> list[dict[str, Any]]:
    stats = after.compare_to(before, "lineno")
    return [{"where": f"{s.traceback[0].filename.split('/ffcomp/')[-1].split('site-packages/')[-1]}:{s.traceback[0].lineno}",
             "grew_mb": round(s.size_diff / 2**20, 2), "blocks": s.count_diff} for s in stats[:n]]


def run(n_robots: int, steps: int, top: int, trace: bool = True) -> dict[str, Any]:
    from ffcomp.service.config import load_fleet
    from ffcomp.service.server import Server

    server = Server(load_fleet(None), None, server_id="bench-memory")
    server.fleet.warm_up()
    server.worker.start()
    out: dict[str, Any] = {"robots": n_robots, "steps_per_pass": steps, "rss_mb_start": round(_rss_mb(), 1)}
    if trace:
        tracemalloc.start(1)
    try:
        snaps = [tracemalloc.take_snapshot()] if trace else []
        for index, name in enumerate(("pass1", "pass2")):
            _pass(server, n_robots, steps, first=index * (steps + 100))  # 1 s between the passes
            out[name] = {"rss_mb": round(_rss_mb(), 1), "robots": len(server.fleet), "dropped": server.worker.dropped,
                         "history_held": sum(len(s.history) for s in server.fleet.slots()),
                         "lwpr_store_mb": round(sum(s.working.learner._data.nbytes + s.published.comp.learner._data.nbytes
                                                    for s in server.fleet.slots()) / 2**20, 1)}
            if trace:
                snaps.append(tracemalloc.take_snapshot())
                out[name]["traced_mb"] = round(tracemalloc.get_traced_memory()[0] / 2**20, 1)
                out[name]["top"] = _top(snaps[-2], snaps[-1], top)
    finally:
        tracemalloc.stop()
        server.worker.stop(timeout=10.0)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m ffcomp.bench.fleet_memory", description=__doc__.split("\n")[0])
    p.add_argument("--robots", type=int, default=1000)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--top", type=int, default=8)
    p.add_argument("--no-trace", dest="trace", action="store_false", help="RSS only (no tracemalloc)")
    p.add_argument("--json", metavar="FILE")
    args = p.parse_args(argv)
    res = run(args.robots, args.steps, args.top, args.trace)
    text = json.dumps(res, indent=1)
    print(text)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
