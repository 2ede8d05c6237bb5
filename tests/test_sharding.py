"""Servers on one prefix share the fleet (service/ownership.py): each robot has one owner, the
one the hash names among the live servers, which alone answers and learns it; a client reaches it
by id without knowing the layout; a robot claimed by two servers is reported by both and kept by
one; a killed server's robots are taken over with their models (bench/failover.py measures it)."""
from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import zenoh

from conftest import REPO, free_port, stop_process, wait_listening
from ffcomp.bench.failover import client_mode_config
from ffcomp.bench.failover import run as run_failover
from ffcomp.bench.service import server_stats_of
from ffcomp.clients import CompensationClient
from ffcomp.service.ownership import owner_of, score

FLEET = Path(__file__).parent / "data" / "fleets" / "test_fleet.toml"  # class "ssl": LWPR, min_samples 20
ROBOTS = [f"sh{i:02d}" for i in range(10)]


def _tokens(session, key: str) -> list[str]:
    return [str(r.ok.key_expr) for r in session.liveliness().get(key, timeout=2.0) if r.ok is not None]


def _owners(session) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for key in _tokens(session, "ffcomp/owner/**"):
        _, _, robot, server = key.split("/")
        out.setdefault(robot, []).append(server)
    return {r: sorted(s) for r, s in out.items()}


def _serve(port: int, server_id: str, tmp: Path, log) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "ffcomp", "serve", "--mode", "client", "--connect", f"tcp/127.0.0.1:{port}",
         "--fleet", str(FLEET), "--no-record", "--data", str(tmp / server_id), "--server-id", server_id],
        stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=str(REPO))


def _wait(cond, what: str, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, what
        time.sleep(0.05)


def test_two_servers_share_one_fleet_through_a_router(tmp_path: Path) -> None:
    port = free_port()
    log = open(tmp_path / "procs.log", "wb")
    router = subprocess.Popen([sys.executable, "-m", "ffcomp", "router", "--listen", f"tcp/127.0.0.1:{port}"],
                              stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    servers: list[subprocess.Popen] = []
    try:
        wait_listening(port, router)
        with CompensationClient(client_mode_config(f"tcp/127.0.0.1:{port}"), timeout=1.0) as client:
            for sid in ("left", "right"):  # one after the other, as `ffcomp serve --shards` starts them
                servers.append(_serve(port, sid, tmp_path, log))
                _wait(lambda: f"ffcomp/server/{sid}" in _tokens(client.session, "ffcomp/server/*"),
                      (tmp_path / "procs.log").read_text()[-2000:], 60.0)
            # the one that joined claims new robots once the other has surely seen it (SETTLE_S)
            _wait(lambda: all((server_stats_of(client, sid) or {}).get("ownership", {}).get("settled")
                              for sid in ("left", "right")), "not settled")
            # half the robots one query each, half in one batch: the client knows no layout
            single, batched = ROBOTS[:5], ROBOTS[5:]
            for k in range(120):
                t = k * 0.01
                v = [0.5 * math.sin(t), 0.2, 1.0]
                for rid in single:
                    r = client.robot(rid).predict(v, t=t)
                    assert not r.fallback, (rid, r.reason, r.detail)
                    client.robot(rid).observe([x + 0.1 for x in r.v_cmd.tolist()], t=t)
                results = client.predict_batch({rid: v for rid in batched}, t=t)
                assert not any(r.fallback for r in results.values()), {k: r.reason for k, r in results.items()}
                client.observe_batch({rid: [x + 0.1 for x in r.v_cmd.tolist()] for rid, r in results.items()}, t=t)
            # one owner per robot, the one the hash names; both servers own some
            owners = _owners(client.session)
            assert owners == {rid: [owner_of(rid, ("left", "right"))] for rid in ROBOTS}
            assert {s for (s,) in owners.values()} == {"left", "right"}
            # admin reaches the owner, which learned the robot (observes went to it alone)
            for rid in ROBOTS:
                info = client.admin(rid, "info")
                assert info["samples"] > 50, (rid, info["samples"])
            # every server lists what it owns; the CLI merges the listings with the owner of each robot
            listed = {r["robot"]: listing["server"] for listing in client.fleet() for r in listing["robots"]}
            assert listed == {rid: s for rid, (s,) in owners.items()}
            per_server = [r for r in client.session.get("ffcomp/fleet/*", timeout=2.0) if r.ok is not None]
            assert sorted(str(r.ok.key_expr) for r in per_server) == ["ffcomp/fleet/left", "ffcomp/fleet/right"]
            for sid in ("left", "right"):
                own = server_stats_of(client, sid)["ownership"]
                assert own["servers"] == ["left", "right"] and own["conflicts"] == 0
                assert own["owned"] == sum(1 for s in listed.values() if s == sid)
        out = subprocess.run([sys.executable, "-m", "ffcomp", "fleet", "--mode", "client", "--connect",
                              f"tcp/127.0.0.1:{port}"], capture_output=True, text=True, timeout=60, cwd=str(REPO))
        assert out.returncode == 0, out.stderr
        rows = {line.split()[0]: line.split()[1] for line in out.stdout.splitlines()[3:]}
        assert out.stdout.splitlines()[0] == "10 robots on 2 servers (left, right)"
        assert rows == {rid: s for rid, (s,) in owners.items()}
    finally:
        for s in servers:
            assert stop_process(s) == 0, (tmp_path / "procs.log").read_text()[-2000:]
        stop_process(router)
        log.close()


def test_one_robot_claimed_by_two_servers_is_reported_by_both_and_kept_by_one(tmp_path: Path) -> None:
    """Two servers behind two routers that are not linked (a partition) each take the same robot;
    once the routers are linked, each server sees the other's owner token: both count and log the
    conflict, the one with the lower score for the robot gives it up, and one owner is left."""
    robot = "twin"
    log = open(tmp_path / "procs.log", "wb")
    ports = [free_port(), free_port()]
    routers = [subprocess.Popen([sys.executable, "-m", "ffcomp", "router", "--listen", f"tcp/127.0.0.1:{p}"],
                                stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL) for p in ports]
    servers: list[subprocess.Popen] = []
    bridge = client = None
    try:
        for port, sid in zip(ports, ("part-a", "part-b")):
            wait_listening(port, routers[len(servers)])
            servers.append(_serve(port, sid, tmp_path, log))
            with CompensationClient(client_mode_config(f"tcp/127.0.0.1:{port}"), timeout=1.0) as c:
                assert c.wait_for_server(60.0), (tmp_path / "procs.log").read_text()[-2000:]
                _wait(lambda: not c.robot(robot).predict([0.3, 0.1, 0.5]).fallback, "not served")  # alone: its own
        conf = zenoh.Config.from_json5(json.dumps({
            "mode": "router", "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            "listen": {"endpoints": []}, "connect": {"endpoints": [f"tcp/127.0.0.1:{p}" for p in ports]}}))
        bridge = zenoh.open(conf)  # the partition heals
        client = CompensationClient(bridge, timeout=1.0)

        def own(sid: str) -> dict:
            return (server_stats_of(client, sid) or {}).get("ownership") or {}

        _wait(lambda: own("part-a").get("conflicts", 0) >= 1 and own("part-b").get("conflicts", 0) >= 1,
              f"conflict not seen by both: {own('part-a')} {own('part-b')}")
        keeper = max(("part-a", "part-b"), key=lambda s: score(s, robot))
        _wait(lambda: _owners(bridge).get(robot) == [keeper], f"owners {_owners(bridge)}")
        assert own("part-a")["conflicted_robots"] == {robot: "part-b"}
        assert own("part-b")["conflicted_robots"] == {robot: "part-a"}
        time.sleep(0.5)
        assert _owners(bridge).get(robot) == [keeper]  # settled: the other does not take it back
        assert not client.robot(robot).predict([0.3, 0.1, 0.5]).fallback
    finally:
        if client is not None:
            client.close()
        if bridge is not None:
            bridge.close()
        for s in servers:
            stop_process(s)
        for r in routers:
            stop_process(r)
        log.close()
    text = (tmp_path / "procs.log").read_text()
    for sid, other in (("part-a", "part-b"), ("part-b", "part-a")):
        assert f"robot {robot} is claimed by server {other} too" in text, text[-3000:]


def test_a_killed_server_s_robots_are_taken_over_with_their_models() -> None:
    """2 servers + router + 20 robots at 100 Hz, one server SIGKILLed, then started again (the
    figures against the targets come from `ffcomp bench failover`; here what must hold)."""
    res = run_failover(robots=20, hz=100.0, before=2.0, after=2.5, back=2.5, progress=False)
    f = res["failover"]
    assert f["robots_taken_over"] >= 1
    for rid, p in f["per_robot"].items():
        assert p["served_again_s"] is not None, (rid, p)  # served again by the survivor
        assert p["n_after"] > 0 and p["lost_samples"] < p["n_before"], (rid, p)  # with its model, not from 0
    assert f["owners_after"][f["survivor"]] == sorted(f"fo{i:02d}" for i in range(20))
    assert f["survivor_ownership"]["takeovers"] >= f["robots_taken_over"]
    assert res["double_owned_s"] == {}  # never two owners at once, by the owner tokens
    r = res["return"]
    assert r["owners_as_hashed"] == 20  # the returned server owns its share again
    assert all(o["conflicts"] == 0 for o in r["ownership"].values())
    # the client counted every fallback (and raised none: the run would have stopped)
    assert sum(res["client"]["fallback_reasons"].values()) == res["client"]["total"]["fallbacks"] > 0


def test_serve_shards_runs_n_servers_behind_one_endpoint_and_restarts_a_dead_one(tmp_path: Path) -> None:
    """`ffcomp serve --shards 2`: clients use the one endpoint as with a single server; the robots
    spread over `<id>-0` and `<id>-1`; a shard killed is started again and gets its robots back."""
    import os
    import signal

    port = free_port()
    log = open(tmp_path / "shards.log", "wb")
    parent = subprocess.Popen([sys.executable, "-m", "ffcomp", "serve", "--shards", "2", "--server-id", "pack",
                               "--listen", f"tcp/127.0.0.1:{port}", "--fleet", str(FLEET), "--no-record",
                               "--data", str(tmp_path / "data")],
                              stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=str(REPO))
    try:
        wait_listening(port, parent)
        with CompensationClient(client_mode_config(f"tcp/127.0.0.1:{port}"), timeout=1.0) as client:
            _wait(lambda: sorted(_tokens(client.session, "ffcomp/server/*")) == ["ffcomp/server/pack-0",
                                                                                  "ffcomp/server/pack-1"],
                  (tmp_path / "shards.log").read_text()[-2000:], 120.0)
            _wait(lambda: all((server_stats_of(client, s) or {}).get("ownership", {}).get("settled")
                              for s in ("pack-0", "pack-1")), "not settled")

            def all_served() -> bool:
                results = client.predict_batch({rid: [0.2, 0.1, 0.4] for rid in ROBOTS})
                return not any(r.fallback for r in results.values())

            _wait(all_served, "not every robot served")
            want = {rid: [owner_of(rid, ("pack-0", "pack-1"))] for rid in ROBOTS}
            assert _owners(client.session) == want
            pids = {int(c) for c in Path(f"/proc/{parent.pid}/task/{parent.pid}/children").read_text().split()}
            assert len(pids) == 2
            victim = next(p for p in pids if "pack-0" in Path(f"/proc/{p}/cmdline").read_text())
            os.kill(victim, signal.SIGKILL)  # the parent starts it again; meanwhile pack-1 serves all
            _wait(lambda: all(o == ["pack-1"] for o in _owners(client.session).values()), "no takeover")
            _wait(lambda: _owners(client.session) == want, f"not handed back: {_owners(client.session)}", 120.0)
            _wait(all_served, "not every robot served after the return")
        assert sorted(p.name for p in (tmp_path / "data").iterdir()) == ["shard-0", "shard-1"]
    finally:
        assert stop_process(parent, timeout=30.0) == 0, (tmp_path / "shards.log").read_text()[-3000:]
        log.close()
    assert "pack-0 exited with -9: starting it again" in (tmp_path / "shards.log").read_text()
