"""`ffcomp bench shards [--quick] [--json FILE]`: how much fleet load one host holds with N servers.

In ONE run, three deployments on loopback, all started at once (idle while another is measured)
and each recording as `ffcomp serve` does by default:

* ``one``: `ffcomp serve`, a single server reached directly (peer), as deployed without sharding;
* ``one_routed``: `ffcomp serve --shards 1`, the same server behind the router that --shards opens;
* ``two``: `ffcomp serve --shards 2`, two servers sharing the fleet behind that router.

One AI host (this process, one thread) drives R robots at HZ with one batch predict and one
batch observe per tick (bench.service's plant and accounting: a reply later than 5 ms is a
timeout; missed ticks are skipped). The load grows in robots at a fixed rate, and at each load the
three deployments are measured in turn (same machine state), each up to ``attempts`` times until
it holds the load; a deployment leaves the search after two failed loads in a row. A load is held when the servers answer it and learn it: >= 95 % of the
rate, p99 <= 5 ms (bench.service's criterion) AND the samples learned in the window are >= 90 % of
the observations sent (a server whose learning queue falls behind drops work while it still
answers fast: it does not hold the fleet). Both verdicts are reported. Before each load the
deployment's learning queues are drained. Server CPU is the sum over the deployment's processes
(the --shards parent, which routes, included).
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Sequence

from ffcomp.bench.failover import client_mode_config
from ffcomp.bench.service import (P99_LIMIT_US, PREFIX_SERVER, Service, SimRobot, _fleet_run, _server_counters,
                                  cpu_seconds, free_port, held, machine_note, percentiles_us, write_fleet_file,
                                  write_json, WINDOW)

HZ = 500
ROBOTS = (2, 4, 6, 8, 10, 12, 14, 16, 20, 24, 32)
QUICK_ROBOTS = (4, 8)
TARGET_RATIO = 1.6
LEARNED_FRACTION = 0.9
DEPLOYMENTS = ("one", "one_routed", "two")


def _process_tree(pid: int) -> list[int]:
    """``pid`` and its descendants (from /proc/<pid>/task/*/children)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        try:
            for task in os.listdir(f"/proc/{p}/task"):
                todo += [int(c) for c in Path(f"/proc/{p}/task/{task}/children").read_text().split()]
        except OSError:
            continue
    return out


def _cpu(pid: int) -> float:
    total = 0.0
    for p in _process_tree(pid):
        try:
            total += cpu_seconds(p)
        except OSError:  # gone meanwhile
            pass
    return total


def start(name: str, fleet_file: Path, data: Path) -> Service:
    port = free_port()
    args = ["--prefix", PREFIX_SERVER, "--fleet", str(fleet_file), "--data", str(data / name), "--log-level", "WARNING",
            "--server-id", f"bench-{name.replace('_', '-')}"]
    if name != "one":
        args += ["--shards", "1" if name == "one_routed" else "2"]
    return Service([sys.executable, "-m", "ffcomp", "serve"], args, PREFIX_SERVER, name, port=port)


def open_client(service: Service, shards: int) -> Any:
    from ffcomp.clients import CompensationClient

    conf = client_mode_config(service.endpoint) if shards else service.endpoint
    if shards:
        service.wait_listening(120.0)
    client = CompensationClient(conf, service.prefix, timeout=WINDOW, backoff_after=0)
    deadline = time.monotonic() + 180.0
    while len(_server_tokens(client)) < max(1, shards):
        if service.proc.poll() is not None or time.monotonic() > deadline:
            client.close()
            raise RuntimeError(f"{service.name} not ready:\n{service.log_tail()}")
        time.sleep(0.1)
    return client


def _server_tokens(client: Any) -> list[str]:
    return [str(r.ok.key_expr) for r in client.session.liveliness().get(f"{client.prefix}/server/*", timeout=2.0)
            if r.ok is not None]


def measure(client: Any, pid: int, name: str, n_robots: int, hz: float, duration: float) -> dict[str, Any]:
    ids = [f"s{n_robots:02d}-{i:02d}" for i in range(n_robots)]  # a fresh fleet per load
    robots = [SimRobot(client, rid, i, hz) for i, rid in enumerate(ids)]
    _fleet_run(robots, hz, 1.0, record=False, batch=True)  # first contacts, claims, min_samples
    before = _server_counters(client, ids)
    cpu0 = _cpu(pid)
    run = _fleet_run(robots, hz, duration, record=True, batch=True)
    cpu1 = _cpu(pid)
    after = _server_counters(client, ids)
    tally = run["tally"]
    entry = {"deployment": name, "robots": n_robots, "hz": hz, "achieved_hz": round(run["ticks"] / run["elapsed"], 1),
             "predicts_per_s": round(run["predicts"] / run["elapsed"]), "timeouts": tally.timeouts,
             "lost": tally.lost, "errors": tally.errors, **percentiles_us(tally.rtts),
             "server_cpu_fraction": round((cpu1 - cpu0) / run["elapsed"], 3),
             "server_cpu_us_per_msg": round(1e6 * (cpu1 - cpu0) / max(1, run["predicts"] + run["observes"]), 1),
             "learned": after["samples"] - before["samples"], "dropped": after["dropped"] - before["dropped"]}
    entry["observes"] = run["observes"]
    entry["learned_fraction"] = round(entry["learned"] / max(1, run["observes"]), 3)
    entry["held_latency_only"] = held(entry, P99_LIMIT_US)
    entry["held_p99_5ms"] = entry["held_latency_only"] and entry["learned_fraction"] >= LEARNED_FRACTION
    return entry


def wait_drained(client: Any, timeout: float = 60.0) -> float:
    """Until every server's learning queue is (nearly) empty; the seconds it took."""
    from ffcomp.bench.service import server_stats_of

    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        ids = [t.rsplit("/", 1)[-1] for t in _server_tokens(client)]
        queued = [((server_stats_of(client, sid) or {}).get("learning") or {}).get("queued", 0) for sid in ids]
        if all(q < 50 for q in queued):
            break
        time.sleep(0.2)
    return round(time.monotonic() - t0, 2)


def run(quick: bool = False, robots_grid: Sequence[int] | None = None, hz: float = HZ,
        duration: float | None = None, attempts: int | None = None, progress: bool = True) -> dict[str, Any]:
    t0 = time.monotonic()

    def say(msg: str) -> None:
        if progress:
            print(f"[bench shards {time.monotonic() - t0:5.1f} s] {msg}", file=sys.stderr, flush=True)

    grid = tuple(robots_grid or (QUICK_ROBOTS if quick else ROBOTS))
    duration = duration if duration is not None else (1.0 if quick else 4.0)
    attempts = attempts if attempts is not None else (1 if quick else 2)
    res: dict[str, Any] = {"bench": "shards", "version": 1, "quick": quick, "machine": machine_note(),
                           "settings": {"hz": hz, "robots_grid": list(grid), "duration_s": duration, "attempts": attempts,
                                        "mode": "batch (one predict query and one observe put per tick)",
                                        "deadline_ms": 5.0, "p99_limit_us": P99_LIMIT_US,
                                        "deployments": {"one": "ffcomp serve (peer, direct)",
                                                        "one_routed": "ffcomp serve --shards 1",
                                                        "two": "ffcomp serve --shards 2"}}}
    with tempfile.TemporaryDirectory(prefix="ffcomp-bench-shards-") as tmp:
        fleet_file = write_fleet_file(Path(tmp))
        services = {name: start(name, fleet_file, Path(tmp)) for name in DEPLOYMENTS}
        clients: dict[str, Any] = {}
        try:
            for name, shards in (("one", 0), ("one_routed", 1), ("two", 2)):
                clients[name] = open_client(services[name], shards)
            say("the three deployments are up")
            entries: list[dict[str, Any]] = []
            failed_in_row = {name: 0 for name in DEPLOYMENTS}
            for n in grid:
                for name in DEPLOYMENTS:
                    if failed_in_row[name] >= 2:
                        continue
                    for attempt in range(1, attempts + 1):  # the machine is shared: a miss may be a neighbour's
                        drained = wait_drained(clients[name])
                        e = measure(clients[name], services[name].pid, name, n, hz, duration)
                        e.update(drain_wait_s=drained, attempt=attempt)
                        entries.append(e)
                        say(f"{name:<10} {n:>2} x {hz:g} Hz (attempt {attempt}): achieved {e['achieved_hz']:.0f} Hz, "
                            f"p50/p99 {e['rtt_us_p50']:.0f}/{e['rtt_us_p99']:.0f} us, learned "
                            f"{e['learned_fraction']:.2f}, server CPU {e['server_cpu_fraction']:.2f} -> "
                            f"{'held' if e['held_p99_5ms'] else 'not held'}")
                        if e["held_p99_5ms"]:
                            break
                    failed_in_row[name] = 0 if e["held_p99_5ms"] else failed_in_row[name] + 1
                if all(v >= 2 for v in failed_in_row.values()):
                    break
        finally:
            for c in clients.values():
                c.close()
            for s in services.values():
                s.stop()
    res["entries"] = entries
    for suffix, key in (("", "held_p99_5ms"), ("_latency_only", "held_latency_only")):
        best = {name: max((e for e in entries if e["deployment"] == name and e[key]),
                          key=lambda e: e["predicts_per_s"], default=None) for name in DEPLOYMENTS}
        res["highest_held" + suffix] = {
            name: None if e is None else {k: e[k] for k in ("robots", "hz", "predicts_per_s", "rtt_us_p99",
                                                           "learned_fraction", "server_cpu_fraction")}
            for name, e in best.items()}
        single = max((e["predicts_per_s"] for name, e in best.items() if name != "two" and e is not None), default=0)
        two = best["two"]["predicts_per_s"] if best["two"] else 0
        res["ratio_two_to_best_single" + suffix] = round(two / single, 3) if single else None
    res["targets"] = {"two_shards_hold_1_6x": (res["ratio_two_to_best_single"] or 0) >= TARGET_RATIO}
    res["machine_after"] = {k: v for k, v in machine_note().items() if k in ("loadavg", "pressure_cpu")}
    return res


def print_report(res: dict[str, Any]) -> None:
    m = res["machine"]
    print(f"\nmachine: {m.get('cpu_model', '?')} x{m.get('cpus')}, load {m.get('loadavg')} (shared: timings are noisy)")
    cols = ("deployment", "robots", "hz", "achieved_hz", "predicts_per_s", "timeouts", "rtt_us_p50", "rtt_us_p99",
            "server_cpu_fraction", "learned_fraction", "held_latency_only", "held_p99_5ms")
    print("  ".join(f"{c:>12}" for c in cols))
    for e in res["entries"]:
        print("  ".join(f"{str(e[c]):>12}" for c in cols))
    for suffix, label in (("", "answered at p99 <= 5 ms and learned"), ("_latency_only", "answered at p99 <= 5 ms")):
        for name, best in res["highest_held" + suffix].items():
            print(f"highest load {label}, {name}: " + (
                f"{best['robots']} robots x {best['hz']:g} Hz = {best['predicts_per_s']} predicts/s" if best else "none"))
        print(f"  two shards / best single: {res['ratio_two_to_best_single' + suffix]}")
    print(f"target: two shards hold >= {TARGET_RATIO}x the best single (answered and learned): "
          f"{'met' if res['targets']['two_shards_hold_1_6x'] else 'MISSED'}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="ffcomp bench shards", description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="two small loads, 1 s each (a smoke check)")
    p.add_argument("--robots", type=int, nargs="+", metavar="N", help=f"robot counts to try (default {ROBOTS})")
    p.add_argument("--hz", type=float, default=HZ)
    p.add_argument("--duration", type=float, help="seconds per load (default 4)")
    p.add_argument("--attempts", type=int, help="tries per load and deployment (default 2)")
    p.add_argument("--json", metavar="FILE")
    args = p.parse_args(argv)
    res = run(args.quick, args.robots, args.hz, args.duration, args.attempts)
    print_report(res)
    write_json(args.json, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
