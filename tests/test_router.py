"""Through a router, the usual deployment: `ffcomp router` (the wheel in router mode) on a free
loopback port, `ffcomp serve --mode client` and the client library as Zenoh clients of it."""
from __future__ import annotations

import math
import subprocess
import sys
import tempfile
from pathlib import Path

import zenoh

from conftest import free_port, stop_process, wait_listening
from ffcomp.clients import CompensationClient
from ffcomp.service.process import ServerProcess

FLEET = Path(__file__).parent / "data" / "fleets" / "test_fleet.toml"  # class "ssl": LWPR, min_samples 20


def _client_mode(router_port: int) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{router_port}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def test_server_and_client_learn_through_a_router(tmp_path) -> None:
    port = free_port()
    log = open(tmp_path / "procs.log", "wb")
    router = subprocess.Popen([sys.executable, "-m", "ffcomp", "router", "--listen", f"tcp/127.0.0.1:{port}"],
                              stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    server = None
    try:
        wait_listening(port, router)
        server = ServerProcess(["--mode", "client", "--connect", f"tcp/127.0.0.1:{port}", "--fleet", str(FLEET),
                                "--data", tempfile.mkdtemp(dir=tmp_path), "--server-id", "routed"],
                               listen=False, log_path=tmp_path / "server.log").start()
        server.wait_ready(30.0, config=_client_mode(port))
        with CompensationClient(_client_mode(port), timeout=1.0) as client:
            assert client.wait_for_server(30.0), (tmp_path / "procs.log").read_text()[-2000:]
            # the client's only link is the router
            assert len(client.session.info.routers_zid()) == 1
            bot = client.robot("via-router")
            d = [0.1, -0.05, 0.3]
            pending: dict[int, tuple[float, list[float]]] = {}
            last = None
            for k in range(400):
                t = k * 0.01
                v = [0.8 * math.sin(t), 0.5 * math.cos(t), 1.0 + 0.5 * math.sin(2 * t)]
                r = bot.predict(v, t=t)
                assert not r.fallback, r.reason
                pending[k] = (t, [c + e for c, e in zip(r.v_cmd.tolist(), d)])
                if k >= 10:  # the measurement stamped τ = 0.1 s after its command
                    t_cmd, v_meas = pending.pop(k - 10)
                    bot.observe(v_meas, t=t_cmd + 0.1)
                last = r
            info = bot.info()
            assert info["samples"] > 300 and info["counters"]["paired"] > 300
            assert last.compensating and abs(last.delta_v[2] + d[2]) < 0.1  # it learned the offset
            fleet = client.fleet()
            assert any(entry["robot"] == "via-router" for listing in fleet for entry in listing["robots"])
    finally:
        if server is not None:
            assert server.stop() == 0, server.log_tail()
        assert stop_process(router) == 0
        log.close()
