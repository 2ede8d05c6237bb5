"""`ffcomp bench failover [--robots N] [--hz HZ] [--json FILE]`: one server of two is killed.

The deployment of the README: a router (`ffcomp router`), two `ffcomp serve --mode client`
servers sharing one fleet, and one AI host driving N robots at HZ through the router with one
batch predict and one batch observe per tick (bench.service's plant: the command issued τ ago
comes back plus a disturbance, so every robot learns throughout). After ``before`` seconds the
server that owns more robots is killed with SIGKILL; after ``after`` more seconds it is started
again (same server id) and the run goes on for ``back`` seconds.

Measured, from what the client saw and the owner tokens (``<prefix>/owner/<robot>/<server>``):

* per robot of the killed server: the time from the kill to its first good reply (served again),
  and the learning lost: its sample count in the last reply before the kill minus the count in the
  first reply after the takeover (samples the model no longer holds), also in seconds of samples;
* double ownership: for every robot, the time two servers held its token at once (0 expected),
  and the servers' own conflict counters;
* the client's fallbacks by reason (counted by the client, never raised into the loop);
* after the restart: every robot owned as the hash says, with no split and no sample count reset.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from ffcomp.bench.service import (TAU, Service, SimRobot, free_port, machine_note, server_stats_of,
                                  write_fleet_file, write_json)

PREFIX = "ffcomp-failover"
CLIENT_TIMEOUT = 0.02  # s: the predict timeout here. This run measures ownership, not latency: on a
# loaded 2-core machine the default 5 ms would make robots fall back (and back off, and not learn)
# for reasons that have nothing to do with the failover
SERVED_AGAIN_LIMIT_S = 3.0
LOST_LIMIT_S = 1.0


def client_mode_config(endpoint: str) -> Any:
    """A Zenoh client of the router at ``endpoint``, no scouting (what every part here uses)."""
    import zenoh

    conf = zenoh.Config()
    for key, value in (("mode", '"client"'), ("connect/endpoints", json.dumps([endpoint])),
                       ("scouting/multicast/enabled", "false"), ("scouting/gossip/enabled", "false")):
        conf.insert_json5(key, value)
    return conf


def start_router(port: int) -> Service:
    return Service([sys.executable, "-m", "ffcomp", "router"], [], PREFIX, "router", port=port)


def start_shard(router: Service, fleet_file: Path, server_id: str, data: Path, *extra: str) -> Service:
    args = ["--mode", "client", "--connect", router.endpoint, "--prefix", PREFIX, "--fleet", str(fleet_file),
            "--server-id", server_id, "--data", str(data), "--log-level", "WARNING", *extra]
    return Service([sys.executable, "-m", "ffcomp", "serve"], args, PREFIX, server_id, port=router.port, listen=False)


class OwnerWatch:
    """Every owner token that comes and goes, with its arrival time (a liveliness subscriber)."""

    def __init__(self, session: Any, prefix: str) -> None:
        import zenoh

        from ffcomp.schemas import keys

        self.prefix = prefix
        self.events: list[tuple[float, str, str, bool]] = []  # (monotonic, robot, server, present)
        self._keys = keys
        self._sub = session.liveliness().declare_subscriber(keys.owner_wildcard(prefix), zenoh.handlers.FifoChannel(65536),
                                                            history=True)

    def drain(self) -> None:
        import zenoh

        while (s := self._sub.try_recv()) is not None:
            robot, server = self._keys.split_owner_key(str(s.key_expr), self.prefix)
            self.events.append((time.monotonic(), robot, server, s.kind == zenoh.SampleKind.PUT))

    def owners(self) -> dict[str, set[str]]:
        """robot -> the servers holding its token now."""
        self.drain()
        now: dict[str, set[str]] = {}
        for _, robot, server, present in self.events:
            (now.setdefault(robot, set()).add if present else now.setdefault(robot, set()).discard)(server)
        return now

    def double_owned_s(self, end: float) -> dict[str, float]:
        """robot -> seconds during which two or more servers held its token."""
        self.drain()
        out: dict[str, float] = {}
        holders: dict[str, set[str]] = {}
        since: dict[str, float] = {}
        for t, robot, server, present in sorted(self.events):
            h = holders.setdefault(robot, set())
            before = len(h) >= 2
            (h.add if present else h.discard)(server)
            if len(h) >= 2 and not before:
                since[robot] = t
            elif before and len(h) < 2:
                out[robot] = out.get(robot, 0.0) + t - since.pop(robot)
        for robot, t in since.items():
            out[robot] = out.get(robot, 0.0) + end - t
        return {r: round(s, 4) for r, s in out.items() if s > 0}

    def close(self) -> None:
        self._sub.undeclare()


def _tick(client: Any, sims: list[SimRobot], t: float) -> dict[str, Any]:
    results = client.predict_batch({s.bot.robot_id: s.v_des(t) for s in sims}, t=t)
    for s in sims:
        r = results[s.bot.robot_id]
        s.commanded(t, r.v_cmd, r.seq)
    due = {s.bot.robot_id: m for s in sims if (m := s.measurement_due()) is not None}
    if due:
        client.observe_batch({rid: m[1] for rid, m in due.items()}, t={rid: m[0] for rid, m in due.items()})
    return results


def _drive(client: Any, sims: list[SimRobot], hz: float, seconds: float, trace: list[tuple[float, dict[str, Any]]]) -> None:
    """Ticks at ``hz`` for ``seconds`` (late ticks skipped, never burst); each tick's results in ``trace``."""
    period = 1.0 / hz
    end = time.monotonic() + seconds
    next_tick = time.monotonic()
    while (now := time.monotonic()) < end:
        if now < next_tick:
            time.sleep(next_tick - now)
        next_tick += period
        if time.monotonic() - next_tick > period:
            next_tick += period * math.ceil((time.monotonic() - next_tick) / period)
        t = client.clock()
        trace.append((time.monotonic(), _tick(client, sims, t)))


def _served_again(trace: list[tuple[float, dict[str, Any]]], robot: str, t_kill: float) -> tuple[float | None, int | None]:
    """(seconds from the kill to the robot's first good reply after it, that reply's sample count)."""
    for t, results in trace:
        if t <= t_kill:
            continue
        r = results[robot]
        if not r.fallback:
            return t - t_kill, int((r.model or {}).get("samples", 0))
    return None, None


def _last_before(trace: list[tuple[float, dict[str, Any]]], robot: str, t_kill: float) -> int | None:
    n = None
    for t, results in trace:
        if t > t_kill:
            break
        r = results[robot]
        if not r.fallback:
            n = int((r.model or {}).get("samples", 0))
    return n


def run(robots: int = 20, hz: float = 100.0, before: float = 3.0, after: float = 4.0, back: float = 4.0,
        restart: bool = True, timeout: float = CLIENT_TIMEOUT, progress: bool = True) -> dict[str, Any]:
    from ffcomp.clients import CompensationClient
    from ffcomp.service.ownership import owner_of

    t0 = time.monotonic()

    def say(msg: str) -> None:
        if progress:
            print(f"[bench failover {time.monotonic() - t0:5.1f} s] {msg}", file=sys.stderr, flush=True)

    res: dict[str, Any] = {"bench": "failover", "version": 1, "machine": machine_note(),
                           "settings": {"robots": robots, "hz": hz, "before_s": before, "after_s": after,
                                        "back_s": back, "tau_s": TAU, "client_timeout_s": timeout, "mode": "batch, through one router",
                                        "servers": ["shard-a", "shard-b"]}}
    ids = [f"fo{i:02d}" for i in range(robots)]
    with tempfile.TemporaryDirectory(prefix="ffcomp-failover-") as tmp:
        tmpdir = Path(tmp)
        fleet_file = write_fleet_file(tmpdir)
        router = start_router(free_port())
        services: list[Service] = [router]
        client = watch = None
        try:
            router.wait_listening(60.0)
            shards = {sid: start_shard(router, fleet_file, sid, tmpdir / sid, "--no-record") for sid in ("shard-a", "shard-b")}
            services += shards.values()
            client = CompensationClient(client_mode_config(router.endpoint), PREFIX, timeout=timeout)
            watch = OwnerWatch(client.session, PREFIX)
            deadline = time.monotonic() + 120.0
            while len(_servers(client)) < 2:  # both up (their start-up compiles nothing: numba caches)
                for s in shards.values():
                    if s.proc.poll() is not None:
                        raise RuntimeError(f"{s.name} exited:\n{s.log_tail()}")
                if time.monotonic() > deadline:
                    raise RuntimeError("the two servers did not come up within 120 s")
                time.sleep(0.05)
            say("router and two servers up")
            sims = [SimRobot(client, rid, i, hz) for i, rid in enumerate(ids)]
            trace: list[tuple[float, dict[str, Any]]] = []
            _drive(client, sims, hz, before, trace)
            owners = {r: sorted(s) for r, s in watch.owners().items()}
            layout = {sid: sorted(r for r in ids if owners.get(r) == [sid]) for sid in shards}
            victim = max(layout, key=lambda sid: len(layout[sid]))
            survivor = next(s for s in shards if s != victim)
            say(f"layout {{{', '.join(f'{k}: {len(v)}' for k, v in layout.items())}}}; SIGKILL {victim}")
            stats_before = client.stats()
            t_kill = time.monotonic()
            os.kill(shards[victim].pid, signal.SIGKILL)
            shards[victim].proc.wait(10)
            _drive(client, sims, hz, after, trace)
            owners_after = {r: sorted(s) for r, s in watch.owners().items()}
            per_robot = {}
            for rid in layout[victim]:
                gap, n_after = _served_again(trace, rid, t_kill)
                n_before = _last_before(trace, rid, t_kill)
                lost = None if n_after is None or n_before is None else max(0, n_before - n_after)
                per_robot[rid] = {"served_again_s": None if gap is None else round(gap, 4), "n_before": n_before,
                                  "n_after": n_after, "lost_samples": lost,
                                  "lost_s": None if lost is None else round(lost / hz, 3)}
            others_fell = sum(1 for t, rs in trace if t > t_kill for rid in layout[survivor] if rs[rid].fallback)
            gaps = [p["served_again_s"] for p in per_robot.values()]
            losses = [p["lost_s"] for p in per_robot.values()]
            stats_after = client.stats()
            res["failover"] = {
                "killed": victim, "survivor": survivor, "layout_before": layout,
                "owners_after": {sid: sorted(r for r in ids if owners_after.get(r) == [sid]) for sid in shards},
                "robots_taken_over": len(per_robot), "per_robot": per_robot,
                "served_again_s_max": None if None in gaps or not gaps else max(gaps),
                "served_again_s_median": None if None in gaps or not gaps else round(float(np.median(gaps)), 4),
                "lost_s_max": None if None in losses or not losses else max(losses),
                "lost_s_median": None if None in losses or not losses else round(float(np.median(losses)), 3),
                "survivor_robots_fallbacks_after_kill": others_fell,
                "client_fallback_reasons": _diff(stats_after["fallback_reasons"], stats_before["fallback_reasons"]),
                "survivor_ownership": (server_stats_of(client, survivor) or {}).get("ownership"),
            }
            say(f"taken over: {len(per_robot)} robots, served again after max "
                f"{res['failover']['served_again_s_max']} s, lost max {res['failover']['lost_s_max']} s")
            if restart:
                say(f"restarting {victim}")
                shards[victim] = start_shard(router, fleet_file, victim, tmpdir / victim, "--no-record")
                services.append(shards[victim])
                stats_before = client.stats()
                t_restart = time.monotonic()
                while len(_servers(client)) < 2:  # the fleet is driven on while it starts
                    if shards[victim].proc.poll() is not None or time.monotonic() - t_restart > 120.0:
                        raise RuntimeError(f"{victim} did not come back:\n{shards[victim].log_tail()}")
                    _drive(client, sims, hz, 0.2, trace)
                res["restart_s"] = round(time.monotonic() - t_restart, 2)
                _drive(client, sims, hz, back, trace)
                owners_end = {r: sorted(s) for r, s in watch.owners().items()}
                want = {r: owner_of(r, shards) for r in ids}
                n_end = {rid: _last_before(trace, rid, time.monotonic()) for rid in ids}
                res["return"] = {
                    "owners_as_hashed": sum(1 for r in ids if owners_end.get(r) == [want[r]]),
                    "robots": robots,
                    "owners_end": {sid: sorted(r for r in ids if owners_end.get(r) == [sid]) for sid in shards},
                    "client_fallback_reasons": _diff(client.stats()["fallback_reasons"], stats_before["fallback_reasons"]),
                    "samples_end_min": min((n for n in n_end.values() if n is not None), default=None),
                    "ownership": {sid: (server_stats_of(client, sid) or {}).get("ownership") for sid in shards},
                }
                say(f"after the return: {res['return']['owners_as_hashed']}/{robots} owned as hashed")
            res["double_owned_s"] = watch.double_owned_s(time.monotonic())
            total = client.stats()
            res["client"] = {"total": total["total"], "fallback_reasons": total["fallback_reasons"]}
        finally:
            if watch is not None:
                watch.close()
            if client is not None:
                client.close()
            for s in reversed(services):
                s.stop()
    f = res.get("failover", {})
    res["targets"] = {
        "served_again_within_3s": f.get("served_again_s_max") is not None and f["served_again_s_max"] <= SERVED_AGAIN_LIMIT_S,
        "lost_at_most_1s": f.get("lost_s_max") is not None and f["lost_s_max"] <= LOST_LIMIT_S,
        "no_robot_learned_by_two": not res.get("double_owned_s") and all(
            (o or {}).get("conflicts", 0) == 0 for o in [f.get("survivor_ownership"),
                                                           *((res.get("return") or {}).get("ownership") or {}).values()]),
        "fallbacks_counted": sum(res["client"]["fallback_reasons"].values()) == res["client"]["total"]["fallbacks"],
    }
    return res


def _servers(client: Any) -> set[str]:
    return {str(r.ok.key_expr) for r in client.session.liveliness().get(f"{PREFIX}/server/*", timeout=2.0)
            if r.ok is not None}


def _diff(a: dict[str, int], b: dict[str, int]) -> dict[str, int]:
    return {k: a.get(k, 0) - b.get(k, 0) for k in a if a.get(k, 0) - b.get(k, 0)}


def print_report(res: dict[str, Any]) -> None:
    f, s = res["failover"], res["settings"]
    print(f"\n{s['robots']} robots x {s['hz']:g} Hz, two servers through a router; SIGKILL {f['killed']} "
          f"({f['robots_taken_over']} robots)")
    print(f"{'robot':<8}{'served again s':>16}{'n before':>10}{'n after':>9}{'lost s':>8}")
    for rid, p in f["per_robot"].items():
        print(f"{rid:<8}{str(p['served_again_s']):>16}{str(p['n_before']):>10}{str(p['n_after']):>9}{str(p['lost_s']):>8}")
    print(f"served again: median {f['served_again_s_median']} s, max {f['served_again_s_max']} s (target <= "
          f"{SERVED_AGAIN_LIMIT_S:g} s); learning lost: median {f['lost_s_median']} s, max {f['lost_s_max']} s "
          f"(target <= {LOST_LIMIT_S:g} s)")
    print(f"the survivor's own robots fell back {f['survivor_robots_fallbacks_after_kill']} times after the kill; "
          f"client fallbacks after the kill by reason: {f['client_fallback_reasons']}")
    r = res.get("return")
    if r:
        print(f"after the return: {r['owners_as_hashed']}/{r['robots']} robots owned as the hash says; "
              f"fallbacks {r['client_fallback_reasons']}; conflicts "
              f"{ {k: (v or {}).get('conflicts') for k, v in r['ownership'].items()} }")
    print(f"double ownership (s per robot, from the owner tokens): {res['double_owned_s'] or 'none'}")
    print("targets: " + ", ".join(f"{k} {'met' if v else 'MISSED'}" for k, v in res["targets"].items()))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="ffcomp bench failover", description=__doc__.split("\n")[0])
    p.add_argument("--robots", type=int, default=20)
    p.add_argument("--hz", type=float, default=100.0)
    p.add_argument("--before", type=float, default=3.0, help="seconds driven before the kill")
    p.add_argument("--after", type=float, default=4.0, help="seconds driven after the kill")
    p.add_argument("--back", type=float, default=4.0, help="seconds driven after the killed server is back")
    p.add_argument("--timeout", type=float, default=CLIENT_TIMEOUT, help="the client's predict timeout, s")
    p.add_argument("--json", metavar="FILE")
    args = p.parse_args(argv)
    res = run(args.robots, args.hz, args.before, args.after, args.back, timeout=args.timeout)
    print_report(res)
    write_json(args.json, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
