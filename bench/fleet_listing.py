"""What one `<prefix>/fleet` query costs a server that holds many trained robots (issue #16 B7).

    python -m ffcomp.bench.fleet_listing [--robots 1000] [--samples 200] [--queries 10] [--json FILE]

One process: a real Server on tcp/127.0.0.1:<free port> (peer, no scouting) whose robots are
trained in-process before it starts (the shipped default fleet: ssl_omni, LWPR), and a client
session on the same loopback. Measured: the round trip of a full listing (and of one page of 100
where the server offers pages), the server thread's CPU time for it (``fleet_handler_cpu_ms``,
time.thread_time in the handler's thread, read through the stats of a wrapped callback), and the
round trip of predicts sent back to back from another thread while listings run: a listing that
holds the GIL shows there as a stall. Its figures before and after the cached listing are in
docs/measurements.md.
"""
from __future__ import annotations

import argparse
import json
import socket
import statistics
import sys
import threading
import time
from typing import Any

import numpy as np
import zenoh


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _conf(port: int, listen: bool) -> Any:
    ends = {"listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]}, "connect": {"endpoints": []}} if listen else \
        {"listen": {"endpoints": []}, "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]}}
    return zenoh.Config.from_json5(json.dumps({
        "mode": "peer", "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}, **ends}))


def _populate(server: Any, n_robots: int, samples: int) -> None:
    rng = np.random.default_rng(16)
    for i in range(n_robots):
        slot, _ = server.fleet.get_or_create(f"r{i:04d}")
        bounds = np.asarray(slot.cls.settings.input_bounds, dtype=np.float64)
        for _ in range(samples):
            state = rng.uniform(-0.5, 0.5, bounds.shape) * bounds
            slot.working.learn(state, np.zeros(slot.n_axes), state[: slot.n_axes] * 0.9)
            slot.n += 1
        slot.publish()
        if i % 100 == 99:
            print(f"  {i + 1} robots trained", file=sys.stderr, flush=True)


def _timed_handler(server: Any, cpu_ms: list[float]) -> None:
    """Wrap the server's fleet callback to read its thread CPU time (nothing else changes)."""
    inner = server._on_fleet

    def on_fleet(query: Any) -> None:
        c0 = time.thread_time_ns()
        try:
            inner(query)
        finally:
            cpu_ms.append((time.thread_time_ns() - c0) / 1e6)

    server._on_fleet = on_fleet


def run(n_robots: int, samples: int, queries: int) -> dict[str, Any]:
    from ffcomp.schemas import codec
    from ffcomp.service.config import load_fleet
    from ffcomp.service.server import Server

    port = _free_port()
    server = Server(load_fleet(None), _conf(port, listen=True), server_id="bench-fleet")
    t0 = time.monotonic()
    _populate(server, n_robots, samples)
    train_s = time.monotonic() - t0
    cpu_ms: list[float] = []
    _timed_handler(server, cpu_ms)
    server.start()
    out: dict[str, Any] = {"robots": n_robots, "samples_per_robot": samples, "train_s": round(train_s, 1)}
    try:
        with zenoh.open(_conf(port, listen=False)) as s:
            time.sleep(0.5)
            predict_rtt: list[float] = []
            stop = threading.Event()

            def predicts() -> None:
                seq = 0
                while not stop.is_set() and seq < 1_000_000:
                    req = codec.encode_predict_request(float(seq), seq, [0.3, 0.1, 0.0])
                    t = time.perf_counter()
                    list(s.get("ffcomp/robot/r0001/predict", payload=req, timeout=2.0))
                    predict_rtt.append(time.perf_counter() - t)
                    seq += 1
                    time.sleep(0.001)

            for name, selector in (("full", "ffcomp/fleet"), ("page100", "ffcomp/fleet?offset=0;limit=100")):
                list(s.get(selector, timeout=10.0))  # warm
                cpu_ms.clear()
                predict_rtt.clear()
                stop.clear()
                th = threading.Thread(target=predicts, daemon=True)
                th.start()
                time.sleep(0.2)
                rtts, sizes = [], []
                for _ in range(queries):
                    t = time.perf_counter()
                    replies = list(s.get(selector, timeout=10.0))
                    rtts.append(time.perf_counter() - t)
                    ok = [r.ok for r in replies if r.ok is not None]
                    sizes.append(len(ok[0].payload.to_bytes()) if ok else 0)
                    listing = json.loads(ok[0].payload.to_bytes()) if ok else {}
                    time.sleep(0.05)
                stop.set()
                th.join(5.0)
                out[name] = {
                    "rtt_ms_median": round(statistics.median(rtts) * 1e3, 2), "rtt_ms_max": round(max(rtts) * 1e3, 2),
                    "handler_cpu_ms_median": round(statistics.median(cpu_ms), 2) if cpu_ms else None,
                    "reply_bytes": sizes[-1], "robots_listed": len(listing.get("robots", [])),
                    "predicts_meanwhile": len(predict_rtt),
                    "predict_rtt_ms_p50": round(float(np.percentile(predict_rtt, 50)) * 1e3, 3) if predict_rtt else None,
                    "predict_rtt_ms_max": round(max(predict_rtt) * 1e3, 2) if predict_rtt else None,
                }
    finally:
        server.stop()
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m ffcomp.bench.fleet_listing", description=__doc__.split("\n")[0])
    p.add_argument("--robots", type=int, default=1000)
    p.add_argument("--samples", type=int, default=200, help="samples learned per robot before serving")
    p.add_argument("--queries", type=int, default=10)
    p.add_argument("--json", metavar="FILE")
    args = p.parse_args(argv)
    res = run(args.robots, args.samples, args.queries)
    text = json.dumps(res, indent=1)
    print(text)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
