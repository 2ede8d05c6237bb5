"""Rebuilding per-robot models from recorded samples and events (used by replay and recovery).

What a log must hold for a bit-exact rebuild (the server records it):

* robot event ``config`` when a robot's model comes to life, ``detail`` =
  ``{class, config: {learner, params, settings, tau, tolerance}, n, restored}``; ``n`` is the
  robot's last sample index at that moment (0 for a fresh model; the snapshot's or recovered n
  when ``restored``).
* every ``sample`` (``n`` = previous n + 1, ``state``, ``delta_v`` applied, ``v_meas``,
  ``learned``), recorded for exactly the samples given to ``Compensator.learn``, in that order;
* robot events ``reset``/``freeze``/``unfreeze`` with ``detail.n`` = the robot's last sample index
  when it was applied (so the rebuild applies it at the same point even if the event and the
  samples interleave differently in the file).

Starting from a snapshot, events logged before the snapshot's ``taken_ns`` are skipped (they
are in it); an event logged after it with the snapshot's own n is applied again, which is
harmless because reset, freeze and unfreeze are idempotent when no sample lies between.

Faithful mode feeds each sample to ``Compensator.learn(state, delta_v, v_meas)`` as the live
server did, so the result equals the live model bit for bit. Counterfactual mode (another learner
or other parameters) cannot re-run the robot; it assumes the robot reached
``v_meas' = v_meas − Δv_applied + Δv'`` (a unit-gain velocity loop with an additive disturbance,
the paper's model) and learns from that, predicting Δv' from its own model before each sample.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ffcomp.service.compensator import Compensator, CompensatorSettings
from ffcomp.service.errors import ConfigError, InputError, StateError
from ffcomp.service.learners import make
from ffcomp.service.recording.reader import LogRecord


@dataclass
class _ErrStats:
    """Per-axis sums of squares over all samples and over the second half (the converged part)."""

    sq: list[np.ndarray] = field(default_factory=list)

    def add(self, e: np.ndarray) -> None:
        self.sq.append(e * e)

    def rms(self) -> list[float]:
        return np.sqrt(np.mean(self.sq, axis=0)).tolist() if self.sq else []

    def rms_late(self) -> list[float]:
        half = self.sq[len(self.sq) // 2 :]
        return np.sqrt(np.mean(half, axis=0)).tolist() if half else []


@dataclass
class RobotRebuild:
    robot: str
    comp: Compensator | None = None
    robot_class: str | None = None
    config: dict[str, Any] | None = None
    start_n: int = 0  # n the model started from (0: fresh, else the snapshot's)
    n: int = 0  # last sample index applied
    applied: int = 0  # samples applied in this rebuild
    stale: int = 0  # samples with n <= current n (already in the snapshot)
    missing: int = 0  # n values never seen (recorder drops): the rebuild is not exact
    unusable: int = 0  # samples before any model could be built, or malformed
    out_of_order_events: int = 0
    lives: int = 0  # fresh starts (config with n = 0) seen
    frozen: bool = False
    notes: list[str] = field(default_factory=list)
    before: _ErrStats = field(default_factory=_ErrStats)  # estimated error with no compensation
    live: _ErrStats = field(default_factory=_ErrStats)  # recorded error (what the live model achieved)
    after: _ErrStats = field(default_factory=_ErrStats)  # error with this rebuild's compensation
    since_ns: int = 0  # started from a snapshot taken at this time: older events are in it
    _pending: list[tuple[int, str]] = field(default_factory=list)  # events waiting for sample n

    def note(self, text: str) -> None:
        if len(self.notes) < 20:  # a damaged log must not flood the report
            self.notes.append(text)

    @property
    def exact(self) -> bool:
        return self.comp is not None and self.missing == 0 and self.unusable == 0 and self.out_of_order_events == 0


class Rebuilder:
    """Feeds log records, in file order, into per-robot compensators."""

    def __init__(
        self,
        *,
        robots: set[str] | None = None,
        learner: str | None = None,
        params: dict[str, Any] | None = None,
        settings: dict[str, Any] | None = None,
        start: dict[str, tuple[Compensator, int, int]] | None = None,
    ) -> None:
        """``start``: robot → (model, its last sample n, wall time ns when its state was taken);
        events logged before that time are already in the model and are skipped."""
        self.robots_filter = robots
        self.learner_override = learner
        self.params_override = dict(params or {})
        self.settings_override = dict(settings or {})
        self.counterfactual = bool(learner or params or settings)
        self.robots: dict[str, RobotRebuild] = {}
        for rid, (comp, n, since_ns) in (start or {}).items():
            if robots is not None and rid not in robots:
                continue
            rb = RobotRebuild(rid, comp=comp, start_n=n, n=n, frozen=comp.frozen, since_ns=since_ns)
            self.robots[rid] = rb
        self.records = 0

    # ------------------------------------------------------------------------ building models
    def _build(self, config: dict[str, Any]) -> Compensator:
        settings = dict(config["settings"])
        reshaping = sorted({"n_axes", "use_acc", "n_extra"} & set(self.settings_override))
        if reshaping:
            raise ConfigError(f"cannot change {', '.join(reshaping)} in a replay: the recorded states have a fixed layout")
        settings.update(self.settings_override)
        st = CompensatorSettings.from_recorded(settings)
        name = self.learner_override or config["learner"]
        if self.learner_override and self.learner_override != config["learner"]:
            params = dict(self.params_override)  # recorded params belong to another learner
        else:
            params = {**dict(config.get("params") or {}), **self.params_override}
        return Compensator(make(name, st.n_in, st.n_axes, **params), st)

    # ------------------------------------------------------------------------ feeding
    def feed(self, rec: LogRecord) -> None:
        if rec.robot is None or (self.robots_filter is not None and rec.robot not in self.robots_filter):
            return
        self.records += 1
        if rec.kind == "sample":
            self._sample(rec.robot, rec.message)
        elif rec.kind == "event":
            rb = self.robots.get(rec.robot)
            if rb is not None and rec.log_time_ns < rb.since_ns:
                return
            self._event(rec.robot, rec.message)

    def _robot(self, robot: str) -> RobotRebuild:
        rb = self.robots.get(robot)
        if rb is None:
            rb = self.robots[robot] = RobotRebuild(robot)
        return rb

    def _event(self, robot: str, msg: Any) -> None:
        if not isinstance(msg, dict):
            return
        name = msg.get("event")
        detail = msg.get("detail") if isinstance(msg.get("detail"), dict) else {}
        rb = self._robot(robot)
        if name == "config":
            self._config(rb, detail)
            return
        if name not in ("reset", "freeze", "unfreeze"):
            return
        n = detail.get("n")
        if not isinstance(n, int):
            rb.note(f"{name} event without detail.n: applied where it appears in the file")
            rb.out_of_order_events += 1
            self._apply(rb, name)
        elif n > rb.n:
            rb._pending.append((n, name))  # recorded before the samples that precede it
        else:
            if n < rb.n:
                rb.out_of_order_events += 1
                rb.note(f"{name} at n={n} seen after sample n={rb.n}")
            self._apply(rb, name)

    def _config(self, rb: RobotRebuild, detail: dict[str, Any]) -> None:
        config = detail.get("config")
        n = detail.get("n", 0)
        if not isinstance(config, dict) or not isinstance(n, int):
            rb.note("config event without config/n ignored")
            return
        rb.robot_class = detail.get("class", rb.robot_class)
        rb.config = config
        if n == 0 and not detail.get("restored"):
            # A fresh model (new robot, or a server started without its snapshot): a new life.
            if rb.comp is not None and rb.n > 0:
                rb.note(f"fresh start after n={rb.n}: earlier model discarded")
            try:
                rb.comp = self._build(config)
            except (ConfigError, KeyError, TypeError) as exc:
                if self.counterfactual and isinstance(exc, ConfigError):
                    raise  # the user's --learner/--set do not fit: say so, do not guess
                rb.note(f"cannot build model from recorded config: {exc}")
                rb.comp = None
                return
            rb.lives += 1
            rb.start_n = rb.n = 0
            rb.frozen = False
            rb._pending.clear()
            rb.before, rb.live, rb.after = _ErrStats(), _ErrStats(), _ErrStats()
        elif rb.comp is None:
            rb.note(f"log starts with a model restored at n={n}; pass its snapshot to rebuild it")
        elif n != rb.n:
            rb.note(f"server restored n={n} while the rebuild is at n={rb.n}")

    def _apply(self, rb: RobotRebuild, name: str) -> None:
        if name == "reset":
            if rb.comp is not None:
                rb.comp.reset()
        else:
            rb.frozen = name == "freeze"
            if rb.comp is not None:  # as the server did it (a frozen guard settles its gains)
                rb.comp.freeze() if rb.frozen else rb.comp.unfreeze()

    def _sample(self, robot: str, msg: Any) -> None:
        rb = self._robot(robot)
        try:
            n = msg["n"]
            state = np.asarray(msg["state"], dtype=np.float64)
            dva = np.asarray(msg["delta_v"], dtype=np.float64)
            v_meas = np.asarray(msg["v_meas"], dtype=np.float64)
            learned = bool(msg["learned"])
        except (KeyError, TypeError, ValueError):
            rb.unusable += 1
            return
        if rb.comp is None:
            rb.unusable += 1
            return
        if n <= rb.n:
            rb.stale += 1
            return
        if n != rb.n + 1:
            rb.missing += n - rb.n - 1
            rb.note(f"samples {rb.n + 1}..{n - 1} missing from the log")
        comp = rb.comp
        try:
            na = comp.settings.n_axes
            err = v_meas - state[:na]
            uncompensated = err - dva
            comp.frozen = not learned
            if self.counterfactual:
                if state.shape != (comp.settings.n_in,):
                    raise InputError(f"state has {state.shape[0]} values, the model takes {comp.settings.n_in}")
                dv_new = comp.predict_state(state).delta_v
                v_meas_new = v_meas - dva + dv_new
                comp.learn(state, dv_new, v_meas_new)
                rb.after.add(v_meas_new - state[:na])
            else:
                comp.learn(state, dva, v_meas)
                rb.after.add(err)
            comp.frozen = rb.frozen
        except (InputError, StateError, ValueError) as exc:
            rb.unusable += 1
            rb.note(f"sample n={n} rejected: {exc}")
            comp.frozen = rb.frozen
            return
        rb.before.add(uncompensated)
        rb.live.add(err)
        rb.n = n
        rb.applied += 1
        if rb._pending:
            due = [e for e in rb._pending if e[0] <= n]
            if due:
                rb._pending = [e for e in rb._pending if e[0] > n]
                for _, name in sorted(due, key=lambda e: e[0]):
                    self._apply(rb, name)

    def finish(self) -> dict[str, RobotRebuild]:
        """Apply events recorded after the last sample they follow, and return the robots."""
        for rb in self.robots.values():
            for _, name in sorted(rb._pending, key=lambda e: e[0]):
                rb.note(f"{name} recorded for a sample that is not in the log; applied at the end")
                self._apply(rb, name)
            rb._pending.clear()
        return self.robots

