"""`ffcomp bench soak`: long runs of a real server, and what overload does to it.

Three cases, each against a fresh `ffcomp serve` (recording on, its default) on 127.0.0.1:

* ``soak``: 11 robots × 100 Hz (one batch predict and one batch observe per tick, as an SSL AI
  sends them) for ``--minutes`` (default 10). Per window of ``--window`` seconds: predict
  p50/p99, timeouts, the server's resident memory, the robots' model sizes. Targets: no timeouts,
  p99 stable over time (the worst window ≤ 2 × the median window), RSS growth after the warm-up
  ≤ 20 MB, model sizes bounded (the last window's total ≤ 1.5 × the total at the first window
  after warm-up).
* ``fleet``: ``--robots`` robots (default 1000) at 10 Hz for ``--fleet-minutes`` (default 5), in
  batches of 50, with the fleet listing polled at 1 Hz throughout. Target: predict p99 ≤ 5 ms.
* ``overload``: the largest fleet at 100 Hz the server holds at p99 ≤ 5 ms is found first (11,
  22, 44, … robots), then 4 × that many robots run for ``--overload-seconds``. Targets: the
  learning queue stays within its bound (drops are counted by the server), the server stays up,
  and ≥ 90 % of the predicts get an answer (late ones count as timeouts, not as lost).

Prints a table per case and writes JSON (``--json``). ``--quick`` runs each case for seconds.
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from ffcomp.bench.late_replies import Sent, cpu_times, explain
from ffcomp.bench.service import (DEADLINE, WINDOW, SimRobot, Tally, ab_fleet, cpu_seconds, handler_brief,
                                  machine_note, open_client, percentiles_us, server_stats, start_echo, start_server,
                                  write_fleet_file)

P99_LIMIT_US = 5000.0
RSS_GROWTH_LIMIT_MB = 20.0
BATCH = 50  # robots per batch message in the fleet case (the wire allows 64)


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return math.nan


def _model_sizes(client: Any) -> int:
    return sum(int(e.get("model_size", 0)) for listing in client.fleet(timeout=5.0) for e in listing["robots"])


def _tick(client: Any, robots: list[SimRobot], t: float, tally: Tally, sent: list[Sent] | None = None) -> None:
    for group in (robots[i:i + BATCH] for i in range(0, len(robots), BATCH)):
        send_ns = time.time_ns()
        results = client.predict_batch({sim.bot.robot_id: sim.v_des(t) for sim in group}, t=t)
        late_before = tally.timeouts
        for sim in group:
            r = results[sim.bot.robot_id]
            sim.commanded(t, r.v_cmd, r.seq)
            tally.add(r)
        if sent is not None:
            rtt = max((WINDOW if r.rtt is None else r.rtt) for r in results.values())
            sent.append(Sent(t, send_ns, rtt, tally.timeouts - late_before))
        due = {sim.bot.robot_id: m for sim in group if (m := sim.measurement_due()) is not None}
        if due:
            client.observe_batch({rid: m[1] for rid, m in due.items()}, t={rid: m[0] for rid, m in due.items()})


def _paced_windows(client: Any, robots: list[SimRobot], hz: float, seconds: float, window: float,
                   on_window, poll_fleet_hz: float = 0.0, sent: list[Sent] | None = None) -> None:
    """Drive the fleet at ``hz`` for ``seconds``; call on_window(index, tally) every ``window`` s."""
    period = 1.0 / hz
    clock = robots[0].bot._clock
    start = time.perf_counter()
    next_tick, next_window, next_poll = start, start + window, start
    tally, index = Tally([]), 0
    while time.perf_counter() - start < seconds:
        now = time.perf_counter()
        if now < next_tick:
            time.sleep(next_tick - now)
        next_tick = max(next_tick + period, time.perf_counter() - period)
        _tick(client, robots, clock(), tally, sent)
        now = time.perf_counter()
        if poll_fleet_hz and now >= next_poll:
            client.fleet(timeout=2.0)  # what a dashboard does; must not stall the predicts
            next_poll = now + 1.0 / poll_fleet_hz
        if now >= next_window:
            on_window(index, tally)
            tally, index = Tally([]), index + 1
            next_window += window
    if tally.rtts:  # the last, partial window
        on_window(index, tally)


def soak(fleet_file: Path, minutes: float, window: float, warmup_windows: int) -> dict[str, Any]:
    srv = start_server(fleet_file, name="soak")
    client = open_client(srv)
    try:
        robots = [SimRobot(client, f"soak{i:02d}", i, 100.0) for i in range(11)]
        rows: list[dict[str, Any]] = []
        cpu = [cpu_seconds(srv.pid)]
        machine = [cpu_times()]
        sent: list[Sent] = []

        def on_window(i: int, tally: Tally) -> None:
            cpu.append(cpu_seconds(srv.pid))
            machine.append(cpu_times())
            m0, m1 = machine[-2], machine[-1]
            total = max(1e-9, m1["total"] - m0["total"])
            rows.append({"window": i, **percentiles_us(tally.rtts), "n": len(tally.rtts), "timeouts": tally.timeouts,
                         "rss_mb": round(rss_mb(srv.pid), 1), "model_size_total": _model_sizes(client),
                         "server_cpu_fraction": round((cpu[-1] - cpu[-2]) / window, 3),
                         # of all CPUs' time in the window: taken by the hypervisor, and idle
                         "machine_steal_fraction": round((m1["steal"] - m0["steal"]) / total, 3),
                         "machine_idle_fraction": round((m1["idle"] - m0["idle"]) / total, 3)})
            r = rows[-1]
            print(f"  soak window {i:3d}: p50 {r['rtt_us_p50']:7.0f} us  p99 {r['rtt_us_p99']:7.0f} us  "
                  f"timeouts {r['timeouts']:4d}  RSS {r['rss_mb']:6.1f} MB  model sizes {r['model_size_total']}  "
                  f"steal {r['machine_steal_fraction']:.2f} idle {r['machine_idle_fraction']:.2f}",
                  file=sys.stderr, flush=True)

        _paced_windows(client, robots, 100.0, 60.0 * minutes, window, on_window, sent=sent)
        final_stats = server_stats(client) or {}
        gc_long = final_stats.get("gc_long_pauses") or []
    finally:
        client.close()
        srv.stop()
    after = rows[warmup_windows:] or rows
    p99s = [r["rtt_us_p99"] for r in after]
    growth = after[-1]["rss_mb"] - after[0]["rss_mb"]
    sizes = (after[0]["model_size_total"], after[-1]["model_size_total"])
    out = {"minutes": minutes, "window_s": window, "warmup_windows": warmup_windows, "windows": rows,
           "timeouts": sum(r["timeouts"] for r in rows), "p99_median_us": statistics.median(p99s),
           "p99_worst_us": max(p99s), "rss_growth_after_warmup_mb": round(growth, 1),
           "model_size_first_last": sizes}
    assert srv.data_dir is not None
    out["late_replies"] = explain(sent, DEADLINE, [srv.data_dir / "logs"], gc_long)
    if len(rows) >= 3:  # do the timeouts follow how busy the whole machine was?
        idle = [r["machine_idle_fraction"] for r in rows]
        late = [r["timeouts"] for r in rows]
        if statistics.pstdev(idle) > 0 and statistics.pstdev(late) > 0:
            out["timeouts_vs_machine_idle_correlation"] = round(statistics.correlation(idle, late), 3)
    # the server's own handler times (wall and CPU, its recent window): wall far above CPU = the
    # handler waited (for the GIL, or for a CPU)
    out["server_handlers"] = handler_brief(final_stats)
    out["targets"] = {"no_timeouts": out["timeouts"] == 0,
                      "p99_stable": out["p99_worst_us"] <= 2.0 * out["p99_median_us"],
                      "rss_growth_20mb": growth <= RSS_GROWTH_LIMIT_MB,
                      "model_sizes_bounded": sizes[1] <= 1.5 * max(1, sizes[0])}
    return out


def big_fleet(fleet_file: Path, n_robots: int, minutes: float, window: float) -> dict[str, Any]:
    srv = start_server(fleet_file, ["--cfg", "transport/link/rx/buffer_size:1048576"], name="fleet")
    client = open_client(srv, timeout=0.05)
    try:
        robots = [SimRobot(client, f"fl{i:04d}", i, 10.0) for i in range(n_robots)]
        rows: list[dict[str, Any]] = []
        all_rtts: list[float] = []

        def on_window(i: int, tally: Tally) -> None:
            all_rtts.extend(tally.rtts)
            rows.append({"window": i, **percentiles_us(tally.rtts), "n": len(tally.rtts), "timeouts": tally.timeouts,
                         "rss_mb": round(rss_mb(srv.pid), 1)})
            r = rows[-1]
            print(f"  fleet window {i:3d}: p50 {r['rtt_us_p50']:7.0f} us  p99 {r['rtt_us_p99']:7.0f} us  "
                  f"timeouts {r['timeouts']:5d}  RSS {r['rss_mb']:6.1f} MB", file=sys.stderr, flush=True)

        t0 = time.perf_counter()
        _paced_windows(client, robots, 10.0, 60.0 * minutes, window, on_window, poll_fleet_hz=1.0)
        elapsed = time.perf_counter() - t0
    finally:
        client.close()
        srv.stop()
    pct = percentiles_us(all_rtts)
    out = {"robots": n_robots, "hz": 10.0, "minutes": minutes, "fleet_polls_hz": 1.0, "windows": rows,
           "predicts": len(all_rtts), "predicts_per_s": round(len(all_rtts) / max(elapsed, 1e-9), 1), **pct,
           "timeouts": sum(r["timeouts"] for r in rows)}
    out["targets"] = {"p99_5ms": pct["rtt_us_p99"] <= P99_LIMIT_US}
    return out


def _held(client: Any, n_robots: int, seconds: float, tag: str) -> tuple[bool, dict[str, Any]]:
    robots = [SimRobot(client, f"{tag}{i:03d}", i, 100.0) for i in range(n_robots)]
    rtts: list[float] = []
    _paced_windows(client, robots, 100.0, seconds, seconds / 2, lambda i, t: rtts.extend(t.rtts))
    pct = percentiles_us(rtts)
    return pct["rtt_us_p99"] <= P99_LIMIT_US, {"robots": n_robots, **pct}


def overload(fleet_file: Path, seconds: float, step_seconds: float) -> dict[str, Any]:
    """Find the largest fleet at 100 Hz the server holds (p99 ≤ 5 ms), then run 4 × that."""
    srv = start_server(fleet_file, name="overload")
    client = open_client(srv)
    try:
        held_n, search = 0, []
        for n in (11, 22, 44, 88, 176):
            ok, entry = _held(client, n, step_seconds, f"s{n}-")
            search.append({**entry, "held": ok})
            print(f"  overload search: {n} robots x 100 Hz: p99 {entry['rtt_us_p99']:.0f} us -> "
                  f"{'held' if ok else 'not held'}", file=sys.stderr, flush=True)
            if not ok:
                break
            held_n = n
        n_over = 4 * max(held_n, 11)
        robots = [SimRobot(client, f"ov{i:03d}", i, 100.0) for i in range(n_over)]
        stats0 = server_stats(client) or {}
        queue_seen: list[int] = []
        tally = Tally([])

        def on_window(i: int, t: Tally) -> None:
            tally.rtts.extend(t.rtts)
            tally.timeouts += t.timeouts
            tally.lost += t.lost
            st = server_stats(client)
            if st:
                queue_seen.append(int(st["learning"]["queued"]))

        _paced_windows(client, robots, 100.0, seconds, 1.0, on_window)
        stats1 = server_stats(client) or {}
        alive = srv.proc.poll() is None
    finally:
        client.close()
        srv.stop()
    l0, l1 = stats0.get("learning", {}), stats1.get("learning", {})
    bound = int(l1.get("capacity", 0) or 0)
    pct = percentiles_us(tally.rtts)
    answered = 1.0 - tally.lost / max(1, len(tally.rtts))
    out = {"seconds": seconds, "search": search, "held_robots": held_n, "overload_robots": n_over,
           "predicts": len(tally.rtts), **pct, "timeouts": tally.timeouts,
           "predicts_answered_fraction": round(answered, 4),
           "queue_max_seen": max(queue_seen, default=0), "queue_bound": bound,
           "dropped_during": int(l1.get("dropped", 0)) - int(l0.get("dropped", 0)), "server_alive": alive}
    out["targets"] = {"queue_bounded": bound > 0 and out["queue_max_seen"] <= bound,
                      "server_alive": alive,
                      "predicts_answered": answered >= 0.9}
    return out


CAUSE_VARIANTS: dict[str, list[str]] = {"server": [], "no_record": ["--no-record"],
                                        "no_snapshots": ["--snapshot-interval", "0"],
                                        "background_nice": ["--background-nice", "10"]}


def causes(fleet_file: Path, seconds: float, segments: int) -> dict[str, Any]:
    """What the soak's timeouts come from: its load (11 x 100 Hz, batched) against the bare echo
    (decode, zero reply: no learning, recording, snapshots or GC pressure of the server) and the
    server as shipped, without recording and without periodic snapshots, all running at once, in
    alternating (ABBA) segments so that each sees the same machine. Timeouts per variant."""
    servers = {name: start_server(fleet_file, args, name=name) for name, args in CAUSE_VARIANTS.items()}
    servers["echo"] = start_echo()
    variants = {"echo": [], **CAUSE_VARIANTS}
    ab = ab_fleet(servers, variants, 11, 100, seconds, segments, modes=(True,))
    out: dict[str, Any] = {"seconds_each": seconds, "segments": segments, "variants": variants}
    for name in variants:
        e = ab[name + "_batch"]
        predicts = 11 * 100 * seconds  # requested; the achieved count is in the segments
        out[name] = {"timeouts": e["timeouts"], "timeout_rate": round(e["timeouts"] / max(1.0, predicts), 5),
                     "segments_timeouts": e["segments_timeouts"],
                     "rtt_us_p50": e["rtt_us_p50"], "rtt_us_p99": e["rtt_us_p99"],
                     "server_cpu_us_per_msg": e["server_cpu_us_per_msg"]}
    # per segment against the server as shipped (each segment runs every variant back to back)
    base = out["server"]["segments_timeouts"]
    out["paired_vs_server"] = {
        name: {"fewer_in_segments": sum(v < b for v, b in zip(out[name]["segments_timeouts"], base)),
               "more_in_segments": sum(v > b for v, b in zip(out[name]["segments_timeouts"], base)),
               "median_difference": statistics.median(v - b for v, b in zip(out[name]["segments_timeouts"], base))}
        for name in variants if name != "server"}
    out["targets"] = {"server_no_more_timeouts_than_echo_x2":
                      out["server"]["timeouts"] <= 2 * max(1, out["echo"]["timeouts"])}
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="ffcomp bench soak", description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="seconds per case (a smoke check)")
    p.add_argument("--minutes", type=float, default=10.0, help="soak length (default 10)")
    p.add_argument("--window", type=float, default=30.0, help="soak window, s (default 30)")
    p.add_argument("--robots", type=int, default=1000, help="fleet case robots (default 1000)")
    p.add_argument("--fleet-minutes", type=float, default=5.0, help="fleet case length (default 5)")
    p.add_argument("--overload-seconds", type=float, default=60.0, help="overload case length (default 60)")
    p.add_argument("--causes-seconds", type=float, default=120.0,
                   help="causes case: seconds per variant (default 120, in segments of 4 s)")
    p.add_argument("--only", choices=("soak", "fleet", "overload", "causes"), action="append",
                   help="run only these cases (causes is not run unless named)")
    p.add_argument("--json", metavar="FILE", help="write the results as JSON to FILE")
    args = p.parse_args(argv)
    if args.quick:
        args.minutes, args.window, args.robots, args.fleet_minutes, args.overload_seconds = 0.25, 5.0, 100, 0.15, 6.0
        args.causes_seconds = 4.0
    cases = args.only or ["soak", "fleet", "overload"]
    res: dict[str, Any] = {"bench": "soak", "version": 1, "quick": args.quick, "machine": machine_note(),
                           "deadline_ms": DEADLINE * 1e3}
    with tempfile.TemporaryDirectory(prefix="ffcomp-soak-") as tmp:
        fleet_file = write_fleet_file(Path(tmp))
        if "soak" in cases:
            print(f"[bench soak] soak: 11 x 100 Hz for {args.minutes:g} min", file=sys.stderr, flush=True)
            res["soak"] = soak(fleet_file, args.minutes, args.window, warmup_windows=1 if args.quick else 2)
        if "fleet" in cases:
            print(f"[bench soak] fleet: {args.robots} robots x 10 Hz for {args.fleet_minutes:g} min, listing at 1 Hz",
                  file=sys.stderr, flush=True)
            res["fleet"] = big_fleet(fleet_file, args.robots, args.fleet_minutes, args.window)
        if "overload" in cases:
            print(f"[bench soak] overload: 4 x the largest fleet held, {args.overload_seconds:g} s",
                  file=sys.stderr, flush=True)
            res["overload"] = overload(fleet_file, args.overload_seconds, 2.0 if args.quick else 6.0)
        if "causes" in cases:
            print(f"[bench soak] causes: the soak load against the echo and the server with parts off, ABBA, "
                  f"{args.causes_seconds:g} s each", file=sys.stderr, flush=True)
            res["causes"] = causes(fleet_file, args.causes_seconds, max(1, round(args.causes_seconds / 4.0)))
    res["machine_after"] = {k: v for k, v in machine_note().items() if k in ("loadavg", "pressure_cpu")}
    for name in cases:
        r = res[name]
        targets = ", ".join(f"{k} {'met' if v else 'MISSED'}" for k, v in r["targets"].items())
        brief = {k: r[k] for k in ("timeouts", "rtt_us_p50", "rtt_us_p99", "p99_median_us", "p99_worst_us",
                                   "rss_growth_after_warmup_mb", "predicts_per_s", "held_robots",
                                   "overload_robots", "queue_max_seen", "queue_bound", "dropped_during",
                                   "predicts_answered_fraction") if k in r}
        if name == "causes":
            brief = {v: {k: r[v][k] for k in ("timeouts", "rtt_us_p50", "rtt_us_p99")} for v in r["variants"]}
        print(f"{name:<9} {json.dumps(brief)}\n          targets: {targets}")
        lr = r.get("late_replies")
        if lr:
            print(f"          late batches {lr['late_batches']} of {lr['batches']} (robot replies "
                  f"{lr['late_robot_replies']}): mostly on the way to the server's reply {lr['late_mostly_to_server']}, "
                  f"mostly on the way back {lr['late_mostly_back']}; during a long GC pause {lr['late_with_gc_pause']}, "
                  f"near a snapshot pass {lr['late_near_snapshot']}; median to-server "
                  f"{lr.get('to_server_us_median_late')} us late vs {lr.get('to_server_us_median_on_time')} us on time")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2, allow_nan=False) + "\n")
        print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
