"""`ffcomp serve` end to end: the server in its own process, driven with raw Zenoh sessions so that
the wire contract itself is what is tested (no client library in between).

One server (module fixture) serves every test; tests use distinct robot ids, which also shows
that robots do not see each other's learning.
"""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from conftest import REPO, open_client, start_server
from ffcomp.schemas import codec
from ffcomp.schemas.checks import validate

FLEET = Path(__file__).parent / "data" / "fleets" / "test_fleet.toml"
TIMEOUT = 5.0


class Raw:
    """A raw Zenoh client: one query, exactly one reply expected."""

    def __init__(self, session: Any, prefix: str = "ffcomp") -> None:
        self.s = session
        self.prefix = prefix

    def query(self, key: str, payload: bytes | None = None) -> tuple[bool, bytes, str]:
        replies = list(self.s.get(key, payload=payload, timeout=TIMEOUT))
        assert len(replies) == 1, f"expected one reply on {key}, got {len(replies)}"
        r = replies[0]
        if r.ok is not None:
            return True, r.ok.payload.to_bytes(), str(r.ok.encoding)
        return False, r.err.payload.to_bytes(), str(r.err.encoding)

    def predict_raw(self, robot: str, payload: bytes) -> tuple[bool, dict]:
        ok, body, enc = self.query(f"{self.prefix}/robot/{robot}/predict", payload)
        assert enc.startswith("application/msgpack")
        return ok, (codec.decode_predict_reply(body) if ok else codec.decode_error_reply(body))

    def predict(self, robot: str, t: float, seq: int, v_des, a_des=None, extra=None) -> dict:
        ok, rep = self.predict_raw(robot, codec.encode_predict_request(t, seq, v_des, a_des, extra))
        assert ok, rep
        assert rep["seq"] == seq and rep["t"] == t
        return rep

    def observe(self, robot: str, t: float, v_meas, seq: int | None = None) -> None:
        self.s.put(f"{self.prefix}/robot/{robot}/observe", codec.encode_observe(t, v_meas, seq),
                   encoding="application/msgpack")

    def admin(self, robot: str, op: str) -> tuple[bool, dict]:
        ok, body, enc = self.query(f"{self.prefix}/robot/{robot}/admin/{op}")
        assert enc.startswith("application/json")
        return ok, codec.decode_json(None, body)

    def info(self, robot: str) -> dict:
        ok, msg = self.admin(robot, "info")
        assert ok, msg
        return validate("admin_info", msg)

    def wait_info(self, robot: str, pred, timeout: float = 10.0) -> dict:
        """Bounded poll of info until pred(info) holds (learning is asynchronous by design)."""
        deadline = time.monotonic() + timeout
        while True:
            info = self.info(robot)
            if pred(info):
                return info
            if time.monotonic() > deadline:
                raise AssertionError(f"condition not reached within {timeout} s; last info: {info}")
            time.sleep(0.02)



@pytest.fixture(scope="module")
def raw(server):
    s = open_client(server.port)
    try:
        yield Raw(s)
    finally:
        s.close()


def model_state(raw: Raw, robot: str) -> dict:
    """Everything about a robot's model that must not change (its counters, the pairing counts of
    its traffic and the server-wide recorder stats excluded)."""
    info = raw.info(robot)
    return {k: v for k, v in info.items() if k not in ("counters", "pairing", "recorder")}


# --------------------------------------------------------------------------- basics
def test_liveliness_token_and_fleet(server, raw) -> None:
    tokens = [str(r.ok.key_expr) for r in raw.s.liveliness().get("ffcomp/server/*", timeout=TIMEOUT)]
    assert len(tokens) == 1 and tokens[0].startswith("ffcomp/server/")
    raw.predict("fleet-a", 0.0, 0, [0.1, 0.0, 0.0])
    ok, body, enc = raw.query("ffcomp/fleet")
    assert ok and enc.startswith("application/json")
    listing = codec.decode_json("fleet_listing", body)
    entry = {r["robot"]: r for r in listing["robots"]}["fleet-a"]
    assert entry["class"] == "ssl" and entry["learner"] == "lwpr"
    ok, cfg = raw.admin("trk-never-seen", "config")  # config answers for robots not yet seen
    assert ok and validate("admin_config", cfg)["class"] == "trk"
    assert cfg["config"]["settings"]["n_extra"] == 2 and cfg["config"]["tau"] == 0.1


def test_zero_compensation_before_learning(raw) -> None:
    for robot, v, extra in (("zero-ssl", [0.8, -0.3, 1.0], None), ("trk-zero", [0.2, 0.1], [0.05, -0.1])):
        rep = raw.predict(robot, 10.0, 1, v, [0.1] * len(v), extra)
        assert rep["delta_v"] == [0.0] * len(v)
        assert rep["v_cmd"] == v
        assert rep["compensating"] is False
        assert rep["model"] == {"samples": 0, "model_size": 0, "frozen": False}
        deadline = time.monotonic() + 5.0  # a predict is counted after its reply has left
        while (info := raw.info(robot))["counters"]["predicts"] < 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert info["counters"]["predicts"] == 1 and info["updates"] == 0


# --------------------------------------------------------------------------- learning
def _trajectory(k: int) -> tuple[list[float], list[float]]:
    """A smooth periodic desired velocity (period 2 s at 100 Hz) and its acceleration."""
    w = 2 * math.pi / 2.0
    t = k * 0.01
    v = [0.8 * math.sin(w * t), 0.5 * math.cos(w * t), 0.6 + 0.4 * math.sin(2 * w * t)]
    a = [0.8 * w * math.cos(w * t), -0.5 * w * math.sin(w * t), 0.8 * w * math.cos(2 * w * t)]
    return v, a


def run_disturbed_loop(raw: Raw, robot: str, steps: int, t0: float, gain: np.ndarray, offset: np.ndarray,
                       delay_steps: int = 10, seq0: int = 0) -> list[float]:
    """Closed loop at 100 Hz (sender's clock, not real time) with a plant that reaches
    v_meas = gain * v_cmd + offset, measured delay_steps * 10 ms after the command.
    Returns |v_meas - v_des| per measurement."""
    pending: list[tuple[float, np.ndarray, np.ndarray]] = []
    errors = []
    for k in range(steps):
        t = t0 + k * 0.01
        v, a = _trajectory(k)
        rep = raw.predict(robot, t, seq0 + k, v, a)
        pending.append((t, np.array(v), np.array(rep["v_cmd"])))
        if len(pending) > delay_steps:
            tc, v_des, v_cmd = pending.pop(0)
            v_meas = gain * v_cmd + offset
            raw.observe(robot, tc + delay_steps * 0.01, v_meas.tolist())
            errors.append(float(np.linalg.norm(v_meas - v_des)))
    return errors


def test_learning_converges_against_a_constant_disturbance_with_100ms_delay(raw) -> None:
    gain, offset = np.array([0.7, 0.8, 0.6]), np.array([0.1, -0.1, -0.15])
    errors = run_disturbed_loop(raw, "conv-1", 1200, t0=5000.0, gain=gain, offset=offset)
    first, last = np.mean(errors[:15]), np.mean(errors[-200:])  # before min_samples (20); at the end
    info = raw.wait_info("conv-1", lambda i: i["samples"] == len(errors))  # published model
    assert info["counters"]["unpaired"] == 0 and info["counters"]["dropped"] == 0
    assert info["updates"] == len(errors) and info["compensating"] is True
    assert first > 0.15, first  # the disturbance is visible before learning
    assert last < 0.2 * first, (first, last)  # and mostly compensated after
    # the learned compensation points the right way: v_cmd = (v_des - offset) / gain
    v, a = _trajectory(37)
    rep = raw.predict("conv-1", 9000.0, 99_999, v, a)
    want = (np.array(v) - offset) / gain
    assert np.allclose(rep["v_cmd"], want, atol=0.05), (rep["v_cmd"], want)


def test_robots_are_isolated(raw) -> None:
    v, a = _trajectory(5)
    raw.predict("iso-b", 1.0, 1, v, a)
    before = raw.info("iso-b")
    pred_before = raw.predict("iso-b", 2.0, 2, v, a)
    run_disturbed_loop(raw, "iso-a", 300, t0=0.0, gain=np.array([0.5, 0.5, 0.5]), offset=np.zeros(3))
    raw.wait_info("iso-a", lambda i: i["samples"] == 290)
    after = raw.info("iso-b")
    # counters and pairing (this robot's own predicts: a gap of 1 s in its stamps) and the server-wide
    # recorder stats move; the model must not
    ignore = {"counters": None, "recorder": None, "pairing": None}
    assert {**after, **ignore} == {**before, **ignore}
    assert after["counters"] == {**before["counters"], "predicts": 2}
    pred_after = raw.predict("iso-b", 3.0, 3, v, a)
    assert pred_after["delta_v"] == pred_before["delta_v"] and pred_after["model"] == pred_before["model"]
    assert raw.info("iso-a")["updates"] == 290


# --------------------------------------------------------------------------- pairing
def test_delay_pairing_picks_the_command_tau_earlier_by_sender_time(raw) -> None:
    """Commands j at t = T + j*10 ms with v_des = (0.1 j, 0, 0.5); one measurement v_meas = 0.
    After one sample error_rms = |v_meas - v_des(paired)| per axis, which names the command."""
    T = 123456.0  # the sender's clock: nothing to do with the server's
    for robot, t_meas, seq, want_j in (
        ("pair-time", T + 0.03 + 0.1 + 0.002, None, 3),  # nearest to t - tau, within tolerance
        ("pair-time2", T + 0.07 + 0.1 - 0.003, None, 7),
        ("pair-seq", T + 0.07 + 0.1, 5, 5),  # seq given: seq wins over the stamp (by time: 7), docs/wire.md
    ):
        for j in range(10):
            raw.predict(robot, T + j * 0.01, j, [0.1 * j, 0.0, 0.5])
        raw.observe(robot, t_meas, [0.0, 0.0, 0.0], seq=seq)
        info = raw.wait_info(robot, lambda i: i["samples"] == 1)
        assert info["error_rms"] == pytest.approx([0.1 * want_j, 0.0, 0.5]), robot
    # none of these is learned (docs/wire.md, "Pairing rules"); each is counted or held
    robot = "pair-none"
    for j in range(10):
        raw.predict(robot, T + j * 0.01, j, [0.1 * j, 0.0, 0.5])
    raw.observe(robot, T + 0.105 + 0.1, [0.0, 0.0, 0.0])  # 15 ms after the newest command: held for its command
    raw.observe(robot, T - 1.0, [0.0, 0.0, 0.0])  # a clock step back: history and held observe dropped
    raw.observe(robot, T + 1.0, [0.0, 0.0, 0.0], seq=777)  # a seq no command has yet (none left): held
    info = raw.wait_info(robot, lambda i: i["counters"]["unpaired"] + i["pairing"]["held"] == 3)
    assert info["counters"]["paired"] == 0 and info["samples"] == 0 and info["updates"] == 0
    p = info["pairing"]
    assert p["clock_steps"] == 1 and p["early_held"] == 2 and p["early_expired"] == 1 and p["held"] == 1


# --------------------------------------------------------------------------- malformed input
GOOD = {"v": 1, "t": 1.0, "seq": 42, "v_des": [0.5, 0.2, 0.1], "a_des": [0.0, 0.0, 0.0]}

BAD_PREDICTS = [
    # (payload, code, words the message must contain)
    (b"\xc1\xc1 not msgpack", "bad_payload", ["msgpack"]),
    (codec.encode([1, 2, 3]), "bad_payload", ["map"]),
    (b"", "bad_payload", []),
    (codec.encode({k: v for k, v in GOOD.items() if k != "t"}), "bad_field", ["t", "missing"]),
    (codec.encode({**GOOD, "seq": "42"}), "bad_field", ["seq"]),
    (codec.encode({**GOOD, "v_des": [0.5, float("nan"), 0.1]}), "bad_field", ["v_des[1]", "finite"]),
    (codec.encode({**GOOD, "a_des": [0.0, float("inf"), 0.0]}), "bad_field", ["a_des[1]"]),
    (codec.encode({**GOOD, "v_des": [True, 0.2, 0.1]}), "bad_field", ["v_des[0]"]),
    (codec.encode({**GOOD, "v_des": [0.5, 0.2]}), "bad_field", ["v_des", "3 values"]),
    (codec.encode({**GOOD, "extra": [0.1]}), "bad_field", ["extra"]),
    (codec.encode({**GOOD, "v_dse": [0.5, 0.2, 0.1]}), "bad_field", ["v_dse", "unknown"]),
    (codec.encode({**GOOD, "v": 2}), "bad_version", ["v=2"]),
    (codec.encode({k: v for k, v in GOOD.items() if k != "v"}), "bad_version", ["'v'"]),
]


def _learn_a_bit(raw: Raw, robot: str) -> None:
    run_disturbed_loop(raw, robot, 80, t0=0.0, gain=np.array([0.8, 0.8, 0.8]), offset=np.zeros(3))
    raw.wait_info(robot, lambda i: i["samples"] == 70)


def test_malformed_messages_get_errors_and_change_nothing(raw) -> None:
    robot = "mal-1"
    _learn_a_bit(raw, robot)
    v, a = _trajectory(3)
    before, pred_before = model_state(raw, robot), raw.predict(robot, 50.0, 1000, v, a)
    errors_before = raw.info(robot)["counters"]["errors"]

    for payload, code, words in BAD_PREDICTS:
        ok, err = raw.predict_raw(robot, payload)
        assert not ok and err["code"] == code, (payload, err)
        for w in words:
            assert w in err["message"], (w, err)
    # the error echoes the seq when it could be read
    ok, err = raw.predict_raw(robot, codec.encode({**GOOD, "v_des": [float("nan")] * 3}))
    assert not ok and err["seq"] == 42

    # bad robot ids in the key, unknown admin ops, admin on a robot never seen
    for key in ("ffcomp/robot/bad.id!/predict", f"ffcomp/robot/{'x' * 65}/predict", "ffcomp/robot/*/predict"):
        ok, body, _ = raw.query(key, codec.encode(GOOD))
        assert not ok and codec.decode_error_reply(body)["code"] == "bad_robot_id", key
    for op in ("explode", "info/extra", ""):
        ok, body, enc = raw.query(f"ffcomp/robot/{robot}/admin/{op}".rstrip("/"))
        assert not ok and enc.startswith("application/json")
        assert codec.decode_json("error_reply", body)["code"] == "unknown_op", op
    ok, err = raw.admin("never-seen-robot", "info")
    assert not ok and err["code"] == "unknown_robot"

    # malformed observes: answered on the errors topic, nothing learned
    got: list[dict] = []
    done = threading.Event()
    bad_observes = [
        (b"\x00garbage", "bad_payload"),
        (codec.encode({"v": 1, "t": 1.0}), "bad_field"),
        (codec.encode({"v": 1, "t": float("nan"), "v_meas": [0.0] * 3}), "bad_field"),
        (codec.encode({"v": 1, "t": 1.0, "v_meas": [0.0] * 2}), "bad_field"),
        (codec.encode({"v": 1, "t": 1.0, "v_meas": [0.0] * 3, "oops": 1}), "bad_field"),
        (codec.encode({"v": 3, "t": 1.0, "v_meas": [0.0] * 3}), "bad_version"),
    ]

    def on_error(sample: Any) -> None:
        got.append(codec.decode_error_reply(sample.payload.to_bytes()))
        if len(got) == len(bad_observes):
            done.set()

    sub = raw.s.declare_subscriber(f"ffcomp/robot/{robot}/errors", on_error)
    try:
        time.sleep(0.2)  # the subscription must reach the server before the puts (no event for that)
        for payload, _ in bad_observes:
            raw.s.put(f"ffcomp/robot/{robot}/observe", payload)
        assert done.wait(TIMEOUT), got
    finally:
        sub.undeclare()
    assert [e["code"] for e in got] == [code for _, code in bad_observes]
    assert "v_meas" in got[1]["message"] and "3 values" in got[3]["message"] and "oops" in got[4]["message"]

    # still serving, and the model is exactly what it was
    after = raw.wait_info(robot, lambda i: i["counters"]["errors"] >= errors_before + len(BAD_PREDICTS) + 1 + len(bad_observes))
    assert {k: v for k, v in after.items() if k not in ("counters", "pairing", "recorder")} == before
    assert after["counters"]["observes"] == 70 and after["counters"]["paired"] == 70
    pred_after = raw.predict(robot, 50.0, 1001, v, a)
    assert pred_after["delta_v"] == pred_before["delta_v"] and pred_after["v_cmd"] == pred_before["v_cmd"]


# --------------------------------------------------------------------------- admin
def test_freeze_unfreeze_reset(raw) -> None:
    robot = "adm-1"
    _learn_a_bit(raw, robot)
    v, a = _trajectory(3)
    ok, ack = raw.admin(robot, "freeze")
    assert ok and validate("admin_ack", ack) == {"v": 1, "robot": robot, "op": "freeze", "ok": True}
    frozen = raw.info(robot)
    assert frozen["frozen"] is True
    pred_frozen = raw.predict(robot, 60.0, 2000, v, a)
    run_disturbed_loop(raw, robot, 40, t0=100.0, gain=np.array([0.5, 0.5, 0.5]), offset=np.zeros(3), seq0=3000)
    info = raw.wait_info(robot, lambda i: i["samples"] == frozen["samples"] + 30)
    assert info["updates"] == frozen["updates"]  # seen, paired, not learned
    assert raw.predict(robot, 60.0, 2001, v, a)["delta_v"] == pred_frozen["delta_v"]
    ok, _ = raw.admin(robot, "unfreeze")
    assert ok and raw.info(robot)["frozen"] is False
    ok, ack = raw.admin(robot, "reset")
    assert ok and ack["op"] == "reset"
    rep = raw.predict(robot, 61.0, 2002, v, a)  # the reset is published before the ack
    assert rep["delta_v"] == [0.0, 0.0, 0.0] and rep["compensating"] is False and rep["model"]["model_size"] >= 0
    assert raw.info(robot)["updates"] == 0


def test_server_stats_report_handler_time(raw) -> None:
    ok, body, _ = raw.query("ffcomp/server/*/stats")
    stats = codec.decode_json(None, body)
    assert ok and stats["predict_handler_us"]["count"] > 1000 and stats["learning"]["internal_errors"] == 0
    print("\npredict handler (us):", stats["predict_handler_us"])


# --------------------------------------------------------------------------- process
def test_snapshot_on_request(server, raw) -> None:
    raw.predict("snap-1", 0.0, 0, [0.1, 0.0, 0.0])
    ok, ack = raw.admin("snap-1", "snapshot")
    assert ok and validate("admin_ack", ack)["op"] == "snapshot"
    assert Path(ack["detail"]["file"]).is_file() and ack["detail"]["n"] == 0


def test_sigterm_exits_zero_quickly() -> None:
    srv = start_server(None, "--fleet", str(FLEET), "--no-snapshots", "--no-record")
    with open_client(srv.port) as s:
        raw = Raw(s)
        raw.predict("term-1", 0.0, 0, [0.1, 0.0, 0.0])
        ok, err = raw.admin("term-1", "snapshot")
        assert not ok and err["code"] == "unavailable"
    t0 = time.monotonic()
    os.kill(srv.pid, signal.SIGTERM)
    code = srv.proc.wait(timeout=10)
    assert code == 0, srv.log()[-2000:]
    assert time.monotonic() - t0 < 5.0
    assert "shutting down" in srv.log()


def test_fleet_file_errors_name_the_key(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[classes.a]\npreset = "ssl_omni"\n[classes.a.settings]\nmin_sample = 5\n')
    p = subprocess.run([sys.executable, "-m", "ffcomp", "serve", "--fleet", str(bad), "--listen", "tcp/127.0.0.1:1"],
                       capture_output=True, text=True, timeout=60, cwd=str(REPO))
    assert p.returncode == 2
    assert "classes.a.settings.min_sample" in p.stderr and "unknown" in p.stderr
