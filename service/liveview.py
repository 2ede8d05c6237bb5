"""``ffcomp serve --foxglove [PORT]``: a live view for Foxglove through the SDK's WebSocket server.

Per robot, channel ``/live/<robot>`` (JSON): the learned samples' v_des, v_meas, Δv applied and
ε = v_meas − v_des, with the model's ``compensating`` flag and the do-no-harm guard's gain per
axis from its latest summary record, thinned to at most ``rate`` messages per second per robot;
and ``/server/events`` (JSON): the server's events as they are recorded. Off by default.

It sits in front of the server's Recorder and passes everything on unchanged; what it sends goes
to its own logging context, never into the MCAP logs. The SDK drops messages for slow clients
(its backlog), so the server is never held up by a viewer.
"""
from __future__ import annotations

import argparse
import json
import math
import time
from typing import Any

import foxglove

from ffcomp.service.hooks import Recorder
from ffcomp.service.recording.records import LearnedSample

DEFAULT_PORT = 8765
RATE = 20.0  # Hz per robot at most
SAMPLE_SCHEMA = {
    "type": "object", "title": "ffcomp.live_sample",
    "properties": {k: {"type": "array", "items": {"type": ["number", "null"]}}
                   for k in ("v_des", "v_meas", "delta_v", "error", "guard_gain")}
    | {"t": {"type": "number"}, "n": {"type": "integer"}, "compensating": {"type": ["boolean", "null"]}},
}
EVENT_SCHEMA = {"type": "object", "title": "ffcomp.event"}


def add_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--foxglove", type=int, nargs="?", const=DEFAULT_PORT, default=None, metavar="PORT",
                    help=f"serve a live view to Foxglove on ws://127.0.0.1:PORT (default port {DEFAULT_PORT}; "
                    "0 picks a free one); off unless given")


def _floats(v: Any) -> list[float | None]:
    """JSON numbers (NaN and ±Inf have none: null)."""
    return [x if math.isfinite(x) else None for x in map(float, v)]


class LiveView:
    """A Recorder that forwards to ``inner`` and streams the live view; ``port`` 0: any free port."""

    def __init__(self, inner: Recorder, port: int = DEFAULT_PORT, host: str = "127.0.0.1",
                 rate: float = RATE) -> None:
        self.inner = inner
        self.record_pair = inner.record_pair  # nothing of the view in requests and replies
        self.position = inner.position
        self.drain = inner.drain
        self._period_ns = int(1e9 / rate)
        self._context = foxglove.Context()
        self._server = foxglove.start_server(name="ffcomp", host=host, port=port, context=self._context)
        self.port = self._server.port
        self._events = foxglove.Channel("/server/events", schema=EVENT_SCHEMA, context=self._context)
        self._channels: dict[str, foxglove.Channel] = {}
        self._next_ns: dict[str, int] = {}  # robot -> when its next sample may be sent
        self._model: dict[str, tuple[bool | None, list[float | None] | None]] = {}  # compensating, guard gain
        self.sent = 0

    # ------------------------------------------------------------------------ Recorder
    def record(self, kind: str, robot: str | None, message: dict[str, Any] | bytes, log_time_ns: int) -> None:
        if kind == "summary" and robot is not None and isinstance(message, dict):
            guard = message.get("guard")
            gain = _floats(guard["gain"]) if isinstance(guard, dict) and "gain" in guard else None
            self._model[robot] = (message.get("compensating"), gain)
        elif kind == "event" and robot is None and isinstance(message, dict):
            self._send(self._events, message, log_time_ns)
        self.inner.record(kind, robot, message, log_time_ns)

    def record_samples(self, samples: list[LearnedSample], log_time_ns: int) -> None:
        """Each robot's first sample of every 1/rate s goes to its channel, then all to ``inner``."""
        now = time.monotonic_ns()
        for s in samples:
            if now >= self._next_ns.get(s.robot, 0):
                self._next_ns[s.robot] = now + self._period_ns
                self._sample(s, log_time_ns)
        self.inner.record_samples(samples, log_time_ns)

    def stats(self) -> dict[str, Any]:
        return {**self.inner.stats(), "live_view": {"port": self.port, "robots": len(self._channels),
                                                    "sent": self.sent}}

    def close(self) -> None:
        try:
            self._server.stop()
        finally:
            self.inner.close()

    # ------------------------------------------------------------------------ the view
    def _sample(self, s: LearnedSample, log_time_ns: int) -> None:
        robot = s.robot
        ch = self._channels.get(robot)
        if ch is None:
            ch = self._channels[robot] = foxglove.Channel(f"/live/{robot}", schema=SAMPLE_SCHEMA,
                                                          context=self._context)
        compensating, gain = self._model.get(robot, (None, None))
        axes = len(s.v_meas)
        self._send(ch, {"t": float(s.t_meas), "n": int(s.n), "v_des": _floats(s.state[:axes]),
                        "v_meas": _floats(s.v_meas), "delta_v": _floats(s.delta_v), "error": _floats(s.error),
                        "compensating": compensating, "guard_gain": gain}, log_time_ns)

    def _send(self, ch: foxglove.Channel, message: dict[str, Any], log_time_ns: int) -> None:
        try:
            ch.log(json.dumps(message, allow_nan=False, default=str).encode(), log_time=log_time_ns)
            self.sent += 1
        except (TypeError, ValueError, RuntimeError):  # a value JSON cannot hold: the view skips it
            pass
