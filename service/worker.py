"""The learning worker: pairs measurements with commands and learns, off the query path.

One thread owns every robot's working model and command history. Producers (the predict and
observe handlers) append work items to ONE bounded FIFO shared by all robots:

* ``CommandItem`` (pushed by predict: what was answered, to be remembered for pairing), and
* ``ObserveItem`` (pushed by the observe subscriber).

When the FIFO is full the producer drops the OLDEST item and counts it on that item's robot
(stale work is the least useful; predict never waits). Control operations (reset, freeze,
unfreeze, publish) go through a separate small queue that is never dropped and is served first.

After each batch the worker publishes a fresh copy of every robot it changed if its last
publication is older than ``publish_interval`` (and, when idle, as soon as that interval has
passed), so predict reads a model at most ``publish_interval`` (+ one batch) old, as long as the
robots learning need no more than ``publish_budget`` publications per second; beyond that the
robots unpublished longest go first (service/pacing.py). Summary records are spread over the
summary interval, at most ``summary_budget`` per second, not written for every robot at once.
"""
from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, NamedTuple

import numpy as np

from ffcomp.service.hooks import NullRecorder, Recorder
from ffcomp.service.pacing import PublicationBudget, SummaryRounds
from ffcomp.service.pairing import Command
from ffcomp.service.recording.records import LearnedSample
from ffcomp.service.robot import RobotSlot

log = logging.getLogger("ffcomp.worker")

BATCH = 256  # items per batch between control-op / publication checks
YIELD_AFTER = 0.0002  # s: the longest run of items between two explicit GIL yields
BEHIND_REST = 4.0
"""behind (the queue over half full), the worker rests this many times as long as it worked between
two yields: it then takes at most about a fifth of the GIL, and the predicts get the rest"""
_tuple_new = tuple.__new__


class CommandItem(NamedTuple):
    """Queued by predict: what was answered, to be remembered for pairing. ``delta_v`` may be the
    Python floats the reply held (converted when the command is learned)."""

    slot: RobotSlot
    t: float
    seq: int
    state: np.ndarray
    delta_v: tuple[float, ...] | np.ndarray


class ObserveItem(NamedTuple):
    """Queued by the observe subscriber: one robot's decoded measurement."""

    slot: RobotSlot
    obs: dict[str, Any]


@dataclass
class ControlOp:
    slot: RobotSlot
    op: str  # reset | freeze | unfreeze | publish
    done: threading.Event = field(default_factory=threading.Event)
    error: BaseException | None = None


class LearningWorker:
    def __init__(self, *, capacity: int, publish_interval: float, summary_interval: float,
                 recorder: Recorder | None = None, slots: Callable[[], list[RobotSlot]] = list,
                 publish_budget: float = 0.0, summary_budget: float = 0.0) -> None:
        self.capacity = capacity
        self.publications: PublicationBudget[RobotSlot] = PublicationBudget(publish_budget, publish_interval)
        self.summary_budget = summary_budget
        self.summary_interval = summary_interval
        self.recorder: Recorder = recorder or NullRecorder()
        self._recording = not isinstance(self.recorder, NullRecorder)
        self._record_samples = self.recorder.record_samples  # the samples' values as they are, a batch per call
        self._learned: list[LearnedSample] = []  # this batch's samples, recorded when it ends
        self._slots = slots
        # maxlen: an append to a full queue drops its oldest item in the same atomic step, so two
        # producer threads (predict, observe) can never take it past its capacity
        self._queue: deque[CommandItem | ObserveItem] = deque(maxlen=capacity)
        self._control: deque[ControlOp] = deque()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="ffcomp-learning", daemon=True)
        self._dropped_by_predict = 0  # written by the predict thread only
        self._dropped_by_observe = 0  # written by the observe thread only
        self.processed = 0
        self.internal_errors = 0
        self.last_error: str | None = None
        self._drops_reported = 0
        self._last_drop_event = 0.0

    # ------------------------------------------------------------------ producers (any thread)
    def push_command(self, slot: RobotSlot, cmd: tuple) -> None:
        """From predict: ``cmd`` = (t, seq, state, delta_v), the fields of a CommandItem (cheaper than
        building the pairing's Command here).

        No wake-up: a command needs no work until a measurement arrives."""
        q = self._queue
        if len(q) >= self.capacity:
            self._count_drop(by_predict=True)
        q.append(CommandItem(slot, *cmd))

    def push_observe(self, slot: RobotSlot, obs: dict[str, Any]) -> None:
        q = self._queue
        if len(q) >= self.capacity:
            self._count_drop(by_predict=False)
        q.append(ObserveItem(slot, obs))
        self._wake.set()

    def _count_drop(self, *, by_predict: bool) -> None:
        # The append that follows drops the oldest item (maxlen). The count goes on that item's
        # robot, in a field that only this producer thread writes (so no increment is lost between
        # the predict and observe threads). Should the worker take an item in between, one drop is
        # counted that did not happen: the count errs high, the bound holds.
        try:
            victim = self._queue[0].slot
        except IndexError:  # the worker emptied it meanwhile: nothing will be dropped
            return
        if by_predict:
            victim.counters.dropped_by_predict += 1
            self._dropped_by_predict += 1
        else:
            victim.counters.dropped_by_observe += 1
            self._dropped_by_observe += 1

    @property
    def dropped(self) -> int:
        return self._dropped_by_predict + self._dropped_by_observe

    def control(self, slot: RobotSlot, op: str, timeout: float = 5.0) -> None:
        """Run ``op`` on the worker thread and wait until it is applied and published."""
        if not self._thread.is_alive():  # not started (tests, restore) or stopped: apply here
            self._apply(ControlOp(slot, op))
            return
        c = ControlOp(slot, op)
        self._control.append(c)
        self._wake.set()
        if not c.done.wait(timeout):
            raise TimeoutError(f"learning worker did not apply {op} within {timeout} s")
        if c.error is not None:
            raise c.error

    def describe(self) -> dict[str, Any]:
        """Server.stats' view of where learning runs."""
        return {"mode": "thread", "pid": None, "alive": self.alive, "cpu_s": None}

    def pairing_report(self, slot: RobotSlot) -> None:
        """None: the slot's own pairer is the one that learns (LearningProcess answers otherwise)."""
        return None

    def queued(self) -> int:
        return len(self._queue)

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        """Finish the queued work (bounded by ``timeout``), publish, and stop the thread."""
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout)

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    # ------------------------------------------------------------------ the thread
    def _run(self) -> None:
        summaries = SummaryRounds(self.summary_interval, self._slots, time.monotonic(), self.summary_budget) \
            if self._recording and self.summary_interval > 0 else None
        while True:
            stopping = self._stop.is_set()
            while self._control:
                self._apply(self._control.popleft())
            touched = self._batch()
            now = time.monotonic()
            for slot in self.publications.due(touched, now):
                slot.publish()
            if summaries is not None:
                self._record_summaries(summaries.due(now))
            self._report_drops(now)
            if stopping and not self._queue:
                break
            if not self._queue and not self._control:
                self._wake.clear()
                if self._queue or self._control or self._stop.is_set():
                    continue
                timeout = self._idle_timeout(now, summaries)
                self._wake.wait(timeout)
        for slot in self._slots():
            if slot.dirty:
                slot.publish()
        while self._control:  # answer late control ops so that no caller waits for nothing
            self._apply(self._control.popleft())

    def _idle_timeout(self, now: float, summaries: SummaryRounds[RobotSlot] | None) -> float:
        timeout = 0.5
        if summaries is not None:
            timeout = min(timeout, max(0.0, summaries.next_due() - now))
        # every robot that learned went through the budget after its batch: those still
        # unpublished wait in it, and are published as soon as their interval and the budget allow
        for slot in self.publications.due((), now):
            slot.publish()
        due = self.publications.next_due(now)
        if due is not None:
            timeout = min(timeout, max(0.0, due - now))
        return timeout

    def _batch(self) -> set[RobotSlot]:
        q = self._queue
        touched: set[RobotSlot] = set()
        clock = time.perf_counter
        last_yield = clock()
        # Behind (more work comes in than this thread can do): the predicts come first. The queue
        # drops (and counts) what the worker cannot learn.
        rest = BEHIND_REST * YIELD_AFTER if len(q) > self.capacity // 2 else 0.0
        for _ in range(BATCH):
            try:
                item = q.popleft()
            except IndexError:
                break
            slot = item.slot
            try:
                if type(item) is CommandItem:
                    # observes that came early, now paired
                    for cmd, obs in slot.pairer.command(item.t, item.seq, item.state, item.delta_v):
                        self._learn(slot, cmd, obs)
                        touched.add(slot)
                    slot.counters.unpaired = slot.pairer.unpaired  # a command can expire held/deferred ones
                else:
                    cmd = slot.pairer.observe(item.obs)
                    slot.counters.unpaired = slot.pairer.unpaired
                    if cmd is not None:
                        self._learn(slot, cmd, item.obs)
                        touched.add(slot)
                if slot.pairer.events:
                    self._pairing_events(slot)
            except Exception as exc:  # a bug must not kill learning for every robot
                self.internal_errors += 1
                self.last_error = f"{type(exc).__name__}: {exc}"
                log.exception("learning failed for robot %s", slot.robot)
            self.processed += 1
            # A learned sample releases the GIL for most of its time (its compiled step is nogil),
            # so a predict waiting for the GIL gets it then. Between those, yield explicitly, but
            # not after every item: each yield is a GIL hand-over, dearer the busier the machine.
            now = clock()
            if now - last_yield >= YIELD_AFTER:
                time.sleep(rest)
                last_yield = clock()
        if self._learned:
            # one call per batch: on this thread, busy with the learners' kernels in between, each
            # call costs more than its share of a batched one
            samples, self._learned = self._learned, []
            try:
                self._record_samples(samples, time.time_ns())
            except Exception as exc:  # a recorder bug must not stop learning
                self.internal_errors += 1
                self.last_error = f"recording samples: {type(exc).__name__}: {exc}"
                log.exception("recording %d samples failed", len(samples))
        return touched

    def _learn(self, slot: RobotSlot, cmd: Command, obs: dict[str, Any]) -> None:
        """Learn one pair (service/pairer.py); cmd.delta_v is the Δv the robot really received."""
        v_meas = np.array(obs["v_meas"], dtype=np.float64)
        delta_v = cmd.delta_v
        if type(delta_v) is tuple:  # predict pushes the Python floats it answered (see Server._predict)
            delta_v = np.array(delta_v, dtype=np.float64)
        res = slot.working.learn(cmd.state, delta_v, v_meas)
        slot.n += 1
        slot.counters.paired += 1
        slot.dirty = True
        if res.restored:  # the model had gone non-finite: learn() put it back to its last good state
            message = f"the model of {slot.robot} predicted a non-finite Δv: restored to its last good state"
            log.warning(message)
            self.recorder.record("event", slot.robot, {"v": 1, "event": "restored", "message": message,
                                                       "detail": {"n": slot.n}}, time.time_ns())
        if self._recording:  # the arrays are fresh per sample: the recorder may keep them as they are
            # tuple.__new__: the same LearnedSample without its Python-level constructor (one per sample)
            self._learned.append(_tuple_new(LearnedSample, (slot.robot, slot.n, cmd.t, obs["t"], cmd.seq, cmd.state,
                                                            delta_v, v_meas, res.label, res.error, res.learned)))

    def _pairing_events(self, slot: RobotSlot) -> None:
        events, slot.pairer.events = slot.pairer.events, []
        for event, message, detail in events:
            log.warning("robot %s: %s", slot.robot, message)
            self.recorder.record("event", slot.robot, {"v": 1, "event": event, "message": message,
                                                       "detail": {"n": slot.n, **detail}}, time.time_ns())

    def _apply(self, c: ControlOp) -> None:
        try:
            apply_control(c.slot, c.op, self.recorder)
        except BaseException as exc:
            c.error = exc
        finally:
            c.done.set()

    def _record_summaries(self, slots: list[RobotSlot]) -> None:
        now_ns = time.time_ns()
        for slot in slots:
            try:
                self.recorder.record("summary", slot.robot, slot.summary_message(), now_ns)
            except Exception:
                log.exception("summary of %s failed", slot.robot)

    def _report_drops(self, now: float) -> None:
        # at most one "drop" event per second, with the number dropped since the last one
        if self.dropped != self._drops_reported and now - self._last_drop_event >= 1.0:
            n = self.dropped - self._drops_reported
            self._drops_reported = self.dropped
            self._last_drop_event = now
            log.warning("learning queue full: dropped %d oldest work items", n)
            self.recorder.record("event", None, {
                "v": 1, "event": "drop", "message": f"learning queue full: dropped {n} oldest work items",
                "detail": {"dropped": n, "dropped_total": self.dropped, "capacity": self.capacity},
            }, time.time_ns())


def apply_control(slot: RobotSlot, op: str, recorder: Recorder) -> None:
    """Apply a control op (reset | freeze | unfreeze | publish) to the slot's working model, publish
    it, and record the op. Called where the model learns (the learning thread, or before it runs)."""
    comp = slot.working
    if op == "reset":
        comp.reset()
    elif op == "freeze":
        comp.freeze()
    elif op == "unfreeze":
        comp.unfreeze()
    elif op != "publish":
        raise ValueError(f"unknown control op {op!r}")
    slot.publish()
    if op != "publish":
        # Recorded here, where the model learns, so that detail.n is exactly the sample index at
        # which the op took effect (replay applies it between samples n and n+1).
        recorder.record("event", slot.robot, {"v": 1, "event": op, "message": f"{op} {slot.robot}",
                                              "detail": {"n": slot.n}}, time.time_ns())
