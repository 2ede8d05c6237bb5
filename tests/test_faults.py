"""Faults around a real server: the client's loop goes on through a server restart and a link
that drops (a router stopped and started again), and the server shrugs off clients that vanish
mid-query. (A SIGKILLed server: tests/test_client_server.py; a full disk: tests/test_crash_e2e.py.)"""
from __future__ import annotations

import subprocess
import sys
import time

import zenoh

from conftest import client_zenoh_config, free_port, start_server, stop_process, wait_listening
from ffcomp.clients import CompensationClient
from ffcomp.service.process import ServerProcess


def _loop(bot, seconds: float, t0: float) -> tuple[int, int, float]:
    """Predict at ~200 Hz for ``seconds``: (answered, fallbacks, slowest call in s). Never raises."""
    answered = fallbacks = 0
    slowest, end, t = 0.0, time.monotonic() + seconds, t0
    while time.monotonic() < end:
        t += 0.005
        start = time.perf_counter()
        r = bot.predict([0.3, 0.1, 0.2], t=t)
        slowest = max(slowest, time.perf_counter() - start)
        if r.fallback:
            fallbacks += 1
        else:
            answered += 1
        time.sleep(0.005)
    return answered, fallbacks, slowest


def _until_answered(bot, timeout: float) -> float:
    """Seconds until predicts are answered again (bounded)."""
    start = time.monotonic()
    while bot.predict([0.3, 0.1, 0.2]).fallback:
        assert time.monotonic() - start < timeout, "the client never got answers again"
        time.sleep(0.02)
    return time.monotonic() - start


def test_the_client_loop_goes_on_through_a_server_restart(tmp_path) -> None:
    port = free_port()
    srv = start_server(port, "--data", str(tmp_path / "data"))
    with CompensationClient(client_zenoh_config(port), timeout=0.05) as client:
        assert client.wait_for_server(20.0)
        bot = client.robot("fault-restart")
        answered, fallbacks, _ = _loop(bot, 0.5, 0.0)
        assert answered > 20 and fallbacks == 0
        srv.stop()
        answered, fallbacks, slowest = _loop(bot, 1.0, 10.0)  # nobody there: v_des back, at once
        assert answered == 0 and fallbacks > 20 and slowest < 0.5
        srv = start_server(port, "--data", str(tmp_path / "data"))  # the same port, the same data
        try:
            assert _until_answered(bot, 30.0) < 30.0
            answered, fallbacks, _ = _loop(bot, 0.5, 20.0)
            assert answered > 20
            assert client.stats()["total"]["fallbacks"] >= 20  # counted, never raised
        finally:
            assert srv.stop() == 0


def _client_mode(port: int) -> zenoh.Config:
    c = zenoh.Config()
    for key, value in (("mode", '"client"'), ("connect/endpoints", f'["tcp/127.0.0.1:{port}"]'),
                       ("scouting/multicast/enabled", "false"), ("scouting/gossip/enabled", "false")):
        c.insert_json5(key, value)
    return c


def test_the_client_loop_goes_on_when_the_link_drops_and_comes_back(tmp_path) -> None:
    """Server and client reach each other only through a router; the router goes away and returns."""
    port = free_port()
    router_cmd = [sys.executable, "-m", "ffcomp", "router", "--listen", f"tcp/127.0.0.1:{port}"]
    log = open(tmp_path / "router.log", "wb")
    router = subprocess.Popen(router_cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    wait_listening(port, router)
    server = ServerProcess(["--mode", "client", "--connect", f"tcp/127.0.0.1:{port}", "--no-record",
                            "--server-id", "behind-router"], listen=False, log_path=tmp_path / "server.log").start()
    try:
        server.wait_ready(30.0, config=_client_mode(port))
        with CompensationClient(_client_mode(port), timeout=0.05) as client:
            assert client.wait_for_server(30.0)
            bot = client.robot("fault-link")
            assert _loop(bot, 0.5, 0.0)[0] > 20
            stop_process(router)
            answered, fallbacks, slowest = _loop(bot, 1.0, 10.0)
            assert fallbacks > 20 and slowest < 0.5  # the loop keeps its pace on v_des
            router = subprocess.Popen(router_cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
            assert _until_answered(bot, 60.0) < 60.0  # both sides reconnect by themselves
            assert _loop(bot, 0.5, 20.0)[0] > 20
    finally:
        assert server.stop() == 0, server.log_tail()
        stop_process(router)
        log.close()


_VANISHING = """
import sys, time, zenoh
from ffcomp.schemas import codec
conf = zenoh.Config()
conf.insert_json5("connect/endpoints", '["tcp/127.0.0.1:{port}"]')
conf.insert_json5("scouting/multicast/enabled", "false")
conf.insert_json5("scouting/gossip/enabled", "false")
s = zenoh.open(conf)
time.sleep(1.0)
handlers = []
for i in range(300):  # queries in flight, their answers never read
    payload = codec.encode_predict_request(float(i), i, [0.1, 0.2, 0.3])
    handlers.append(s.get(f"ffcomp/robot/ghost{{i % 30}}/predict", payload=payload))
print("sent", flush=True)
time.sleep(30)
"""


def test_the_server_survives_clients_that_vanish_mid_query(tmp_path) -> None:
    port = free_port()
    srv = start_server(port, "--no-record")
    try:
        with CompensationClient(client_zenoh_config(port), timeout=0.5) as client:
            assert client.wait_for_server(20.0)
            probe = client.robot("fault-probe")
            for round_ in range(3):
                ghost = subprocess.Popen([sys.executable, "-c", _VANISHING.format(port=port)],
                                         stdout=subprocess.PIPE, stdin=subprocess.DEVNULL)
                assert ghost.stdout.readline().strip() == b"sent"
                ghost.kill()  # gone, with its queries open
                ghost.wait(10)
                answered, fallbacks, _ = _loop(probe, 0.5, 100.0 * round_)
                assert answered > 20 and fallbacks == 0
            assert srv.alive()
            assert any(e["robot"] == "fault-probe" for listing in client.fleet() for e in listing["robots"])
    finally:
        assert srv.stop() == 0, srv.log()[-3000:]
