"""The server's learning side in-process: delay pairing in the worker, the drop-oldest policy,
torn-read freedom of predict, and what the server hands to its Recorder (docs/wire.md interface)."""
from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from conftest import free_port, open_client
from ffcomp.schemas import codec
from ffcomp.schemas.checks import validate
from ffcomp.service.config import load_fleet, parse_fleet
from ffcomp.service.recording.records import sample_record_of
from ffcomp.service.robot import RobotSlot
from ffcomp.service.worker import LearningWorker

FLEET = Path(__file__).parent / "data" / "fleets" / "test_fleet.toml"


class ListRecorder:
    """A Recorder that keeps everything in memory (the protocol of service.hooks.Recorder)."""

    def __init__(self) -> None:
        self.records: list[tuple[str, str | None, dict, int]] = []
        self.closed = False

    def record(self, kind: str, robot: str | None, message: dict | bytes, log_time_ns: int) -> None:
        if isinstance(message, bytes):  # the server hands over wire payloads as they are (issue 5)
            message = codec.unpack(message)
        self.records.append((kind, robot, message, log_time_ns))

    def record_pair(self, kinds: tuple[str, str], robot: str | None, request: bytes, reply: bytes,
                    log_time_ns: int) -> None:
        self.record(kinds[0], robot, request, log_time_ns)
        self.record(kinds[1], robot, reply, log_time_ns)

    def record_samples(self, samples: list[tuple], log_time_ns: int) -> None:
        for s in samples:
            self.record("sample", s[0], sample_record_of(s[1:]), log_time_ns)

    def stats(self) -> dict[str, Any]:
        return {"written": len(self.records), "dropped": 0, "write_errors": 0, "files": 0, "current_file": None}

    def position(self) -> dict[str, Any]:
        return {"file": None, "log_time_ns": self.records[-1][3] if self.records else 0}

    def drain(self, timeout: float = 5.0) -> bool:
        return True

    def close(self) -> None:
        self.closed = True

    def of(self, kind: str, robot: str | None = "any") -> list[dict]:
        return [m for k, r, m, _ in self.records if k == kind and (robot == "any" or r == robot)]


def _slot(robot: str = "pair-x") -> RobotSlot:
    fleet = load_fleet(FLEET)
    return RobotSlot(robot, fleet.class_for(robot))  # class "fast": tau 0.1, tolerance 0.004


def _wait(pred, timeout: float = 5.0) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.005)


def test_worker_pairs_by_sender_time_and_by_seq() -> None:
    slot = _slot()
    rec = ListRecorder()
    w = LearningWorker(capacity=1000, publish_interval=0.0, summary_interval=0.0, recorder=rec, slots=lambda: [slot])
    w.start()
    try:
        T = 7000.0
        for j in range(20):  # commands every 10 ms; command j has v_des x = j/10
            state = np.array([j / 10, 0.0, 0.5, 0.0, 0.0, 0.0])
            w.push_command(slot, (T + j * 0.01, j, state, np.zeros(3)))
        cases = [  # (t_meas, seq, expected command j or None), by the rules of docs/wire.md
            (T + 0.05 + 0.1, None, 5),
            (T + 0.05 + 0.1 + 0.0039, None, None),  # command 5 again: a command is learned once
            (T + 0.06 + 0.1 - 0.0035, None, 6),  # nearest (6.5 ms from command 5)
            (T + 0.05 + 0.1 + 0.0045, None, None),  # 4.5 ms from command 5, 5.5 ms from 6: none
            (T + 0.13 + 0.1, 12, 12),  # seq wins over time (by time: command 13)
            (T + 0.05 + 0.1, 999, None),  # unknown seq: not paired by time either
            (T + 0.19 + 0.1 + 0.0041, None, "held"),  # after the newest command: held for it
            (T + 99.0, 14, None),  # seq 14, but 99 s after it: implausible, refused
        ]
        for t_meas, seq, _ in cases:
            w.push_observe(slot, codec.observe(t_meas, [0.0, 0.0, 0.0], seq))
        _wait(lambda: slot.counters.paired + slot.counters.unpaired + slot.pairer.held == len(cases))
    finally:
        w.stop()
    assert slot.pairer.held == 1
    pairing = slot.pairer.counts.as_dict()
    assert pairing["duplicates"] == 1 and pairing["seq_unknown"] == 1 and pairing["seq_t_mismatch"] == 1
    assert pairing["no_command"] == 1 and pairing["early_held"] == 1
    cases = [c for c in cases if c[2] != "held"]
    paired = [j for _, _, j in cases if j is not None]
    assert slot.counters.paired == len(paired) and slot.counters.unpaired == len(cases) - len(paired)
    samples = rec.of("sample", "pair-x")
    assert [s["seq"] for s in samples] == paired
    assert [s["n"] for s in samples] == list(range(1, len(paired) + 1))
    for s, j in zip(samples, paired):
        validate("sample", s)
        assert s["t_cmd"] == T + j * 0.01 and s["state"][0] == j / 10
        assert s["error"] == [-j / 10, 0.0, -0.5] and s["learned"] is True
    assert slot.published.n == len(paired) and slot.published.updates == len(paired)


def test_full_queue_drops_the_oldest_and_counts_it() -> None:
    slot = _slot("pair-drop")
    w = LearningWorker(capacity=5, publish_interval=0.0, summary_interval=0.0, slots=lambda: [slot])
    for j in range(8):  # worker not started: the queue fills up
        w.push_command(slot, (float(j), j, np.zeros(6), np.zeros(3)))
    w.push_observe(slot, codec.observe(0.1 + 7.0, [0.0] * 3))
    assert w.queued() == 5 and w.dropped == 4
    assert slot.counters.as_dict()["dropped"] == 4
    w.start()
    w.stop()
    assert [slot.history.command(i).seq for i in range(len(slot.history))] == [4, 5, 6, 7]  # the newest survived
    assert slot.counters.paired == 1


def test_two_producers_never_take_the_queue_past_its_capacity() -> None:
    # the predict and the observe threads push at once (the overload bench saw capacity + 1 before)
    import threading

    slot = _slot("pair-race")
    w = LearningWorker(capacity=50, publish_interval=0.0, summary_interval=0.0, slots=lambda: [slot])
    seen: list[int] = []
    stop = threading.Event()

    def watch() -> None:
        while not stop.is_set():
            seen.append(w.queued())

    def commands() -> None:
        for j in range(20_000):
            w.push_command(slot, (float(j), j, np.zeros(6), np.zeros(3)))

    def observes() -> None:
        for j in range(20_000):
            w.push_observe(slot, codec.observe(float(j), [0.0] * 3))

    threads = [threading.Thread(target=f) for f in (watch, commands, observes)]
    for t in threads:
        t.start()
    for t in threads[1:]:
        t.join(60.0)
    stop.set()
    threads[0].join(10.0)
    assert w.queued() == 50 and max(seen) <= 50
    assert w.dropped >= 40_000 - 50  # every drop counted (a race may count one that did not happen)


def test_a_worker_that_falls_behind_rests_so_that_predicts_come_first(monkeypatch) -> None:
    from ffcomp.service import worker as W

    slot = _slot("pair-behind")
    import time
    from types import SimpleNamespace

    naps: list[float] = []
    clock = iter(range(10**6))
    # the worker's own view of time only (the real module stays as it is for everyone else)
    fake = SimpleNamespace(**{n: getattr(time, n) for n in dir(time) if not n.startswith("_")})
    fake.sleep = naps.append
    fake.perf_counter = lambda: next(clock) * 0.001  # 1 ms per item: a yield after each
    monkeypatch.setattr(W, "time", fake)
    for fill, expect in ((40, 0.0), (60, W.BEHIND_REST * W.YIELD_AFTER)):
        w = W.LearningWorker(capacity=100, publish_interval=10.0, summary_interval=0.0, slots=lambda: [slot])
        for j in range(fill):
            w.push_command(slot, (float(j), j, np.zeros(6), np.zeros(3)))
        naps.clear()
        w._batch()
        assert naps and set(naps) == {expect}, (fill, set(naps))


def test_control_ops_are_applied_by_the_worker_and_published() -> None:
    slot = _slot("pair-ctl")
    w = LearningWorker(capacity=100, publish_interval=10.0, summary_interval=0.0, slots=lambda: [slot])
    w.start()
    try:
        v0 = slot.published.version
        w.control(slot, "freeze")
        assert slot.published.frozen is True and slot.published.version == v0 + 1
        w.control(slot, "unfreeze")
        assert slot.published.frozen is False
        with pytest.raises(ValueError):
            w.control(slot, "explode")
    finally:
        w.stop()


def test_predict_never_sees_a_half_updated_model() -> None:
    """While the worker learns and publishes as fast as it can, every published model a reader
    grabs stays bit-identical for as long as the reader holds it."""
    slot = _slot("pair-race")
    w = LearningWorker(capacity=100_000, publish_interval=0.0, summary_interval=0.0, slots=lambda: [slot])
    rng = np.random.default_rng(1)
    w.start()
    stop = threading.Event()

    def feed() -> None:
        k = 0
        while not stop.is_set() and k < 4_000:
            t = k * 0.01
            state = np.concatenate([rng.uniform(-1, 1, 3), np.zeros(3)])
            w.push_command(slot, (t, k, state, np.zeros(3)))
            w.push_observe(slot, codec.observe(t + 0.1, (state[:3] * 0.8 + 0.05).tolist()))
            k += 1

    feeder = threading.Thread(target=feed)
    feeder.start()
    x = np.array([0.3, -0.2, 0.1, 0.0, 0.0, 0.0])
    checked = 0
    try:
        deadline = time.monotonic() + 1.5
        while time.monotonic() < deadline:
            pub = slot.published
            first = pub.comp.predict_state(x).delta_v.copy()
            for _ in range(3):
                time.sleep(0)  # let the worker run between the reads
                assert np.array_equal(pub.comp.predict_state(x).delta_v, first)
            checked += 1
    finally:
        stop.set()
        feeder.join()
        w.stop()
    assert checked > 10 and slot.published.version > 10 and slot.published.updates > 100


def test_server_records_every_message_sample_summary_and_event() -> None:
    from ffcomp.schemas.zconf import client_config
    from ffcomp.service.server import Server

    port = free_port()
    fleet = parse_fleet(FLEET.read_text().replace("summary_interval = 0.5", "summary_interval = 0.05"))
    rec = ListRecorder()
    # Server is a context manager: started on entry, stopped (learning finished, recorder closed) on exit
    with Server(fleet, client_config(connect=[], listen=[f"tcp/127.0.0.1:{port}"]), server_id="rec-test",
                recorder=rec) as server:
        assert server.session is not None
        with open_client(port) as s:
            _wait(lambda: list(s.liveliness().get("ffcomp/server/rec-test", timeout=1.0)) != [])
            for k in range(30):
                t = 100.0 + k * 0.01
                list(s.get("ffcomp/robot/conv-rec/predict", payload=codec.encode_predict_request(t, k, [0.5, 0.1, 0.2]),
                           timeout=5.0))
                if k >= 10:
                    s.put("ffcomp/robot/conv-rec/observe", codec.encode_observe(t, [0.4, 0.1, 0.1]))
            list(s.get("ffcomp/robot/conv-rec/predict", payload=b"junk", timeout=5.0))
            _wait(lambda: len(rec.of("sample", "conv-rec")) == 20)
            list(s.get("ffcomp/robot/conv-rec/admin/reset", timeout=5.0))
            _wait(lambda: len(rec.of("summary", "conv-rec")) >= 2)
    assert rec.closed
    assert len(rec.of("predict_request", "conv-rec")) == len(rec.of("predict_reply", "conv-rec")) == 30
    assert len(rec.of("observe", "conv-rec")) == 20
    assert [m["n"] for m in rec.of("sample", "conv-rec")] == list(range(1, 21))
    events = [(r, m["event"]) for k, r, m, _ in rec.records if k == "event"]
    assert events[0] == (None, "start") and (None, "config") in events and events[-1] == (None, "stop")
    assert ("conv-rec", "error") in events and ("conv-rec", "reset") in events
    reset = [m for m in rec.of("event", "conv-rec") if m["event"] == "reset"][0]
    assert reset["detail"]["n"] == 20
    for kind, _robot, msg, log_time_ns in rec.records:
        validate(kind, msg)  # every record satisfies its schema
        assert log_time_ns > 0
    stop_detail = rec.of("event", None)[-1]["detail"]
    assert stop_detail["predict_handler_us"]["count"] == 31
