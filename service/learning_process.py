"""The learning worker in a child process of its own (``server.learning = "process"``): the server's side.

In one process the predict callbacks share the interpreter lock with the learning worker, which
holds it for most of what a learned sample costs in Python (pairing, the learn call's wrapper,
publication); at the SSL load that delays predicts (docs/measurements.md, "Predict and learning in
one process"). Here the server's process keeps the Zenoh session, the predicts,
admission, recording and admin; the child (service/learning_child.py) runs the same
:class:`~ffcomp.service.worker.LearningWorker` on a mirror of the fleet and sends back every model it
publishes.

The two talk over a private socket pair (inherited by the child only, never on the network):
frames of a 4-byte big-endian length and a pickle of a list of messages, in order. Pickle is safe
here because both ends are this server and its own child.

* server → child: ``("install", robot, incarnation, compensator, n)`` (a robot created or a model put
  in place; the incarnation numbers it, so that what the child still sends of a robot removed
  since is dropped),
  ``("remove", robot)``, ``("c", robot, t, seq, state, delta_v)`` (a command answered; the state as a list),
  ``("o", robot, obs)`` (a measurement), ``("control", id, robot, op)``, ``("pairing", id, robot, "")``
  (its pairer's report, for admin info), ``("stop",)``;
* child → server: ``("ready",)`` (once, when it can learn), ``("img", robot, incarnation, image, paired, unpaired, dropped)``
  (a published model's predict image, service/predict_image.py: what predict reads),
  ``("pub", robot, incarnation, PublishedModel, paired, unpaired, dropped)`` (a published model whole, at most every
  second or so while it learns, after control ops and at the end; whole every time for learners
  without a predict image), ``("rec", method, args)``
  (what the worker gives its recorder: the server's recorder writes it, so the log is the same as
  with a learning thread), ``("ack", id, error, result)``, ``("stats", {...})``, ``("stopped",)``.

Commands and measurements wait in one FIFO until the sender thread passes them on (it is woken by
a measurement, as the learning thread is). The FIFO holds ``capacity`` work items; beyond that
new ones are dropped and counted on their robot (the child is then not even reading its socket;
its own queue drops the oldest, as the thread does).
"""
from __future__ import annotations

import logging
import pickle
import socket
import struct
import subprocess
import sys
import threading
import time
from collections import deque
from typing import Any

from ffcomp.schemas.errors import MessageError
from ffcomp.service.hooks import NullRecorder, Recorder
from ffcomp.service.predict_image import ImageModel
from ffcomp.service.recording.records import LearnedSample
from ffcomp.service.robot import Fleet, RobotSlot
from ffcomp.service.worker import apply_control

log = logging.getLogger("ffcomp.learning")

FRAME_HEAD = struct.Struct(">I")
SEND_EVERY = 0.05  # s: the sender passes commands on at least this often, measurement or not
_tuple_new = tuple.__new__
INSTALLS_PER_FRAME = 16  # restored models per frame at start (a large fleet's would make one huge frame)
CONTROL_TIMEOUT = 2.0  # s: an admin op waits this long for the child (well within a client's query timeout)
REPORT_TIMEOUT = 1.0  # s: admin info waits this long for the child's pairing report, then uses the last
START_TIMEOUT = 60.0  # s: the child's imports and compiled kernels (cached on disk after the first run)


def send_frame(sock: socket.socket, messages: list[tuple[Any, ...]]) -> None:
    body = pickle.dumps(messages, protocol=pickle.HIGHEST_PROTOCOL)
    sock.sendall(FRAME_HEAD.pack(len(body)) + body)


class FrameReader:
    """Reads the frames of one socket; ``read()`` is None at the end of the stream."""

    def __init__(self, sock: socket.socket) -> None:
        self._file = sock.makefile("rb", buffering=1 << 16)

    def read(self) -> list[tuple[Any, ...]] | None:
        head = self._file.read(FRAME_HEAD.size)
        if len(head) < FRAME_HEAD.size:
            return None
        (n,) = FRAME_HEAD.unpack(head)
        body = self._file.read(n)
        if len(body) < n:
            return None
        return pickle.loads(body)


class _Publications:
    """The child's publication budget as its last stats report gave it (Server.stats reads these)."""

    deferred = 0
    waiting = 0


class LearningProcess:
    """LearningWorker's interface to the server, the work done in a child process."""

    def __init__(self, *, fleet: Fleet, capacity: int, publish_interval: float, summary_interval: float,
                 recorder: Recorder | None = None, publish_budget: float = 0.0, summary_budget: float = 0.0) -> None:
        self.fleet = fleet
        self.capacity = capacity
        self.recorder: Recorder = recorder or NullRecorder()
        self._params = {"capacity": capacity, "publish_interval": publish_interval,
                        "summary_interval": summary_interval, "publish_budget": publish_budget,
                        "summary_budget": summary_budget}
        self.publications = _Publications()
        self._out: deque[tuple[Any, ...]] = deque()
        self._wake = threading.Event()
        self._stopping = False
        self._stopped = threading.Event()
        self._ready = threading.Event()
        self._acks: dict[int, list[Any]] = {}  # control id -> [Event, error, result]
        self._reports: dict[str, dict[str, Any]] = {}  # robot -> its latest pairing report
        self._incarnations: dict[str, int] = {}  # robot -> the number of its model in the child now
        self._next_incarnation = 0
        self._next_id = 0
        self._lock = threading.Lock()  # control ids and the acks table
        self._proc: subprocess.Popen[bytes] | None = None
        self._sock: socket.socket | None = None
        self._sender: threading.Thread | None = None
        self._receiver: threading.Thread | None = None
        self._child: dict[str, Any] = {"queued": 0, "processed": 0, "internal_errors": 0, "last_error": None,
                                       "dropped": 0}
        self._dropped_by_predict = 0  # written by the predict thread only
        self._dropped_by_observe = 0  # written by the observe thread only
        self.last_error: str | None = None
        self.child_exit: int | None = None
        self._cpu = {"send": 0.0, "receive": 0.0}  # CPU seconds of the two threads here, so far
        self.niceness = 0
        """added to the child's nice value before it starts its threads (``--background-nice``)"""

    # ------------------------------------------------------------------ producers (any thread)
    def push_command(self, slot: RobotSlot, cmd: tuple) -> None:
        """From predict: ``cmd`` = (t, seq, state, delta_v). No wake-up (see LearningWorker)."""
        if len(self._out) >= self.capacity or self._stopped.is_set():  # full, or no one to learn it
            slot.counters.dropped_by_predict += 1
            self._dropped_by_predict += 1
            return
        t, seq, state, delta_v = cmd
        self._out.append(("c", slot.robot, t, seq, state.tolist(), delta_v))

    def push_observe(self, slot: RobotSlot, obs: dict[str, Any]) -> None:
        if len(self._out) >= self.capacity or self._stopped.is_set():
            slot.counters.dropped_by_observe += 1
            self._dropped_by_observe += 1
            return
        self._out.append(("o", slot.robot, obs))
        self._wake.set()

    def _installed(self, slot: RobotSlot) -> None:  # Fleet.on_install: never dropped
        if self._stopped.is_set():  # no one to tell (and nothing would ever take it off the queue)
            return
        self._out.append(("install", slot.robot, self._incarnate(slot.robot), slot.working, slot.n))
        self._wake.set()

    def _removed(self, robot: str) -> None:  # Fleet.on_remove
        self._reports.pop(robot, None)
        self._incarnations.pop(robot, None)
        if self._stopped.is_set():
            return
        self._out.append(("remove", robot))
        self._wake.set()

    def _incarnate(self, robot: str) -> int:
        """A new number for this robot's model in the child: what the child sends of an earlier one
        (work it still had queued when the robot was removed) is not this robot's any more."""
        with self._lock:
            self._next_incarnation += 1
            self._incarnations[robot] = self._next_incarnation
            return self._next_incarnation

    def control(self, slot: RobotSlot, op: str, timeout: float = CONTROL_TIMEOUT) -> None:
        """Run ``op`` on the child's worker and wait until it is applied and its model is here."""
        if self._proc is None:  # not started (restore): the slot's own model is the model
            apply_control(slot, op, self.recorder)
            return
        if op == "publish" and not self.alive:  # the model last published is all there is (and it is here)
            return
        self._ask("control", slot.robot, op, timeout)

    def pairing_report(self, slot: RobotSlot, timeout: float = REPORT_TIMEOUT) -> dict[str, Any] | None:
        """RobotSlot.pairing_report of the robot's mirror in the child (its pairer is there); the
        slot's paired and unpaired counters are brought up to date with it. A child that is gone,
        or too busy to answer within ``timeout``: the report it gave last (admin info never fails
        for it)."""
        if self._proc is None:
            return None
        try:
            report = self._ask("pairing", slot.robot, "", timeout)
        except MessageError:
            return self._reports.get(slot.robot)
        self._reports[slot.robot] = report
        slot.counters.paired = report["paired"]
        slot.counters.unpaired = report["unpaired"]
        return report

    def _ask(self, kind: str, robot: str, op: str, timeout: float) -> Any:
        what = op or kind
        if not self.alive:
            raise MessageError("unavailable", f"the learning process is not running (exit code "
                               f"{self._proc.poll() if self._proc else None}): {what} cannot be done; predicts are "
                               f"answered from the models last published")
        with self._lock:
            self._next_id += 1
            cid = self._next_id
            waiter = self._acks[cid] = [threading.Event(), None, None]
        self._out.append((kind, cid, robot, op))
        self._wake.set()
        try:
            if not waiter[0].wait(timeout):
                raise MessageError("unavailable", f"the learning process did not do {what} within {timeout:g} s "
                                   f"(it is behind or stuck); try again")
        finally:
            with self._lock:
                self._acks.pop(cid, None)
        if waiter[1] is not None:
            raise MessageError("unavailable", f"the learning process could not do {what}: {waiter[1]}"[:300])
        return waiter[2]

    def queued(self) -> int:
        return len(self._out) + int(self._child["queued"])

    @property
    def dropped(self) -> int:
        return self._dropped_by_predict + self._dropped_by_observe + int(self._child["dropped"])

    @property
    def processed(self) -> int:
        return int(self._child["processed"])

    @property
    def internal_errors(self) -> int:
        return int(self._child["internal_errors"])

    def describe(self) -> dict[str, Any]:
        """Server.stats' view of where learning runs."""
        return {"mode": "process", "pid": self.pid, "alive": self.alive, "cpu_s": self._child.get("cpu_s"),
                # what passing work on and taking models back costs this process (its two threads)
                "send_cpu_s": round(self._cpu["send"], 3), "receive_cpu_s": round(self._cpu["receive"], 3)}

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        mine, theirs = socket.socketpair()
        self._proc = subprocess.Popen([sys.executable, "-m", "ffcomp.service.learning_child", str(theirs.fileno())],
                                      pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL)
        theirs.close()
        self._sock = mine
        recording = not isinstance(self.recorder, NullRecorder)
        hello = {"config": self.fleet.config, "recording": recording, "worker": self._params,
                 "log_level": logging.getLogger("ffcomp").getEffectiveLevel(), "niceness": self.niceness}
        # the robots already held (restored before serving) first, then whatever comes
        held = self.fleet.mirror(self._installed, self._removed)
        send_frame(mine, [("hello", hello)])
        for k in range(0, len(held), INSTALLS_PER_FRAME):
            send_frame(mine, [("install", s.robot, self._incarnate(s.robot), s.working, s.n)
                              for s in held[k:k + INSTALLS_PER_FRAME]])
        self._sender = threading.Thread(target=self._send_loop, name="ffcomp-learning-send", daemon=True)
        self._receiver = threading.Thread(target=self._receive_loop, name="ffcomp-learning-receive", daemon=True)
        self._sender.start()
        self._receiver.start()
        # Serve only once the child learns: started cold, it takes its imports' and kernels' time,
        # while the first robots' work would pile up unlearned.
        deadline = time.monotonic() + START_TIMEOUT
        while not self._ready.wait(0.1):
            if self._stopped.is_set() or time.monotonic() > deadline:
                code = self._proc.poll()
                if code is None:
                    self._proc.kill()
                    code = self._proc.wait(2.0)
                raise RuntimeError(f"the learning process did not start (exit code {code}; its log is above)")
        log.info("learning process %d started", self._proc.pid)

    def stop(self, timeout: float = 5.0) -> None:
        """Pass on what is queued, let the child finish it and publish, then end it."""
        if self._proc is None or self._stopping:
            return
        self._stopping = True
        self._out.append(("stop", timeout))
        self._wake.set()
        if not self._stopped.wait(timeout + 2.0):
            log.error("learning process %d did not stop within %.1f s: killed", self._proc.pid, timeout + 2.0)
        for t in (self._sender, self._receiver):
            if t is not None:
                t.join(1.0)
        try:
            self.child_exit = self._proc.wait(2.0)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self.child_exit = self._proc.wait(2.0)
        if self._sock is not None:
            self._sock.close()

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.poll() is None and not self._stopped.is_set()

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    # ------------------------------------------------------------------ the threads
    def _send_loop(self) -> None:
        out, sock = self._out, self._sock
        assert sock is not None
        while True:
            self._cpu["send"] = time.thread_time()
            self._wake.wait(SEND_EVERY)
            self._wake.clear()
            batch: list[tuple[Any, ...]] = []
            stop = False
            while out:
                m = out.popleft()
                batch.append(m)
                if m[0] == "stop":
                    stop = True
                    break
            if batch:
                try:
                    send_frame(sock, batch)
                except OSError as exc:  # the child is gone: the receiver reports it
                    log.debug("sending to the learning process: %s", exc)
                    return
                except Exception:  # a bug: learning cannot go on without what this thread sends
                    log.exception("sending to the learning process failed: ending it")
                    self._proc.kill()
                    return
            if stop:
                return

    def _receive_loop(self) -> None:
        assert self._sock is not None
        reader = FrameReader(self._sock)
        try:
            while True:
                try:
                    frame = reader.read()
                except (OSError, pickle.UnpicklingError, EOFError) as exc:
                    self.last_error = f"reading from the learning process: {type(exc).__name__}: {exc}"
                    frame = None
                if frame is None:
                    if not self._stopping:
                        log.error("the learning process ended unexpectedly: models are served as last published")
                    return
                for m in frame:
                    if self._handle(m):
                        return
                self._cpu["receive"] = time.thread_time()
        finally:
            self._stopped.set()
            with self._lock:
                if not self._stopping:
                    self.last_error = (f"the learning process ended unexpectedly (exit code {self._proc.poll()}); "
                                       f"predicts are answered from the models last published")
                    try:
                        self.recorder.record("event", None, {"v": 1, "event": "learning_ended", "message": self.last_error,
                                                             "detail": {"pid": self.pid}}, time.time_ns())
                    except Exception:
                        log.exception("recording the learning process's end failed")
                for waiter in self._acks.values():  # nothing will answer them now
                    waiter[1] = "the learning process ended"
                    waiter[0].set()

    def _handle(self, m: tuple[Any, ...]) -> bool:
        kind = m[0]
        if kind == "img" or kind == "pub":
            _, robot, incarnation, model, paired, unpaired, dropped = m
            slot = self.fleet.get(robot)
            if slot is None or incarnation != self._incarnations.get(robot):
                return False  # a model of a robot removed since (or of one this server gave up)
            if kind == "img":
                try:
                    model = ImageModel(model, slot.working)
                except Exception as exc:  # a bug: keep serving the model there is
                    self.last_error = f"predict image of {robot}: {type(exc).__name__}: {exc}"
                    log.exception("predict image of %s", robot)
                    return False
            else:
                slot.published = model  # snapshots, model records and admin info read this one
            if model.version >= slot.serving.version:
                slot.n = model.n
                slot.counters.paired = paired
                slot.counters.unpaired = unpaired
                slot.counters.dropped_by_learning = dropped
                slot.serving = model  # the one reference swap predict sees
                slot.last_publish = time.monotonic()
        elif kind == "rec":
            _, method, args = m
            if method == "record_samples":  # the recorder (and a live view in front of it) read fields by name
                args = ([_tuple_new(LearnedSample, s) for s in args[0]], args[1])
            elif args[0] == "summary":  # the predict side's counters are here, the pairer's there
                slot = self.fleet.get(args[1])
                if slot is not None:
                    child = args[2]["counters"]
                    args[2]["counters"] = {**slot.counters.as_dict(), "paired": child["paired"],
                                           "unpaired": child["unpaired"]}
            try:
                getattr(self.recorder, method)(*args)
            except Exception:
                log.exception("recording what the learning process sent failed")
        elif kind == "ack":
            _, cid, error, result = m
            with self._lock:
                waiter = self._acks.get(cid)
            if waiter is not None:
                waiter[1], waiter[2] = error, result
                waiter[0].set()
        elif kind == "stats":
            self._child = m[1]
            self.publications.deferred = m[1]["publications_deferred"]
            self.publications.waiting = m[1]["publications_waiting"]
            self.last_error = m[1]["last_error"] or self.last_error
        elif kind == "ready":
            self._ready.set()
        elif kind == "stopped":
            return True
        return False
