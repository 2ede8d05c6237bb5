"""Batched predict and observe (`<prefix>/batch/predict`, `<prefix>/batch/observe`) end to end.

The server runs in its own process (the module fixture of conftest). A batch must give each robot
exactly what the per-robot keys give it; a bad robot in a batch is refused alone; a malformed
envelope gets one error reply and changes nothing; the client keeps per-robot state and falls
back per robot.
"""
from __future__ import annotations

import json
import math
import threading
import time
from typing import Any

import msgpack
import numpy as np
import pytest

from ffcomp.schemas import codec
from ffcomp.schemas.checks import validate
from ffcomp.schemas.errors import MessageError
from test_server import TIMEOUT, Raw, _learn_a_bit, _trajectory, model_state, raw  # noqa: F401 (fixture)

PREFIX = "ffcomp"
BATCH_PREDICT = f"{PREFIX}/batch/predict"
BATCH_OBSERVE = f"{PREFIX}/batch/observe"


@pytest.fixture(scope="module")
def client(server):
    from ffcomp.clients import CompensationClient

    c = CompensationClient(f"tcp/127.0.0.1:{server.port}", timeout=2.0, backoff_after=0)
    try:
        assert c.wait_for_server(10.0)
        yield c
    finally:
        c.close()


def batch_query(raw: Raw, items: dict[str, bytes] | bytes) -> tuple[bool, Any]:
    payload = items if isinstance(items, bytes) else codec.encode_predict_batch_request(list(items.items()))
    ok, body, enc = raw.query(BATCH_PREDICT, payload)
    assert enc.startswith("application/msgpack")
    if not ok:
        return False, codec.decode_error_reply(body)
    return True, validate("predict_batch_reply", codec.unpack(body))["replies"]


# --------------------------------------------------------------------------- codec
def test_batch_bytes_are_the_msgpack_of_the_whole_message() -> None:
    for n in (1, 15, 16, 64):  # fixmap and map16 headers
        items = [(f"r{i}", codec.encode_predict_request(1.5, i, [0.1, -0.2, 0.3])) for i in range(n)]
        b = codec.encode_predict_batch_request(items)
        whole = {"v": 1, "requests": {rid: codec.unpack(p) for rid, p in items}}
        assert b == msgpack.packb(whole, use_bin_type=True)
        assert list(codec.decode_predict_batch_request(b)) == [rid for rid, _ in items]


@pytest.mark.parametrize("msg, field", [
    ({"v": 1, "requests": {}}, "requests"),
    ({"v": 1, "requests": {f"r{i}": {} for i in range(65)}}, "requests"),
    ({"v": 1, "requests": {"bad id!": {}}}, "requests key"),
    ({"v": 1, "requests": {"r1": [1.0]}}, "requests.r1"),
    ({"v": 1, "requests": [{"v": 1}]}, "requests"),
    ({"v": 1}, "requests"),
    ({"v": 1, "requests": {"r1": {}}, "extra": 1}, "extra"),
])
def test_bad_envelopes_are_rejected_naming_the_field(msg: dict, field: str) -> None:
    with pytest.raises(MessageError) as exc:
        codec.decode_predict_batch_request(msgpack.packb(msg))
    assert exc.value.code == "bad_field" and exc.value.field == field, exc.value


def test_item_errors_name_the_robot() -> None:
    with pytest.raises(MessageError) as exc:
        codec.check_predict_request_item("r7", {"v": 1, "t": 1.0, "seq": 4, "v_des": [math.inf]})
    assert exc.value.field == "r7.v_des[0]" and "robot r7" in exc.value.message and exc.value.seq == 4


# --------------------------------------------------------------------------- server
def test_batch_predict_equals_per_robot_predict_and_refuses_alone(raw) -> None:
    robots = ("bat-a", "bat-b")
    for rid in robots:
        _learn_a_bit(raw, rid)  # class "fast": RLS, 3 axes, min_samples 20: compensating now
    v, a = _trajectory(5)
    single = {rid: raw.predict(rid, 70.0, 500, v, a) for rid in robots}
    ok, replies = batch_query(raw, {
        "bat-a": codec.encode_predict_request(70.0, 501, v, a),
        "bat-b": codec.encode_predict_request(70.0, 502, v, a),
        "bat-x": codec.encode_predict_request(70.0, 503, [0.1]),  # wrong axis count: refused alone
        "bat-y": codec.encode({"v": 1, "t": 70.0, "seq": 504, "v_des": [float("nan")] * 3}),
    })
    assert ok and set(replies) == {"bat-a", "bat-b", "bat-x", "bat-y"}
    for rid, seq in (("bat-a", 501), ("bat-b", 502)):
        rep = validate("predict_reply", replies[rid])
        assert rep["seq"] == seq and rep["compensating"] is True
        assert rep["delta_v"] == single[rid]["delta_v"] and rep["v_cmd"] == single[rid]["v_cmd"]
    x, y = validate("error_reply", replies["bat-x"]), validate("error_reply", replies["bat-y"])
    assert x["code"] == "bad_field" and "3 values" in x["message"] and x["seq"] == 503
    assert y["code"] == "bad_field" and "bat-y" in y["message"] and "v_des[0]" in y["message"] and y["seq"] == 504
    # both were remembered as commands: counted like per-robot predicts
    deadline = time.monotonic() + 5.0  # a predict is counted after its reply has left
    while raw.info("bat-a")["counters"]["predicts"] < 80 + 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert raw.info("bat-a")["counters"]["predicts"] == 80 + 2


def test_batch_observe_learns_like_per_robot_observe(raw) -> None:
    """Learn robot A through the batch keys and robot B through the per-robot keys, same data:
    the same models (RLS is deterministic). 20 samples: min_samples is 20, so every command still
    carries Δv = 0 and the labels do not depend on when each model was published."""
    gain = np.array([0.8, 0.9, 0.7])
    for k in range(30):
        t = 300.0 + 0.01 * k
        v, a = _trajectory(k)
        ok, replies = batch_query(raw, {"bobs-a": codec.encode_predict_request(t, k, v, a)})
        assert ok
        rep_b = raw.predict("bobs-b", t, k, v, a)
        assert replies["bobs-a"]["v_cmd"] == rep_b["v_cmd"]
        if k >= 10:
            tc = t - 0.1
            v_meas = (gain * np.array(_trajectory(k - 10)[0])).tolist()
            raw.s.put(BATCH_OBSERVE, codec.encode_observe_batch([("bobs-a", codec.encode_observe(tc + 0.1, v_meas))]))
            raw.observe("bobs-b", tc + 0.1, v_meas)
    ia = raw.wait_info("bobs-a", lambda i: i["samples"] == 20)
    ib = raw.wait_info("bobs-b", lambda i: i["samples"] == 20)
    for key in ("samples", "updates", "model_size", "error_rms", "learner_summary"):
        assert ia[key] == ib[key], key
    assert ia["counters"]["observes"] == 20 and ia["counters"]["unpaired"] == 0


def test_malformed_batches_get_errors_and_change_nothing(raw) -> None:
    robot = "bmal-1"
    _learn_a_bit(raw, robot)
    before = model_state(raw, robot)
    good = codec.encode_predict_request(80.0, 900, *_trajectory(2))
    bad_envelopes = [
        (b"\xc1", "bad_payload"),
        (msgpack.packb([1, 2]), "bad_payload"),
        (msgpack.packb({"v": 2, "requests": {robot: {}}}), "bad_version"),
        (msgpack.packb({"v": 1, "requests": {}}), "bad_field"),
        (msgpack.packb({"v": 1, "requests": {"no/slash": codec.unpack(good)}}), "bad_field"),
        (msgpack.packb({"v": 1, "requests": {robot: codec.unpack(good)}, "x": 1}), "bad_field"),
    ]
    for payload, code in bad_envelopes:
        ok, err = batch_query(raw, payload)
        assert not ok and err["code"] == code, (payload, err)
    # a bad item for this robot: refused in the reply, the model unchanged
    ok, replies = batch_query(raw, {robot: codec.encode({"v": 1, "t": 80.0, "seq": 901, "v_des": [0.1, 0.2]})})
    assert ok and replies[robot]["code"] == "bad_field"

    got: list[dict] = []
    done = threading.Event()

    def on_error(sample: Any) -> None:
        got.append(codec.decode_error_reply(sample.payload.to_bytes()))
        done.set()

    sub = raw.s.declare_subscriber(f"{PREFIX}/robot/{robot}/errors", on_error)
    try:
        time.sleep(0.2)  # the subscription must reach the server before the put (no event for that)
        raw.s.put(BATCH_OBSERVE, codec.encode_observe_batch(
            [(robot, codec.encode({"v": 1, "t": 1.0, "v_meas": [0.0] * 3, "oops": 1}))]))
        raw.s.put(BATCH_OBSERVE, b"\x00not a batch")  # no robot to tell: counted, nothing else
        assert done.wait(TIMEOUT)
    finally:
        sub.undeclare()
    assert got[0]["code"] == "bad_field" and "oops" in got[0]["message"]
    after = raw.wait_info(robot, lambda i: i["counters"]["errors"] >= 2)
    assert {k: v for k, v in after.items() if k not in ("counters", "pairing", "recorder")} == before
    ok, replies = batch_query(raw, {robot: good})  # still serving
    assert ok and replies[robot]["seq"] == 900


# --------------------------------------------------------------------------- client
def test_client_batch_keeps_per_robot_state_and_falls_back_per_robot(client) -> None:
    ids = ["bcl-1", "bcl-2"]
    for k in range(3):
        t = 1000.0 + 0.01 * k
        res = client.predict_batch({"bcl-1": [0.1 * k, 0.0, 0.0], "bcl-2": [0.2, 0.1, 0.0], "bcl-3": [0.1]}, t=t)
        assert list(res) == ["bcl-1", "bcl-2", "bcl-3"]
        for rid in ids:
            r = res[rid]
            assert not r.fallback and r.seq == k and r.t == t, r
            assert r.delta_v.tolist() == [0.0, 0.0, 0.0]  # before min_samples
        bad = res["bcl-3"]  # the server refuses this robot (1 axis for a 3-axis class)
        assert bad.fallback and bad.reason == "server_error" and bad.error_code == "bad_field"
        assert bad.v_cmd.tolist() == [0.1]
        assert client.observe_batch({rid: [0.0, 0.0, 0.0] for rid in ids}, t=t + 0.1) == 2
    # the derived a_des went out per robot: (0.1 - 0.0) / 0.01 on robot 1's x axis
    assert client.robot("bcl-1")._prev_v == [0.2, 0.0, 0.0]
    st = client.stats()["robots"]
    assert st["bcl-1"]["predicts"] == 3 and st["bcl-1"]["replies"] == 3 and st["bcl-1"]["observes"] == 3
    assert st["bcl-3"]["fallbacks"] == 3 and st["bcl-3"]["error_codes"] == {"bad_field": 3}
    # bad input is the caller's: that robot falls back without a query, the others are served
    res = client.predict_batch({"bcl-1": [math.nan, 0.0, 0.0], "bcl-2": [0.2, 0.1, 0.0]})
    assert res["bcl-1"].reason == "bad_input" and not res["bcl-2"].fallback
    assert client.observe_batch({"bcl-1": [math.nan] * 3}) == 0


def test_client_batch_falls_back_when_no_server_answers() -> None:
    from ffcomp.clients import CompensationClient
    from conftest import free_port

    with CompensationClient(f"tcp/127.0.0.1:{free_port()}", timeout=0.05) as c:
        t0 = time.monotonic()
        res = c.predict_batch({"nb-1": [0.3, 0.0, 0.0], "nb-2": [0.1, 0.1, 0.1]})
        assert time.monotonic() - t0 < 2.0
        assert all(r.fallback and r.reason in ("no_server", "timeout") for r in res.values()), res
        assert res["nb-1"].v_cmd.tolist() == [0.3, 0.0, 0.0]
        assert c.observe_batch({"nb-1": [0.0, 0.0, 0.0]}) in (0, 1)  # a put with no subscriber is not an error
    res = c.predict_batch({"nb-1": [0.3, 0.0, 0.0]})  # closed client
    assert res["nb-1"].reason == "closed"


# --------------------------------------------------------------------------- recording
def test_batches_are_recorded_once_as_sent_and_replay_exactly(server_factory, tmp_path) -> None:
    from mcap.reader import make_reader

    from conftest import TEST_FLEET, open_client as open_session
    from ffcomp.service import logtools, replay as replay_mod
    from ffcomp.service.recording.reader import LogSet

    srv = server_factory("--fleet", str(TEST_FLEET))
    raw = Raw(open_session(srv.port))
    robots = ("batr-1", "batr-2")
    try:
        gain = np.array([0.8, 0.9, 0.7])
        for k in range(60):
            t = 10.0 + 0.01 * k
            v, a = _trajectory(k)
            ok, replies = batch_query(raw, {rid: codec.encode_predict_request(t, k, v, a) for rid in robots})
            assert ok and all("code" not in r for r in replies.values())
            if k >= 10:
                v_meas = (gain * np.array(_trajectory(k - 10)[0])).tolist()
                raw.s.put(BATCH_OBSERVE, codec.encode_observe_batch(
                    [(rid, codec.encode_observe(t, v_meas)) for rid in robots]))
        for rid in robots:
            raw.wait_info(rid, lambda i: i["samples"] == 50)
    finally:
        raw.s.close()
    assert srv.stop() == 0, srv.log()[-3000:]

    logs = srv.data_dir / "logs"
    topics: dict[str, int] = {}
    for rec in LogSet.of([logs]).records():
        topics[rec.topic] = topics.get(rec.topic, 0) + 1
        if rec.kind == "predict_batch_request":
            assert set(validate("predict_batch_request", rec.message)["requests"]) == set(robots)
    assert topics["/batch/predict_batch_request"] == 60 and topics["/batch/predict_batch_reply"] == 60
    assert topics["/batch/observe_batch"] == 50
    for rid in robots:  # learning is still per robot; the wire messages are not duplicated per robot
        assert topics[f"/robot/{rid}/sample"] == 50
        assert f"/robot/{rid}/predict_request" not in topics and f"/robot/{rid}/observe" not in topics
    res = replay_mod.replay([logs])
    for rid in robots:
        rb = res.robots[rid]
        assert rb.exact and rb.missing == 0 and rb.applied == 50, rid
    # the JSON export for Foxglove carries the batch channels too, valid against their schemas
    exported = 0
    for i, path in enumerate(sorted(logs.glob("*.mcap"))):
        out = tmp_path / f"export-{i}.mcap"
        assert logtools.export(path, out)["skipped"] == 0
        with open(out, "rb") as f:
            for _, channel, message in make_reader(f).iter_messages(topics=["/batch/observe_batch"]):
                validate("observe_batch", json.loads(message.data))
                exported += 1
    assert exported == 50
