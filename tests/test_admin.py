"""`ffcomp info|fleet|reset|freeze|unfreeze|snapshot` against a live server, as subprocesses."""
from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest

from ffcomp.clients import CompensationClient
from ffcomp.clients.admin import format_fleet, format_info, format_table, info_main
from conftest import REPO, client_zenoh_config, free_port



def ffcomp(port: int, *args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "ffcomp", *args, "--connect", f"tcp/127.0.0.1:{port}", "--timeout", "5"]
    return subprocess.run(cmd, capture_output=True, text=True, cwd=str(REPO), timeout=timeout)


@pytest.fixture(scope="module")
def robots(server):
    """Two robots that have talked to the server: adm-1 (learned a little), adm-2 (one predict)."""
    with CompensationClient(client_zenoh_config(server.port), timeout=1.0) as c:
        assert c.wait_for_server(10.0)
        a, b = c.robot("adm-1"), c.robot("adm-2")
        deadline = time.monotonic() + 5.0
        while not (a._querier.matching_status.matching and b._querier.matching_status.matching):
            assert time.monotonic() < deadline
            time.sleep(0.01)
        sent = []
        for k in range(60):
            t = 50.0 + 0.01 * k
            r = a.predict([0.5, 0.1 * np.sin(k / 5), 1.0], t=t)
            sent.append((t, r.v_cmd))
            if len(sent) > 10:
                tc, v_cmd = sent.pop(0)
                a.observe(v_cmd + 0.1, t=tc + 0.1)
        assert not b.predict([0.2, 0.0, 0.0]).fallback
        deadline = time.monotonic() + 10.0
        while a.info()["samples"] < 50:
            assert time.monotonic() < deadline
            time.sleep(0.05)
    return ["adm-1", "adm-2"]


def test_fleet_lists_robots_as_table_and_json(server, robots) -> None:
    out = ffcomp(server.port, "fleet")
    assert out.returncode == 0, out.stderr
    assert "ROBOT" in out.stdout and "adm-1" in out.stdout and "adm-2" in out.stdout
    js = ffcomp(server.port, "fleet", "--json")
    assert js.returncode == 0, js.stderr
    listing = json.loads(js.stdout)
    by_id = {r["robot"]: r for r in listing["robots"]}
    assert by_id["adm-1"]["learner"] == "rls" and by_id["adm-1"]["samples"] >= 50


def test_info_table_json_and_config(server, robots) -> None:
    out = ffcomp(server.port, "info", "adm-1")
    assert out.returncode == 0, out.stderr
    assert "adm-1" in out.stdout and "counters.predicts" in out.stdout and "error_rms" in out.stdout
    info = json.loads(ffcomp(server.port, "info", "adm-1", "--json").stdout)
    assert info["robot"] == "adm-1" and info["counters"]["predicts"] == 60 and info["samples"] >= 50
    cfg = json.loads(ffcomp(server.port, "info", "adm-1", "--config-only", "--json").stdout)
    assert cfg["class"] == "fast" and cfg["config"]["learner"] == "rls"


def test_freeze_unfreeze_reset(server, robots) -> None:
    out = ffcomp(server.port, "freeze", "adm-2")
    assert out.returncode == 0 and "adm-2" in out.stdout and "ok" in out.stdout, out.stderr
    with CompensationClient(client_zenoh_config(server.port)) as c:
        assert c.wait_for_server(10.0)
        deadline = time.monotonic() + 5.0
        while not c.admin("adm-2", "info")["frozen"]:  # applied by the server's worker: bounded poll
            assert time.monotonic() < deadline
            time.sleep(0.02)
        assert ffcomp(server.port, "unfreeze", "adm-2", "--json").returncode == 0
        while c.admin("adm-2", "info")["frozen"]:
            assert time.monotonic() < deadline
            time.sleep(0.02)
        ack = json.loads(ffcomp(server.port, "reset", "adm-2", "--json").stdout)
        assert ack == {"v": 1, "robot": "adm-2", "op": "reset", "ok": True}


def test_snapshot_of_every_robot(server, robots) -> None:
    out = ffcomp(server.port, "snapshot", "--json")  # no ROBOT: every robot the server holds
    assert out.returncode == 0, out.stderr
    acks = [json.loads(line) for line in out.stdout.splitlines()]
    assert {a["robot"] for a in acks} >= set(robots) and all(a["op"] == "snapshot" and a["ok"] for a in acks)


def test_unknown_robot_and_bad_arguments(server, robots) -> None:
    out = ffcomp(server.port, "info", "never-seen-robot")
    assert out.returncode == 1 and "unknown_robot" in out.stderr and "never-seen-robot" in out.stderr
    out = ffcomp(server.port, "info", "bad/id")
    assert out.returncode == 2 and "robot id" in out.stderr
    out = ffcomp(server.port, "freeze")
    assert out.returncode == 2 and "--all" in out.stderr


def test_no_server_is_a_clear_error_with_exit_code_1() -> None:
    port = free_port()  # nobody listens
    t0 = time.monotonic()
    out = subprocess.run([sys.executable, "-m", "ffcomp", "fleet", "--connect", f"tcp/127.0.0.1:{port}",
                          "--timeout", "0.5"], capture_output=True, text=True, cwd=str(REPO), timeout=60)
    assert out.returncode == 1
    assert "no ffcomp server" in out.stderr and out.stdout == ""
    assert time.monotonic() - t0 < 30


def test_in_process_entry_point_and_formatters(server, robots, capsys) -> None:
    assert info_main(["adm-1", "--connect", f"tcp/127.0.0.1:{server.port}", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    text = format_info(info)
    assert text.splitlines()[0].split() == ["robot", "adm-1"]
    listing = {"v": 1, "server": "s1", "robots": [
        {"robot": "x", "class": "ssl", "learner": "lwpr", "samples": 3, "model_size": 2, "frozen": False,
         "error_rms": [0.1, 0.25]}]}
    lines = format_fleet([listing]).splitlines()
    assert lines[0] == "1 robot on 1 server (s1)" and lines[1].split()[:2] == ["ROBOT", "OWNER"]
    assert lines[3].split() == ["x", "s1", "ssl", "lwpr", "3", "2", "no", "0.1", "0.25"]
    # two servers' listings merge by robot id; one robot listed by both is a split, shown on both rows
    other = {"v": 1, "server": "s2", "servers": ["s1", "s2"], "conflicts": ["x"], "robots": [
        dict(listing["robots"][0], robot="a"), dict(listing["robots"][0], samples=1)]}
    lines = format_fleet([listing, other]).splitlines()
    assert lines[0] == "2 robots on 2 servers (s1, s2)"
    assert lines[1] == "SPLIT: listed by two servers at once: x"
    assert lines[2] == "claimed by two servers earlier (settled): x"
    assert [ln.split()[:3] for ln in lines[5:]] == [["a", "s2", "ssl"], ["x", "s1", "(SPLIT)"], ["x", "s2", "(SPLIT)"]]
    assert format_table(["A", "B"], [[1, True]]).splitlines() == ["A  B", "-  ---", "1  yes"]
