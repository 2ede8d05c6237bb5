"""The learning process itself (``server.learning = "process"``): ``python -m ffcomp.service.learning_child FD``.

Started by the server (service/learning_process.py) with one end of a private socket pair as FD.
It holds a mirror of the server's fleet, each robot's working model, history and pairer, and runs
the :class:`~ffcomp.service.worker.LearningWorker` on them exactly as the server's learning thread
would; what the worker publishes, records or reports goes back over the socket. It ends when the
server says stop, or when the socket closes (the server is gone).
"""
from __future__ import annotations

import logging
import os
import socket
import sys
import threading
import time
from collections import deque
from typing import Any

import numpy as np

from ffcomp.service.hooks import NullRecorder
from ffcomp.service.learning_process import SEND_EVERY, FrameReader, send_frame
from ffcomp.service.predict_image import image_of
from ffcomp.service.recording.records import LearnedSample
from ffcomp.service.robot import PublishedModel, RobotSlot
from ffcomp.service.worker import LearningWorker

log = logging.getLogger("ffcomp.learning.child")

STATS_EVERY = 0.5  # s between the worker's counters sent to the server
MESSAGES_PER_FRAME = 64
FULL_EVERY = 1.0  # s: a robot's model goes whole to the server at most this often while it learns


class _Outbox:
    """What goes back to the server, in order; a thread of its own sends it."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.q: deque[tuple[Any, ...]] = deque()
        self.wake = threading.Event()
        self.closed = False

    def put(self, m: tuple[Any, ...], wake: bool = True) -> None:
        self.q.append(m)
        if wake:
            self.wake.set()

    def flush(self) -> bool:
        """Send what is queued, in frames of at most MESSAGES_PER_FRAME (at the end, every robot's
        model goes whole: one frame of them all could be hundreds of MB)."""
        while self.q:
            batch = []
            while self.q and len(batch) < MESSAGES_PER_FRAME:
                batch.append(self.q.popleft())
            try:
                send_frame(self.sock, batch)
            except OSError:
                self.closed = True
                return False
        return True


class _ForwardingRecorder:
    """The worker's recorder: every call is written by the server's recorder (not a NullRecorder:
    the worker records only when its recorder is not one)."""

    def __init__(self, outbox: _Outbox) -> None:
        self._outbox = outbox

    def record_pair(self, kinds: tuple[str, str], robot: str | None, request: bytes, reply: bytes,
                    log_time_ns: int) -> None:
        self.record(kinds[0], robot, request, log_time_ns)
        self.record(kinds[1], robot, reply, log_time_ns)

    def position(self) -> dict[str, Any]:  # the server's recorder knows; the worker never asks
        return {"file": None, "log_time_ns": 0}

    def drain(self, timeout: float = 5.0) -> bool:
        return True

    def stats(self) -> dict[str, Any]:
        return {"enabled": True, "forwarded": True}

    def close(self) -> None:
        pass

    def record(self, kind: str, robot: str | None, message: dict[str, Any] | bytes, log_time_ns: int) -> None:
        self._outbox.put(("rec", "record", (kind, robot, message, log_time_ns)), wake=False)

    def record_samples(self, samples: list[LearnedSample], log_time_ns: int) -> None:
        # the arrays as lists of floats: unpickled in the server's process, arrays cost far more
        # (and the recorder encodes lists as they are: records.encode_sample)
        plain = [(s.robot, s.n, s.t_cmd, s.t_meas, s.seq, s.state.tolist(), s.delta_v.tolist(), s.v_meas.tolist(),
                  s.label.tolist(), s.error.tolist(), s.learned) for s in samples]
        self._outbox.put(("rec", "record_samples", (plain, log_time_ns)), wake=False)


class _ChildSlot(RobotSlot):
    """A robot of the mirror: every model it publishes goes to the server, as a predict image
    (service/predict_image.py) when it has one, and whole at most every FULL_EVERY (for the
    server's snapshots, model records and admin info), on control ops and at the end."""

    outbox: _Outbox
    incarnation = 0  # the server's number for this model of the robot (LearningProcess._incarnate)
    full_version = 0  # the version last sent whole
    full_sent = -1e9  # time.monotonic() then

    def publish(self) -> PublishedModel:
        pub = super().publish()
        image = image_of(pub)
        if image is None:
            self.send_full()
        else:
            self.outbox.put(("img", self.robot, self.incarnation, image, *self._counts()))
        return pub

    def send_full(self) -> None:
        pub = self.published
        self.full_version, self.full_sent = pub.version, time.monotonic()
        self.outbox.put(("pub", self.robot, self.incarnation, pub, *self._counts()))

    def _counts(self) -> tuple[int, int, int]:
        c = self.counters  # dropped: by this process's own queue (the server counts its own)
        return c.paired, c.unpaired, c.dropped_by_predict + c.dropped_by_observe

    def full_due(self, now: float) -> bool:
        return self.published.version != self.full_version and now - self.full_sent >= FULL_EVERY


class LearningChild:
    def __init__(self, sock: socket.socket, hello: dict[str, Any]) -> None:
        self.config = hello["config"]
        self.outbox = _Outbox(sock)
        recorder = _ForwardingRecorder(self.outbox) if hello["recording"] else NullRecorder()
        self.slots: dict[str, _ChildSlot] = {}
        self.ignored = 0  # work for a robot the server has not installed (never expected)
        self.worker = LearningWorker(recorder=recorder, slots=lambda: list(self.slots.values()), **hello["worker"])
        self._stop = threading.Event()
        self._sender = threading.Thread(target=self._send_loop, name="ffcomp-learning-out", daemon=True)

    def install(self, robot: str, incarnation: int, comp: Any, n: int) -> None:
        slot = _ChildSlot(robot, self.config.class_for(robot), working=comp, n=n)
        slot.outbox = self.outbox
        slot.incarnation = incarnation
        self.slots[robot] = slot

    def run(self, reader: FrameReader) -> int:
        _warm_up(self.config)
        self.worker.start()
        self._sender.start()
        self.outbox.put(("ready",))
        stop_timeout = None
        while stop_timeout is None:
            frame = reader.read()
            if frame is None:  # the server is gone: nothing to answer to
                stop_timeout = 1.0
                break
            for m in frame:
                stop_timeout = self._handle(m)
                if stop_timeout is not None:
                    break
        self.worker.stop(stop_timeout)  # finishes the queue and publishes every changed model
        self._stop.set()
        self._sender.join(stop_timeout + 1.0)
        for slot in list(self.slots.values()):  # the server's shutdown snapshots are of these
            if slot.published.version != slot.full_version:
                slot.send_full()
        self.outbox.put(("stats", self._stats()))
        self.outbox.put(("stopped",))
        self.outbox.flush()
        return 0

    def _handle(self, m: tuple[Any, ...]) -> float | None:
        kind = m[0]
        if kind == "c":
            slot = self.slots.get(m[1])
            if slot is None:
                self.ignored += 1
            else:  # the state comes as a list (cheaper on the server's side than an array)
                self.worker.push_command(slot, (m[2], m[3], np.array(m[4], dtype=np.float64), m[5]))
        elif kind == "o":
            slot = self.slots.get(m[1])
            if slot is None:
                self.ignored += 1
            else:
                self.worker.push_observe(slot, m[2])
        elif kind == "install":
            self.install(*m[1:])
        elif kind == "remove":
            self.slots.pop(m[1], None)
        elif kind in ("control", "pairing"):
            _, cid, robot, op = m
            slot = self.slots.get(robot)
            error = result = None
            try:
                if slot is None:
                    raise KeyError(f"robot {robot} is not held by the learning process")
                if kind == "control":
                    self.worker.control(slot, op)
                    slot.send_full()  # the server's admin answers from it next
                else:  # read from this thread, as a server's admin thread reads it in one process
                    result = slot.pairing_report()
            except Exception as exc:
                error = f"{type(exc).__name__}: {exc}"
            self.outbox.put(("ack", cid, error, result))  # after the publication a control op made
        elif kind == "stop":
            return float(m[1])
        return None

    def _stats(self) -> dict[str, Any]:
        w = self.worker
        return {"queued": w.queued(), "processed": w.processed, "internal_errors": w.internal_errors,
                "last_error": w.last_error, "dropped": w.dropped, "ignored": self.ignored,
                "publications_deferred": w.publications.deferred, "publications_waiting": w.publications.waiting,
                "cpu_s": round(time.process_time(), 3)}

    def _send_loop(self) -> None:
        next_stats = time.monotonic()
        while not self._stop.is_set() and not self.outbox.closed:
            self.outbox.wake.wait(SEND_EVERY)
            self.outbox.wake.clear()
            now = time.monotonic()
            if now >= next_stats:
                self.outbox.put(("stats", self._stats()), wake=False)
                next_stats = now + STATS_EVERY
                for slot in list(self.slots.values()):
                    if slot.full_due(now):
                        slot.send_full()
            self.outbox.flush()


def _warm_up(config: Any) -> None:
    """Load every class's compiled kernels now, as the server does (Fleet.warm_up)."""
    from ffcomp.service.robot import Fleet

    Fleet(config).warm_up()


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    sock = socket.socket(fileno=int(args[0]))
    reader = FrameReader(sock)
    first = reader.read()
    if not first or first[0][0] != "hello":
        print("ffcomp learning process: no hello from the server", file=sys.stderr)
        return 2
    hello = first[0][1]  # the robots held already follow, in frames of their own
    logging.basicConfig(level=hello["log_level"], format="%(asctime)s %(levelname)s %(name)s[learning]: %(message)s")
    if hello["niceness"] > 0:
        _lower_priority(hello["niceness"])
    return LearningChild(sock, hello).run(reader)


def _lower_priority(niceness: int) -> None:
    """Add ``niceness`` to every thread of this process (Linux: a nice value is per thread; the
    threads started from here on inherit it, those that imports started, e.g. numpy's BLAS pool,
    need it set)."""
    if not sys.platform.startswith("linux"):
        try:
            os.nice(niceness)
        except (OSError, AttributeError) as exc:
            log.warning("cannot lower the learning process's priority: %s", exc)
        return
    for tid in os.listdir("/proc/self/task"):
        try:
            nice = min(19, os.getpriority(os.PRIO_PROCESS, int(tid)) + niceness)
            os.setpriority(os.PRIO_PROCESS, int(tid), nice)
        except OSError as exc:  # e.g. a seccomp profile that forbids it: learn anyway
            log.warning("cannot lower the priority of the learning process's thread %s: %s", tid, exc)


if __name__ == "__main__":
    sys.exit(main())
