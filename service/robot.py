"""One robot on the server: its class, its models (working and published), history and counters.

Threads and ownership (the GIL makes single-attribute reads and writes atomic, nothing more):

* the learning worker is the ONLY writer of ``working`` (the compensator that learns), of
  ``history`` (the robot's CommandHistory), of ``n`` and of ``published``;
* predict reads ``published``, one attribute read that yields an immutable
  :class:`PublishedModel`; the worker replaces it by a fresh private copy of ``working`` after a
  batch (at most every ``publish_interval``). A reader therefore sees either the old or the new
  model, complete, and never waits: no lock is shared between predict and learning;
* each counter has exactly one writing thread (see :class:`Counters`).
"""
from __future__ import annotations

import sys
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from ffcomp.schemas.codec import encode_json
from ffcomp.schemas.errors import MessageError
from ffcomp.service.compensator import Compensator
from ffcomp.service.config import INPUT_LIMIT_FACTOR, RobotClass
from ffcomp.service.errors import ConfigError
from ffcomp.service.pairer import Pairer
from ffcomp.service.pairing import CommandHistory


@dataclass(frozen=True, slots=True)
class PublishedModel:
    """An immutable view of a robot's model; nothing mutates ``comp`` after publication."""

    comp: Compensator
    n: int
    """per-robot index of the last paired sample included (0: none)"""
    updates: int
    """learner updates applied"""
    model_size: int
    frozen: bool
    taken_ns: int
    """wall time (time.time_ns) when the copy was taken"""
    version: int
    learner_summary: dict[str, Any]
    """Learner.summary() as JSON values, as of at most SUMMARY_REFRESH ago (model_size itself is exact)"""
    fleet_entry: dict[str, Any]
    """this robot's FleetListing entry (never mutated)"""
    fleet_json: bytes
    """fleet_entry as JSON: a listing joins these, so it costs no learner work on the query path"""

    def predict_lists(self, state: np.ndarray) -> tuple[list[float], list[float], bool]:
        """What predict answers with this model (Compensator.predict_lists)."""
        return self.comp.predict_lists(state)


def private_copy(comp: Compensator) -> Compensator:
    """A copy that shares nothing mutable with ``comp`` (Compensator.copy)."""
    return comp.copy()


SUMMARY_REFRESH = 5.0  # s: how old the learner part of a summary record may be


class Counters:
    """Per-robot counters; every field has one writing thread (named in the comment)."""

    __slots__ = ("predicts", "predict_errors", "observes", "observe_errors", "admin_errors",
                 "paired", "unpaired", "dropped_by_predict", "dropped_by_observe", "dropped_by_learning")

    def __init__(self) -> None:
        self.predicts = 0  # predict thread
        self.predict_errors = 0  # predict thread
        self.observes = 0  # observe thread
        self.observe_errors = 0  # observe thread
        self.admin_errors = 0  # admin thread
        self.paired = 0  # worker
        self.unpaired = 0  # worker
        self.dropped_by_predict = 0  # predict thread (its push found the queue full)
        self.dropped_by_observe = 0  # observe thread
        self.dropped_by_learning = 0  # a learning process's own queue (its receive thread reports them)

    def as_dict(self) -> dict[str, int]:
        return {
            "predicts": self.predicts,
            "observes": self.observes,
            "paired": self.paired,
            "unpaired": self.unpaired,
            "dropped": self.dropped_by_predict + self.dropped_by_observe + self.dropped_by_learning,
            "errors": self.predict_errors + self.observe_errors + self.admin_errors,
        }


class RobotSlot:
    def __init__(self, robot: str, cls: RobotClass, working: Compensator | None = None, n: int = 0) -> None:
        self.robot = robot
        self.cls = cls
        s = cls.settings
        self.n_axes = s.n_axes
        self.working = working if working is not None else cls.make_compensator()
        self.pairer = Pairer(tau=cls.tau, tolerance=cls.tolerance, capacity=cls.history, n_axes=s.n_axes,
                             tau_auto=cls.tau_auto)
        self.n = n
        self.counters = Counters()
        self.last_contact = time.monotonic()  # predict and observe threads: the latest write wins
        self.dirty = False
        self.last_publish = 0.0  # time.monotonic() of the last publication
        self._version = 0
        self._model_size = 0
        self._learner_summary: dict[str, Any] = {}
        self._summary_time = -1e9
        self.published: PublishedModel = self._snapshot()
        self.serving: Any = self.published
        """what predict reads: the published model, or (learning in another process) the newer of it
        and the latest predict image (service/predict_image.py); n, model_size, frozen, version,
        predict_lists(state)"""

    @property
    def history(self) -> CommandHistory:
        return self.pairer.history

    # ------------------------------------------------------------------ predict side (any thread)
    def state_from(self, req: dict[str, Any]) -> np.ndarray:
        return state_from(self.cls, self.robot, req)

    def check_observe(self, obs: dict[str, Any]) -> None:
        check_observe(self.cls, self.robot, obs)

    # ------------------------------------------------------------------ worker side
    def _snapshot(self) -> PublishedModel:
        comp = private_copy(self.working)
        now = time.monotonic()
        self._model_size = comp.learner.model_size  # cheap, exact at every publication
        # Learner.summary() is costly (LWPR walks every RF): the copy kept for the summary records
        # is refreshed at most every SUMMARY_REFRESH s, and always while the model is small (when
        # it changes fastest): every 0.5 s for every robot, it took interpreter time in bursts
        # that predict had to wait behind.
        if now - self._summary_time >= SUMMARY_REFRESH or self._model_size < 8 or comp.learner_samples < 2:
            # kept (never mutated) for summary_message, as JSON values: converted once, not per record
            self._learner_summary = jsonable(comp.learner.summary())
            self._summary_time = now
        self._version += 1
        # Built here, on the learning thread: at 1000 robots a listing that called summary() per
        # robot held the GIL for ~0.4 s per query (bench/fleet_listing.py), stalling predicts.
        entry = {
            "robot": self.robot, "class": self.cls.name, "learner": self.cls.learner, "samples": self.n,
            "model_size": self._model_size, "frozen": comp.frozen, "error_rms": finite_floats(comp.error_rms),
        }
        return PublishedModel(comp=comp, n=self.n, updates=comp.learner_samples, model_size=self._model_size,
                              frozen=comp.frozen, taken_ns=time.time_ns(), version=self._version,
                              learner_summary=self._learner_summary, fleet_entry=entry,
                              fleet_json=encode_json(entry))

    def publish(self) -> PublishedModel:
        """Worker only: replace the published model by a fresh copy of the working one."""
        pub = self._snapshot()
        self.published = pub  # the one reference swap readers see
        self.serving = pub
        self.dirty = False
        self.last_publish = time.monotonic()
        return pub

    # ------------------------------------------------------------------ reports (any thread)
    def summary_message(self) -> dict[str, Any]:
        """The periodic "summary" record, from the published model.

        The learner part is the one kept at publication (at most SUMMARY_REFRESH old): a fresh
        Learner.summary() is costly for LWPR (it walks every RF), which made these records a large
        part of what recording cost the server. The rest is read from the compensator directly."""
        pub = self.published
        comp = pub.comp
        return {
            "v": 1, "robot": self.robot, "samples": pub.n, "updates": pub.updates,
            "model_size": pub.model_size, "frozen": pub.frozen,
            "compensating": comp.trained, "error_rms": finite_floats(comp.error_rms),
            "counters": self.counters.as_dict(), "learner_summary": pub.learner_summary,
            **_guard_fields(comp),
        }

    def pairing_report(self) -> dict[str, Any]:
        """The pairer's side of info: the delay estimate, the pairing counts, paired and unpaired."""
        p = self.pairer
        return {"delay": jsonable(p.summary()), "pairing": {**p.counts.as_dict(), "held": p.held, "waiting_tau": p.deferred},
                "paired": self.counters.paired, "unpaired": self.counters.unpaired}

    def info_message(self, pairing: dict[str, Any] | None = None) -> dict[str, Any]:
        """The AdminInfo of the published model; ``pairing`` is the pairing_report of the robot's
        learning side (None: this slot's own pairer learns)."""
        pub = self.published
        s = pub.comp.summary()
        report = self.pairing_report() if pairing is None else pairing
        return {
            "v": 1, "robot": self.robot, "class": self.cls.name, "learner": self.cls.learner,
            "params": jsonable(pub.comp.learner.params), "settings": pub.comp.settings.to_dict(),
            "samples": pub.n, "updates": pub.updates, "model_size": pub.model_size, "frozen": pub.frozen,
            "compensating": bool(s["compensating"]),
            "error_rms": finite_floats(s["error_rms"]), "counters": self.counters.as_dict(),
            "learner_summary": jsonable(s["learner"]),
            **_guard_fields(pub.comp),
            "delay": report["delay"], "pairing": report["pairing"],
        }

    def fleet_entry(self) -> dict[str, Any]:
        """The FleetListing entry of the published model (kept at publication)."""
        return dict(self.published.fleet_entry)


def state_from(cls: RobotClass, robot: str, req: dict[str, Any]) -> np.ndarray:
    """s = [v_des, a_des, extra] from a shape-checked PredictRequest; the per-robot lengths are
    checked here (the schema cannot know them). a_des None -> zeros. Raises MessageError."""
    s = cls.settings
    n = s.n_axes
    v = req["v_des"]
    if len(v) != n:
        raise _length_error(cls, robot, "v_des", n, len(v), req)
    a = req.get("a_des")
    if a is not None and len(a) != n:
        raise _length_error(cls, robot, "a_des", n, len(a), req)
    e = req.get("extra")
    if s.n_extra:
        if e is None:
            raise MessageError("bad_field", f"field extra is missing: robot {robot} (class {cls.name}) "
                               f"needs {s.n_extra} extra values", field="extra", seq=req.get("seq"))
        if len(e) != s.n_extra:
            raise _length_error(cls, robot, "extra", s.n_extra, len(e), req)
    elif e:
        raise MessageError("bad_field", f"field extra must be empty or absent: robot {robot} "
                           f"(class {cls.name}) takes no extra inputs, got {len(e)}", field="extra",
                           seq=req.get("seq"))
    parts = v
    if s.use_acc:
        parts = parts + ([0.0] * n if a is None else a)
    if s.n_extra:
        parts = parts + e
    if max(map(abs, parts)) > cls.smallest_limit:  # one C-level pass; the slow scan only then
        names = [("v_des", i) for i in range(n)]
        if s.use_acc:
            names += [("a_des", i) for i in range(n)]
        names += [("extra", i) for i in range(s.n_extra)]
        _check_limits(cls, robot, parts, names, req)
    return np.array(parts, dtype=np.float64)


def check_observe(cls: RobotClass, robot: str, obs: dict[str, Any]) -> None:
    n = cls.settings.n_axes
    v = obs["v_meas"]
    if len(v) != n:
        raise _length_error(cls, robot, "v_meas", n, len(v), obs)
    if max(map(abs, v)) > cls.smallest_limit:
        _check_limits(cls, robot, v, [("v_meas", i) for i in range(n)], obs)


def _check_limits(cls: RobotClass, robot: str, values: list[float], names: list[tuple[str, int]],
                  msg: dict[str, Any]) -> None:
    """Refuse a finite value the robot's class cannot mean (see config.INPUT_LIMIT_FACTOR): stored,
    it would overflow the error statistics (JSON replies and snapshots then fail) and the learner."""
    limits = cls.input_limits
    for x, (name, i), j in zip(values, names, range(len(values))):
        # v_meas is compared with v_des: it takes the v axes' limits (the first n of the state)
        lim = limits[i if name == "v_meas" else j]
        if not -lim <= x <= lim:
            raise MessageError("bad_field", f"field {name}[{i}] must lie within +-{lim:g} for robot {robot} "
                               f"(class {cls.name}: {INPUT_LIMIT_FACTOR:g} x its input bound), got {x!r:.30}",
                               field=f"{name}[{i}]", seq=msg.get("seq"))


def _length_error(cls: RobotClass, robot: str, name: str, want: int, got: int, msg: dict[str, Any]) -> MessageError:
    return MessageError("bad_field", f"field {name} must have {want} values for robot {robot} "
                        f"(class {cls.name}), has {got}", field=name, seq=msg.get("seq"))


def _guard_fields(comp: Compensator) -> dict[str, Any]:
    """The guard's state and the clip counters, as admin/info and the summary records carry them."""
    guard = None if comp.guard is None else {k: finite_floats(v) for k, v in comp.guard.summary().items()}
    return {"guard": guard, "clips": comp.clip_counts()}


def finite_floats(values: Any) -> list[float]:
    """A statistic as finite floats: one that overflowed (a model restored from a log written before
    inputs were bounded can hold one) shows as the largest float, so that the reply stays JSON and
    keeps its schema (error_rms: finite numbers) instead of failing as a whole."""
    return [x if x - x == 0.0 else sys.float_info.max for x in map(float, values)]


def jsonable(obj: Any) -> Any:
    """Plain JSON values: numpy arrays/scalars to lists/numbers, non-finite floats to None."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return jsonable(obj.item())
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    if isinstance(obj, (bytes, bytearray)):
        return f"<{len(obj)} bytes>"
    return obj


class _Rate:
    """Token bucket: ``rate`` per second, at most ``burst`` at once (rate 0: no limit)."""

    def __init__(self, rate: float, burst: int, now: float) -> None:
        self.rate, self.burst = rate, burst
        self.tokens, self.t = float(burst), now

    def take(self, now: float) -> bool:
        if self.rate == 0:
            return True
        self.tokens = min(float(self.burst), self.tokens + max(0.0, now - self.t) * self.rate)
        self.t = now
        if self.tokens < 1.0:
            return False
        self.tokens -= 1.0
        return True


class Fleet:
    """The robots this server holds; a robot is created from its class on first contact.

    Admission (service/config.py): an id must be admitted by ``robots.admit``; new ids are
    rate-limited over all senders together (``server.new_robots_per_s``: Zenoh does not tell a
    queryable or subscriber who sent a message unless the sender chose to attach its source info,
    so there is no trustworthy per-source key); at ``server.max_robots`` a robot that never paired
    a sample and has been silent for ``server.evict_idle_s`` gives its place up (the longest silent
    first), so ids made up by someone else cannot keep a real robot out for longer than that. A
    robot that has learned anything is never evicted."""

    def __init__(self, config, clock: Callable[[], float] = time.monotonic) -> None:  # config: FleetConfig
        self.config = config
        self._robots: dict[str, RobotSlot] = {}
        self._lock = threading.Lock()  # only robot creation takes it; lookups are a dict read
        self._sorted: tuple[dict[str, RobotSlot], list[RobotSlot]] | None = None
        self._clock = clock
        srv = config.server
        self._rate = _Rate(srv.new_robots_per_s, srv.new_robots_burst, clock())
        self.evicted = 0
        self.on_evict: Callable[[RobotSlot], None] | None = None  # called with the lock held: keep it short
        # A learning process mirrors the robot set (service/learning_process.py): told of every model
        # put in place and every robot dropped, in the order they happen (called with the lock held)
        self.on_install: Callable[[RobotSlot], None] | None = None
        self.on_remove: Callable[[str], None] | None = None

    def get(self, robot: str) -> RobotSlot | None:
        return self._robots.get(robot)

    def get_or_create(self, robot: str) -> tuple[RobotSlot, bool]:
        slot = self._robots.get(robot)
        if slot is not None:
            return slot, False
        with self._lock:
            slot = self._robots.get(robot)
            if slot is not None:
                return slot, False
            if not self.config.admits(robot):
                raise MessageError("bad_robot_id", f"robot {robot} is not admitted by this server: robots.admit is "
                                   f"\"listed\" and no robots.patterns entry matches it")
            srv = self.config.server
            now = self._clock()
            victim = None
            if len(self._robots) >= srv.max_robots:
                victim = self._evictable(now)
                if victim is None:
                    raise MessageError("overloaded", f"this server holds its maximum of {srv.max_robots} robots "
                                       f"(server.max_robots), none silent and untrained for server.evict_idle_s = "
                                       f"{srv.evict_idle_s:g} s; robot {robot} refused")
            if not self._rate.take(now):
                raise MessageError("overloaded", f"new robots arrive faster than server.new_robots_per_s = "
                                   f"{srv.new_robots_per_s:g} (burst {srv.new_robots_burst}); robot {robot} refused, "
                                   f"try again")
            slot = RobotSlot(robot, self.config.class_for(robot))
            slot.last_contact = now
            # copy-on-write: readers iterate a dict that is never mutated after they got it
            robots = dict(self._robots)
            if victim is not None:
                del robots[victim.robot]
                self.evicted += 1
            robots[robot] = slot
            # told before the slot is visible: a predict or observe that finds it then queues its work
            # behind the install (lookups take no lock)
            if victim is not None and self.on_remove is not None:
                self.on_remove(victim.robot)
            if self.on_install is not None:
                self.on_install(slot)
            self._robots = robots
            if victim is not None and self.on_evict is not None:
                self.on_evict(victim)
            return slot, True

    def _evictable(self, now: float) -> RobotSlot | None:
        """The robot silent the longest among those that never paired a sample and have been silent
        for evict_idle_s; None if there is none."""
        idle = self.config.server.evict_idle_s
        best = None
        for s in self._robots.values():
            if s.n == 0 and s.published.updates == 0 and now - s.last_contact >= idle:
                if best is None or s.last_contact < best.last_contact:
                    best = s
        return best

    def install(self, robot: str, working: Compensator, n: int) -> RobotSlot:
        """Put a restored model in place (before serving, e.g. from a snapshot).

        ConfigError if the model does not fit the robot's class as configured now (e.g. the
        fleet file changed n_axes): serving it would fail on every request."""
        cls = self.config.class_for(robot)
        got, want = working.settings, cls.settings
        if (got.n_axes, got.n_in) != (want.n_axes, want.n_in):
            raise ConfigError(f"restored model of robot {robot} has n_axes={got.n_axes}, n_in={got.n_in}; its class "
                              f"{cls.name} now needs n_axes={want.n_axes}, n_in={want.n_in}")
        with self._lock:
            slot = RobotSlot(robot, cls, working=working, n=n)
            robots = dict(self._robots)
            robots[robot] = slot
            if self.on_install is not None:  # before it is visible (see get_or_create)
                self.on_install(slot)
            self._robots = robots
            return slot

    def mirror(self, on_install: Callable[[RobotSlot], None], on_remove: Callable[[str], None]) -> list[RobotSlot]:
        """The robots held now, and from now on every model put in place and every robot dropped
        told to the callbacks (atomically: none is missed, none told twice)."""
        with self._lock:
            self.on_install, self.on_remove = on_install, on_remove
            return list(self._robots.values())

    def remove(self, robot: str) -> RobotSlot | None:
        """Forget ``robot`` (another server owns it now); the removed slot, or None."""
        with self._lock:
            robots = dict(self._robots)
            slot = robots.pop(robot, None)
            self._robots = robots
            if slot is not None and self.on_remove is not None:
                self.on_remove(robot)
            return slot

    def slots(self) -> list[RobotSlot]:
        return list(self._robots.values())

    def sorted_slots(self) -> list[RobotSlot]:
        """The robots by id (for paged listings); sorted once per change of the robot set. The
        cache names the dict it was sorted from, so a robot created meanwhile is never missed."""
        robots = self._robots
        cached = self._sorted
        if cached is None or cached[0] is not robots:
            cached = self._sorted = (robots, sorted(robots.values(), key=lambda s: s.robot))
        return cached[1]

    def __len__(self) -> int:
        return len(self._robots)

    def warm_up(self) -> None:
        """Compile/load every class's learner kernels now, not on a robot's first predict."""
        for cls in self.config.classes.values():
            comp = cls.make_compensator()
            s = cls.settings
            state = np.full(s.n_in, 0.1)
            comp.learn(state, np.zeros(s.n_axes), np.full(s.n_axes, 0.1))
            private_copy(comp).learner.predict(np.full(s.n_in, 0.01))
            comp.learner.summary()
