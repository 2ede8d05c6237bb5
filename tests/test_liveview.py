"""The live view (``ffcomp serve --foxglove``): a WebSocket client speaking the Foxglove SDK's
protocol to the real SDK server sees the channels advertised and the messages arrive, thinned to
the view's rate, and everything still reaches the recorder behind it."""
from __future__ import annotations

import json
import struct
import time

import numpy as np
import pytest
from websockets.sync.client import connect

from conftest import free_port
from ffcomp.service.liveview import LiveView, add_arguments
from ffcomp.service.recording import McapRecorder
from ffcomp.service.recording.reader import LogSet
from ffcomp.service.recording.records import LearnedSample

SUBPROTOCOL = "foxglove.sdk.v1"


def _sample(robot: str, n: int) -> LearnedSample:
    state = np.array([0.5, 0.1 * n, -0.2, 0.0, 0.0, 0.0])
    v_meas = np.array([0.45, 0.1 * n, -0.25])
    return LearnedSample(robot, n, 0.01 * n, 0.01 * n + 0.1, n, state, np.array([0.01, 0.0, -0.02]), v_meas,
                         np.zeros(3), v_meas - state[:3], True)


def _text(ws, op: str, timeout: float = 5.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        left = deadline - time.monotonic()
        assert left > 0, f"no {op!r} message"
        msg = ws.recv(timeout=left)
        if isinstance(msg, str) and json.loads(msg)["op"] == op:
            return json.loads(msg)


def test_a_client_sees_channels_advertised_and_thinned_messages_arrive(tmp_path):
    rec = McapRecorder(tmp_path, flush_interval=0.01)
    view = LiveView(rec, port=free_port())
    try:
        with connect(f"ws://127.0.0.1:{view.port}", subprotocols=[SUBPROTOCOL], open_timeout=5) as ws:
            assert ws.subprotocol == SUBPROTOCOL
            assert _text(ws, "serverInfo")["name"] == "ffcomp"
            view.record("summary", "r1", {"v": 1, "robot": "r1", "compensating": True,
                                          "guard": {"gain": [1.0, 0.5, 0.0]}}, time.time_ns())
            view.record_samples([_sample("r1", 1)], time.time_ns())  # creates /live/r1
            advertised: dict[str, int] = {}
            deadline = time.monotonic() + 5
            while set(advertised) != {"/live/r1", "/server/events"}:
                assert time.monotonic() < deadline, advertised
                advertised |= {c["topic"]: c["id"] for c in _text(ws, "advertise")["channels"]}
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": 1, "channelId": advertised["/live/r1"]}, {"id": 2, "channelId": advertised["/server/events"]}]}))
            time.sleep(0.3)  # the subscription reaches the server
            sent, t0 = 0, time.monotonic()
            while time.monotonic() - t0 < 0.5:  # 400 samples/s for 0.5 s: at most ~11 pass the 20 Hz thinning
                sent += 1
                view.record_samples([_sample("r1", 1 + sent)], time.time_ns())
                time.sleep(0.0025)
            view.record("event", None, {"v": 1, "event": "stop", "message": "bye"}, time.time_ns())
            got: dict[int, list[dict]] = {1: [], 2: []}
            deadline = time.monotonic() + 5
            while not got[2]:
                assert time.monotonic() < deadline, got
                msg = ws.recv(timeout=max(0.01, deadline - time.monotonic()))
                if isinstance(msg, bytes) and msg[0] == 0x01:  # message data: opcode, subscription, log time, payload
                    sub, _log_time = struct.unpack_from("<IQ", msg, 1)
                    got[sub].append(json.loads(msg[13:]))
        live = got[1]
        assert 5 <= len(live) <= 13, len(live)
        m = live[-1]
        assert set(m) == {"t", "n", "v_des", "v_meas", "delta_v", "error", "compensating", "guard_gain"}
        assert m["compensating"] is True and m["guard_gain"] == [1.0, 0.5, 0.0] and len(m["v_des"]) == 3
        assert got[2] == [{"v": 1, "event": "stop", "message": "bye"}]
        assert view.stats()["live_view"]["robots"] == 1
    finally:
        view.close()
    kinds = [r.kind for r in LogSet.of([tmp_path]).records()]
    assert kinds.count("sample") == sent + 1 and kinds.count("summary") == 1 and kinds.count("event") == 1


def test_off_by_default_and_port_flag():
    import argparse

    ap = argparse.ArgumentParser()
    add_arguments(ap)
    assert ap.parse_args([]).foxglove is None
    assert ap.parse_args(["--foxglove"]).foxglove == 8765
    assert ap.parse_args(["--foxglove", "9001"]).foxglove == 9001
    with pytest.raises(SystemExit):
        ap.parse_args(["--foxglove", "x"])


def test_ffcomp_serve_streams_the_live_view_of_a_learning_robot(tmp_path):
    """A real `ffcomp serve --foxglove PORT` with a robot in a closed loop over Zenoh: its
    /live/<robot> channel is advertised and carries the learned samples and the guard's gain."""
    from conftest import open_client, start_server
    from test_crash_e2e import Loop, _fleet

    ws_port = free_port()
    srv = start_server(None, "--fleet", str(_fleet(tmp_path)), "--data", str(tmp_path / "data"),
                       "--foxglove", str(ws_port))
    try:
        session = open_client(srv.port)
        loop = Loop(session)
        with connect(f"ws://127.0.0.1:{ws_port}", subprotocols=[SUBPROTOCOL], open_timeout=10) as ws:
            _text(ws, "serverInfo")
            loop.run(150)  # 1.5 s at 100 Hz, two robots: samples, and summaries every 0.5 s
            advertised: dict[str, int] = {}
            deadline = time.monotonic() + 10
            while "/live/r1" not in advertised:
                assert time.monotonic() < deadline, advertised
                advertised |= {c["topic"]: c["id"] for c in _text(ws, "advertise")["channels"]}
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": advertised["/live/r1"]}]}))
            live: list[dict] = []
            deadline = time.monotonic() + 20
            while not any(m["guard_gain"] is not None for m in live):
                assert time.monotonic() < deadline, live[-3:]
                loop.run(5)
                try:
                    msg = ws.recv(timeout=0.05)
                except TimeoutError:
                    continue
                if isinstance(msg, bytes) and msg[0] == 0x01 and struct.unpack_from("<I", msg, 1)[0] == 7:
                    live.append(json.loads(msg[13:]))
        session.close()
    finally:
        srv.stop()
    assert loop.failures == 0
    m = live[-1]
    assert m["n"] > 0 and len(m["v_des"]) == len(m["v_meas"]) == len(m["guard_gain"]) == 3
    assert m["compensating"] in (True, False)
