"""The client against a real `ffcomp serve` in its own process (free port, hermetic).

Zero compensation before learning, learning through the client against a constant disturbance
measured 100 ms after the command, and clean fallback when the server is SIGKILLed mid-loop.
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest

from ffcomp.clients import CompensationClient, Fallback
from conftest import client_zenoh_config, start_server

FLEET = Path(__file__).parent / "data" / "fleets" / "test_fleet.toml"  # class "ssl": LWPR, min_samples 20



@pytest.fixture
def client(server):
    # a generous timeout: these tests are about behaviour, not latency, on a shared machine
    with CompensationClient(client_zenoh_config(server.port), timeout=1.0) as c:
        assert c.wait_for_server(10.0)
        yield c


def _routed(bot, timeout: float = 5.0) -> None:
    """Bounded wait until the robot's querier has a route to the server's queryable."""
    deadline = time.monotonic() + timeout
    while not bot._querier.matching_status.matching:
        assert time.monotonic() < deadline, "no route to the server's predict queryable"
        time.sleep(0.01)


def test_predict_before_learning_returns_exactly_v_des(client) -> None:
    bot = client.robot("cli-zero")
    _routed(bot)
    for v in ([0.123456789, -1.5, 3.25], [1e-9, 0.0, -2.0]):
        r = bot.predict(v)
        assert not r.fallback and r.reason is None
        assert r.v_cmd.tolist() == v  # bit for bit: no compensation before min_samples
        assert r.delta_v.tolist() == [0.0, 0.0, 0.0] and r.compensating is False
        assert r.model["samples"] == 0
    # the server counts a predict after its reply has left (service/server.py, _remember): bounded wait
    deadline = time.monotonic() + 5.0
    while (info := bot.info())["counters"]["predicts"] < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert info["counters"]["predicts"] == 2 and info["samples"] == 0


def _v_des(k: int) -> list[float]:
    w = 2 * math.pi / 2.0  # period 2 s at 100 Hz
    t = k * 0.01
    return [0.8 * math.sin(w * t) + 0.1, 0.5 * math.cos(w * t), 1.5 * math.sin(2 * w * t) + 0.5]


def test_learning_through_the_client_converges_with_a_100ms_delay(client) -> None:
    """Command at t, measurement stamped t + 0.1 s (simulated 100 Hz sender clock, run fast):
    v_meas = v_cmd + d. The client derives a_des itself."""
    bot = client.robot("cli-learn")
    _routed(bot)
    d = np.array([0.15, -0.1, 0.4])
    delay = 10  # steps of 10 ms
    sent: list[tuple[float, np.ndarray, np.ndarray]] = []
    errors = []
    t0 = 1000.0
    for k in range(1500):
        t = t0 + 0.01 * k
        v = _v_des(k)
        r = bot.predict(v, t=t)
        sent.append((t, np.array(v), r.v_cmd))
        if len(sent) > delay:
            tc, v_des, v_cmd = sent.pop(0)
            v_meas = v_cmd + d
            assert bot.observe(v_meas, t=tc + 0.1)
            errors.append(float(np.linalg.norm(v_meas - v_des)))
    st = client.stats()["robots"]["cli-learn"]
    assert st["fallbacks"] == 0, st
    first, last = float(np.mean(errors[:15])), float(np.mean(errors[-200:]))
    assert first == pytest.approx(np.linalg.norm(d), rel=1e-9)  # nothing compensated before min_samples
    assert last < 0.25 * first, (first, last)
    deadline = time.monotonic() + 15.0
    while (info := bot.info())["samples"] < len(errors):  # learning is asynchronous: bounded poll
        assert time.monotonic() < deadline, info
        time.sleep(0.05)
    assert info["counters"]["unpaired"] == 0 and info["counters"]["dropped"] == 0
    # the learned compensation cancels the disturbance: v_cmd ≈ v_des − d (on the trajectory it learned,
    # a_des derived from the previous call as in the loop)
    bot.predict(_v_des(40), t=t0 + 100.0)
    r = bot.predict(_v_des(41), t=t0 + 100.01)
    assert r.compensating
    np.testing.assert_allclose(r.delta_v, -d, atol=0.1)


def _paced_loop(bot, hz: float, seconds: float, on_tick=None) -> tuple[list, list[float]]:
    period = 1.0 / hz
    results, durations = [], []
    start = time.perf_counter()
    next_tick = start
    k = 0
    while time.perf_counter() - start < seconds:
        if on_tick is not None:
            on_tick(time.perf_counter() - start)
        t_call = time.perf_counter()
        v = _v_des(k)
        r = bot.predict(v)  # must never raise, whatever the server does
        bot.observe(r.v_cmd)
        durations.append(time.perf_counter() - t_call)
        if r.fallback:  # v_des, or v_des + the last reply's Δv for up to `hold` seconds after it
            last = next((x for _, x in reversed(results) if not x.fallback), None)
            if r.delta_v.any():
                assert last is not None and r.t - last.t <= 0.1 and np.array_equal(r.delta_v, last.delta_v)
            np.testing.assert_allclose(r.v_cmd, np.array(v) + r.delta_v, rtol=0, atol=1e-12)
        results.append((t_call - start, r))
        k += 1
        next_tick += period
        delay = next_tick - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
    return results, durations


def test_fallback_when_the_server_is_sigkilled_mid_loop() -> None:
    srv = start_server(None, "--fleet", str(FLEET))
    try:
        with CompensationClient(client_zenoh_config(srv.port)) as client:  # the default timeout (5 ms)
            assert client.wait_for_server(10.0)
            bot = client.robot("cli-kill")
            _routed(bot)
            killed_at: list[float] = []

            def kill_once(elapsed: float) -> None:
                if elapsed > 0.4 and not killed_at:
                    srv.kill()
                    killed_at.append(elapsed)

            hz, seconds = 200.0, 1.2
            results, durations = _paced_loop(bot, hz, seconds, kill_once)
            assert killed_at
            before = [r for t, r in results if t < killed_at[0]]
            after = [r for t, r in results if t > killed_at[0] + 0.05]  # TCP close reaches the client
            assert sum(not r.fallback for r in before) > 0.5 * len(before)  # it worked before the kill
            assert after and all(r.fallback for r in after)
            assert {r.reason for r in after} <= {Fallback.NO_SERVER, Fallback.TIMEOUT, Fallback.BACKOFF}
            assert after[-1].reason == Fallback.NO_SERVER  # the dead server's queryable is gone
            # the last Δv is held for `hold` (0.1 s) after the last reply, then v_des goes out alone
            last_reply = max(r.t for r in before if not r.fallback)
            assert all(r.delta_v.tolist() == [0.0] * 3 for r in after if r.t > last_reply + 0.1)
            # the loop kept its rate: bounded calls, (nearly) every tick done
            assert len(results) >= 0.8 * hz * seconds, len(results)
            assert max(durations) < 0.1, max(durations)
            st = client.stats()["robots"]["cli-kill"]
            assert st["predicts"] == len(results)
            assert st["fallbacks"] == sum(r.fallback for _, r in results) >= len(after)
            deadline = time.monotonic() + 5.0
            while client.server_available():  # the liveliness token went with the process
                assert time.monotonic() < deadline
                time.sleep(0.01)
    finally:
        srv.stop()
