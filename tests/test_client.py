"""The client against small in-test Zenoh peers that speak the wire contract (no ffcomp server).

A "fake" session listens on a free port and declares the predict queryable with a chosen
behaviour (echo, error reply, too slow, wrong seq, garbage); the client connects to it. This pins
the client's own rules: fallback reasons and counters, never raising in the loop, a_des
derivation, the clock shared by predict and observe, config errors raising.
"""
from __future__ import annotations

import math
import threading
import time
from typing import Any, Callable

import numpy as np
import pytest
import zenoh

from ffcomp.clients import ClientConfigError, CompensationClient, Fallback
from conftest import client_zenoh_config, free_port
from ffcomp.schemas import codec, keys

PREFIX = "ffcomp"


def _listen_config(port: int) -> Any:
    conf = client_zenoh_config(port)
    conf.insert_json5("connect/endpoints", "[]")
    conf.insert_json5("listen/endpoints", f'["tcp/127.0.0.1:{port}"]')
    return conf


class FakeServer:
    """A peer with a predict queryable whose reply is computed by ``behaviour(request, query)``."""

    def __init__(self, behaviour: Callable[[dict, Any], None], port: int | None = None) -> None:
        self.port = port or free_port()
        self.behaviour = behaviour
        self.requests: list[dict] = []
        self.observes: list[dict] = []
        self.session = zenoh.open(_listen_config(self.port))
        self.queryable = self.session.declare_queryable(keys.predict_wildcard(PREFIX), self._on_query)
        self.subscriber = self.session.declare_subscriber(keys.observe_wildcard(PREFIX), self._on_observe)
        self.token = self.session.liveliness().declare_token(keys.server_token_key("fake", PREFIX))

    def _on_query(self, query: Any) -> None:
        req = codec.decode_predict_request(query.payload.to_bytes())
        self.requests.append(req)
        self.behaviour(req, query)

    def _on_observe(self, sample: Any) -> None:
        self.observes.append(codec.decode_observe(sample.payload.to_bytes()))

    def close(self) -> None:
        self.session.close()


def echo(req: dict, query: Any, delta: float = 0.25) -> None:
    v = req["v_des"]
    dv = [delta] * len(v)
    msg = codec.predict_reply(req["seq"], req["t"], dv, [a + b for a, b in zip(v, dv)], True, 7, 3, False)
    query.reply(query.key_expr, codec.encode(msg), encoding=keys.ENC_MSGPACK)


def wait_until(cond: Callable[[], bool], timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


@pytest.fixture
def fake_factory():
    made: list[tuple[FakeServer, CompensationClient]] = []

    def factory(behaviour: Callable[[dict, Any], None], **client_kw: Any) -> tuple[FakeServer, CompensationClient]:
        fake = FakeServer(behaviour)
        client = CompensationClient(client_zenoh_config(fake.port), PREFIX, **client_kw)
        made.append((fake, client))
        assert client.wait_for_server(10.0), "the fake's liveliness token never arrived"
        bot = client.robot("r1")
        # the querier's route to the queryable can lag the liveliness token by a moment
        assert wait_until(lambda: bot._querier.matching_status.matching), "no route to the fake queryable"
        return fake, client

    yield factory
    for fake, client in made:
        client.close()
        fake.close()


def test_reply_is_used_and_seq_counts_up(fake_factory):
    fake, client = fake_factory(echo, timeout=0.5)
    bot = client.robot("r1")
    r0 = bot.predict([0.5, 0.0, -1.0], t=10.0)
    r1 = bot.predict(np.array([0.5, 0.1, -1.0]), t=10.01)
    assert not r0.fallback and r0.reason is None and r0.compensating
    np.testing.assert_array_equal(r0.v_cmd, [0.75, 0.25, -0.75])
    np.testing.assert_array_equal(r0.delta_v, [0.25, 0.25, 0.25])
    assert (r0.seq, r1.seq) == (0, 1) and r0.t == 10.0
    assert r0.model == {"samples": 7, "model_size": 3, "frozen": False}
    assert r0.rtt is not None and 0 < r0.rtt < 0.5
    st = client.stats()
    assert st["total"]["predicts"] == 2 and st["total"]["replies"] == 2 and st["total"]["fallbacks"] == 0
    assert client.robot("r1") is bot  # cached


def test_a_des_derived_from_successive_v_des(fake_factory):
    fake, client = fake_factory(echo, timeout=0.5, acc_max_gap=0.5)
    bot = client.robot("r1")
    bot.predict([1.0, 0.0, 0.0], t=1.0)  # first call: zeros
    bot.predict([1.5, -0.2, 0.0], t=1.1)  # (Δv)/0.1
    bot.predict([1.5, -0.2, 0.0], t=1.1)  # stamp did not advance: zeros
    bot.predict([9.0, 9.0, 9.0], t=2.0)  # 0.9 s gap > acc_max_gap: zeros
    bot.predict([9.0, 9.0, 9.0], t=2.01, a_des=[1.0, 2.0, 3.0])  # given: passed through
    assert wait_until(lambda: len(fake.requests) == 5)
    a = [req["a_des"] for req in fake.requests]
    assert a[0] == [0.0, 0.0, 0.0]
    np.testing.assert_allclose(a[1], [5.0, -2.0, 0.0])
    assert a[2] == [0.0, 0.0, 0.0] and a[3] == [0.0, 0.0, 0.0]
    assert a[4] == [1.0, 2.0, 3.0]


def test_clock_stamps_predict_and_observe_alike(fake_factory):
    ticks = iter([100.0, 100.5, 101.0])
    fake, client = fake_factory(echo, timeout=0.5, clock=lambda: next(ticks))
    bot = client.robot("r1")
    r = bot.predict([0.1, 0.2, 0.3])
    assert r.t == 100.0
    assert bot.observe([0.1, 0.2, 0.3]) and bot.observe([0.0, 0.0, 0.0], seq=0)
    assert wait_until(lambda: len(fake.observes) == 2)
    assert fake.requests[0]["t"] == 100.0
    assert [o["t"] for o in fake.observes] == [100.5, 101.0]
    assert fake.observes[0]["v_meas"] == [0.1, 0.2, 0.3] and "seq" not in fake.observes[0]
    assert fake.observes[1]["seq"] == 0


def test_error_reply_falls_back_with_its_code(fake_factory):
    def refuse(req: dict, query: Any) -> None:
        query.reply_err(codec.encode_error("bad_field", "field v_des must have 3 values", req["seq"]),
                        encoding=keys.ENC_MSGPACK)

    fake, client = fake_factory(refuse, timeout=0.5)
    bot = client.robot("r1")
    r = bot.predict([0.4, 0.5])
    assert r.fallback and r.reason == Fallback.SERVER_ERROR and r.error_code == "bad_field"
    assert "v_des" in r.detail
    np.testing.assert_array_equal(r.v_cmd, [0.4, 0.5])
    np.testing.assert_array_equal(r.delta_v, [0.0, 0.0])
    s = client.stats()["robots"]["r1"]
    assert s["fallbacks"] == 1 and s["reasons"] == {"server_error": 1} and s["error_codes"] == {"bad_field": 1}


@pytest.mark.parametrize("payload, what", [
    (b"\xc1 not msgpack", "garbage"),
    (None, "wrong seq"),
])
def test_unreadable_or_mismatched_reply_falls_back(fake_factory, payload, what):
    def bad(req: dict, query: Any) -> None:
        body = payload
        if body is None:
            body = codec.encode(codec.predict_reply(req["seq"] + 1, req["t"], [0, 0, 0], [1, 1, 1], True, 1, 1, False))
        query.reply(query.key_expr, body, encoding=keys.ENC_MSGPACK)

    fake, client = fake_factory(bad, timeout=0.5)
    r = client.robot("r1").predict([0.1, 0.2, 0.3])
    assert r.fallback and r.reason == Fallback.BAD_REPLY, what
    np.testing.assert_array_equal(r.v_cmd, [0.1, 0.2, 0.3])


def test_slow_server_is_a_timeout_and_the_call_returns_promptly(fake_factory):
    release = threading.Event()

    def slow(req: dict, query: Any) -> None:
        release.wait(0.3)  # far beyond the client's timeout
        echo(req, query)

    fake, client = fake_factory(slow, timeout=0.02)
    bot = client.robot("r1")
    t0 = time.perf_counter()
    r = bot.predict([0.1, 0.2, 0.3])
    elapsed = time.perf_counter() - t0
    release.set()
    assert r.fallback and r.reason == Fallback.TIMEOUT
    np.testing.assert_array_equal(r.v_cmd, [0.1, 0.2, 0.3])
    assert elapsed < 0.25, f"predict blocked {elapsed:.3f} s with a 20 ms timeout"
    assert client.stats()["fallback_reasons"] == {"timeout": 1}


def test_backoff_after_consecutive_timeouts_keeps_the_loop_fast(fake_factory):
    slow = threading.Event()
    slow.set()
    gate = threading.Event()  # never set: a "slow" reply waits 0.2 s

    def maybe_slow(req: dict, query: Any) -> None:
        if slow.is_set():
            gate.wait(0.2)
        echo(req, query)

    fake, client = fake_factory(maybe_slow, timeout=0.01, backoff_after=2, backoff=0.3)
    bot = client.robot("r1")
    assert [bot.predict([0.1]).reason for _ in range(2)] == [Fallback.TIMEOUT] * 2
    t0 = time.perf_counter()
    paused = [bot.predict([0.1]) for _ in range(50)]
    assert time.perf_counter() - t0 < 0.25  # no waiting while backing off
    assert all(r.fallback and r.reason == Fallback.BACKOFF and r.v_cmd.tolist() == [0.1] for r in paused)
    sent_while_paused = len(fake.requests)
    slow.clear()  # the server recovers
    assert wait_until(lambda: not bot.predict([0.2]).fallback, timeout=5.0)
    assert bot.predict([0.2]).reason is None  # one good reply ended the back-off
    assert sent_while_paused <= 2
    reasons = client.stats()["robots"]["r1"]["reasons"]
    assert reasons["timeout"] >= 2 and reasons["backoff"] >= 50


def test_bad_input_is_a_fallback_and_sends_nothing(fake_factory):
    fake, client = fake_factory(echo, timeout=0.5)
    bot = client.robot("r1")
    bad = [bot.predict([math.nan, 0.0, 0.0]), bot.predict("fast"), bot.predict([0.0, 0.0], a_des=[math.inf, 0.0]),
           bot.predict([0.1, 0.2], t=math.nan), bot.predict(None)]
    assert all(r.fallback and r.reason == Fallback.BAD_INPUT for r in bad)
    assert not bot.observe([math.nan, 1.0]) and not bot.observe([1.0], seq=-1) and not bot.observe(object())
    ok = bot.predict([0.1, 0.2, 0.3])
    assert not ok.fallback
    assert wait_until(lambda: len(fake.requests) == 1) and len(fake.requests) == 1
    s = client.stats()["robots"]["r1"]
    assert s["reasons"] == {"bad_input": 5} and s["observe_failures"] == 3


def test_pipelined_predicts_for_many_robots(fake_factory):
    fake, client = fake_factory(echo, timeout=0.5)
    out = client.predict_many({f"r{i}": [float(i), 0.0, 0.0] for i in range(6)}, t=5.0)
    assert sorted(out) == [f"r{i}" for i in range(6)]
    for i in range(6):
        r = out[f"r{i}"]
        if r.fallback:  # a freshly declared querier may not have its route yet: then "no_server", never junk
            assert r.reason == Fallback.NO_SERVER
        else:
            np.testing.assert_array_equal(r.v_cmd, [i + 0.25, 0.25, 0.25])
    assert not out["r1"].fallback  # r1 was routed by the fixture


def test_server_errors_topic_and_liveliness(fake_factory):
    fake, client = fake_factory(echo, timeout=0.5)
    client.robot("r1")
    assert client.server_available()
    pub = fake.session.declare_publisher(keys.errors_key("r1", PREFIX))
    assert wait_until(lambda: pub.matching_status.matching)  # the client's subscriber reached the fake
    pub.put(codec.encode_error("bad_field", "field v_meas[0] must be a finite number"))
    assert wait_until(lambda: client.stats()["robots"]["r1"]["server_errors"] == 1)
    fake.token.undeclare()
    assert wait_until(lambda: not client.server_available())


def test_no_server_falls_back_at_once_and_counts():
    port = free_port()  # nothing listens here
    with CompensationClient(client_zenoh_config(port), PREFIX, timeout=0.05) as client:
        assert not client.server_available()
        assert not client.wait_for_server(0.1)
        bot = client.robot("ssl-1")
        t0 = time.perf_counter()
        results = [bot.predict([0.1, 0.2, 0.3]) for _ in range(20)]
        elapsed = time.perf_counter() - t0
        assert all(r.fallback and r.reason == Fallback.NO_SERVER for r in results)
        assert all(r.v_cmd.tolist() == [0.1, 0.2, 0.3] for r in results)
        assert elapsed < 0.5, "0 replies should come at once, not after the timeout"
        assert bot.observe([0.0, 0.0, 0.0])  # handed to Zenoh; nobody listens
        assert client.stats()["total"]["fallbacks"] == 20
        with pytest.raises(Exception):
            client.admin("ssl-1", "info", timeout=0.1)
    # closed: the loop still never raises
    r = bot.predict([1.0, 2.0, 3.0])
    assert r.fallback and r.reason == Fallback.CLOSED and r.v_cmd.tolist() == [1.0, 2.0, 3.0]
    assert bot.observe([0.0, 0.0, 0.0]) is False
    with pytest.raises(ClientConfigError):
        client.robot("another")


@pytest.mark.parametrize("kwargs, match", [
    ({"timeout": 0}, "timeout"),
    ({"timeout": math.inf}, "timeout"),
    ({"timeout": "5ms"}, "timeout"),
    ({"acc_max_gap": -1.0}, "acc_max_gap"),
    ({"prefix": "ffcomp/*"}, "prefix"),
    ({"clock": 3.0}, "clock"),
    ({"backoff_after": -1}, "backoff_after"),
    ({"backoff": 0.0}, "backoff"),
])
def test_bad_configuration_raises(kwargs, match):
    with pytest.raises(ClientConfigError, match=match):
        CompensationClient(client_zenoh_config(free_port()), **kwargs)


def test_bad_robot_id_and_session_argument_raise():
    with pytest.raises(ClientConfigError, match="robot id"):
        with CompensationClient(client_zenoh_config(free_port())) as client:
            client.robot("bad/id")
    with pytest.raises(ClientConfigError, match="zenoh.Session"):
        CompensationClient(42)
    with pytest.raises(ValueError):  # ClientConfigError is a ValueError
        CompensationClient("not an endpoint")


def test_shared_session_is_not_closed_by_the_client():
    port = free_port()
    session = zenoh.open(client_zenoh_config(port))
    try:
        with CompensationClient(session) as client:
            client.robot("a").predict([0.0])
        assert not session.is_closed()
    finally:
        session.close()
