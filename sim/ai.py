"""The AI side's view of the compensator: what a team AI calls every control tick.

Two implementations share one interface, so an experiment swaps one for the other and nothing else
changes:

* :class:`LocalCompensation` — the pure core in this process, wired exactly as the server wires it
  (predict → remember the command in the robot's :class:`~ffcomp.service.pairer.Pairer` → a
  measurement stamped t answers the command issued at t − τ, by the rules of docs/wire.md →
  ``Compensator.learn`` with the Δv really applied);
* ``sim.remote.ServerCompensation`` — the real client against a real server process.

All stamps are the sender's (the AI host's) clock, never the receiver's.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from ffcomp.service.compensator import Compensator
from ffcomp.service.pairer import Pairer


class Compensation(Protocol):
    """One robot's compensation as the AI uses it."""

    def predict(self, t: float, v_des: np.ndarray, a_des: np.ndarray, extra: np.ndarray | None) -> np.ndarray:
        """v_cmd for this tick (v_des unchanged when there is nothing to add)."""

    def observe(self, t: float, v_meas: np.ndarray) -> None:
        """A measured velocity, stamped with the AI-clock time of the interval it measures."""

    def set_learning(self, on: bool) -> None:
        """Learning on (training iterations) or frozen (evaluation iterations)."""

    def take_stats(self) -> dict:
        """Counters and timings since the last call (then reset)."""

    def close(self) -> None: ...


@dataclass
class _Timer:
    samples: list[float] = field(default_factory=list)

    @property
    def n(self) -> int:
        return len(self.samples)

    def add(self, seconds: float) -> None:
        self.samples.append(seconds)

    def mean_ms(self) -> float | None:
        return 1e3 * sum(self.samples) / self.n if self.n else None

    def p50_ms(self) -> float | None:
        return 1e3 * float(np.median(self.samples)) if self.n else None


class _TimedLearner:
    """Wraps the compensator's learner to time its own predict/update calls (Table 1 times the
    learners); everything else is delegated unchanged."""

    def __init__(self, inner) -> None:
        self._inner = inner
        self.predict_timer = _Timer()
        self.update_timer = _Timer()

    def predict(self, x):
        t0 = time.perf_counter()
        out = self._inner.predict(x)
        self.predict_timer.add(time.perf_counter() - t0)
        return out

    def update(self, x, y) -> None:
        t0 = time.perf_counter()
        self._inner.update(x, y)
        self.update_timer.add(time.perf_counter() - t0)

    def __getattr__(self, name: str):
        return getattr(self._inner, name)


class NoCompensation:
    """The uncompensated robot (also used under the PD baseline)."""

    def predict(self, t, v_des, a_des, extra):
        return v_des

    def observe(self, t, v_meas) -> None:
        pass

    def set_learning(self, on: bool) -> None:
        pass

    def take_stats(self) -> dict:
        return {}

    def close(self) -> None:
        pass


HOLD = 0.1  # s: how long a timed-out predict keeps the last Δv, as the Python client's default


class LocalCompensation:
    """The compensator in-process, paired by the sender's stamps like the server does.

    ``fallback_p``: share of predicts whose answer the simulated client does not get in time (a
    timeout). As with the real client (clients/client.py), the robot then keeps the Δv of the last
    answer it got, for at most ``hold`` seconds of stamps and not while v_des is zero, and receives
    v_des unchanged otherwise (``hold = 0``: always). ``report_fallbacks``: the client tells the
    pairer what the robot got (docs/wire.md, "The applied Δv"); False is a client of the old
    contract, whose fallbacks are learned as if the answered Δv had been applied.
    ``tau_auto``: pairing follows the measured delay (service/delay.py), starting from ``tau``.
    """

    def __init__(self, compensator: Compensator, tau: float, tolerance: float, history: int = 4096, *,
                 fallback_p: float = 0.0, report_fallbacks: bool = True, tau_auto: bool = False,
                 rng: np.random.Generator | None = None, fallback_burst: int = 1, hold: float = HOLD) -> None:
        self.compensator = compensator
        self.tolerance = tolerance
        self.pairer = Pairer(tau=tau, tolerance=tolerance, capacity=history, n_axes=compensator.settings.n_axes,
                             tau_auto=tau_auto)
        self.history = self.pairer.history
        self.fallback_p = float(fallback_p)
        self.fallback_burst = int(fallback_burst)  # ticks one timeout episode lasts (a server stall)
        self._burst_left = 0
        self.report_fallbacks = report_fallbacks
        self.hold = float(hold)
        self._last: tuple[int, float, np.ndarray] | None = None  # (seq, t, Δv) of the last answer used
        self._held: list[list[int]] = []
        self._rng = rng if rng is not None else np.random.default_rng(0)
        self._not_applied: list[int] = []
        self.learned: list[tuple[int, int]] = []  # (command seq, observe number) of every sample learned
        self._observes = 0
        self.tau_changes: list[tuple[int, float]] = []  # (predicts so far, τ in use) whenever τ changed
        self._predicts = 0
        self._seq = 0
        self._warm_up()
        self._timed = _TimedLearner(compensator.learner)
        compensator.learner = self._timed  # type: ignore[assignment]  # same calls, now timed
        self._reset_stats()

    def _warm_up(self) -> None:
        """Run the learner's compiled kernels once on a throw-away copy, so no timed call pays
        for just-in-time compilation."""
        learner = self.compensator.learner.copy()  # (before the timing wrapper is installed)
        x = np.zeros(learner.n_in)
        learner.update(x, np.zeros(learner.n_out))
        learner.predict(x)
        learner.update(x + 0.1, np.full(learner.n_out, 0.1))
        learner.predict(x + 0.1)

    def _reset_stats(self) -> None:
        self._timed.predict_timer = _Timer()
        self._timed.update_timer = _Timer()
        self._predict = _Timer()
        self._update = _Timer()
        self._unpaired = 0
        self._paired = 0
        self._fallbacks = 0
        self._dv_abs = 0.0

    def predict(self, t: float, v_des: np.ndarray, a_des: np.ndarray, extra: np.ndarray | None) -> np.ndarray:
        t0 = time.perf_counter()
        pred = self.compensator.predict(v_des, a_des, extra)
        elapsed = time.perf_counter() - t0
        if pred.compensating:  # only these calls reach the learner (Table 1 times the learner)
            self._predict.add(elapsed)
        self._seq += 1
        self._predicts += 1
        self._learn(self.pairer.command(t, self._seq, pred.state, pred.delta_v))  # early observes released
        if self.fallback_p and self._fell_back():
            self._fallbacks += 1  # answered and remembered, but too late
            v = np.array(v_des, dtype=float)
            last = self._last
            if last is not None and self.hold and 0.0 <= t - last[1] <= self.hold and v.any():
                self._held.append([self._seq, last[0]])  # the robot keeps the last Δv it got
                return v + last[2]
            self._not_applied.append(self._seq)  # the robot gets v_des
            return v
        self._last = (self._seq, t, pred.delta_v)
        return pred.v_cmd

    def _fell_back(self) -> bool:
        """This tick's answer comes too late; episodes of fallback_burst ticks, fallback_p of all ticks."""
        if self._burst_left > 0:
            self._burst_left -= 1
            return True
        b, p = self.fallback_burst, self.fallback_p
        if self._rng.random() < p / (b * (1.0 - p) + p):  # episode starts: share of ticks p on average
            self._burst_left = b - 1
            return True
        return False

    @property
    def tau(self) -> float:
        return self.pairer.tau

    def observe(self, t: float, v_meas: np.ndarray) -> None:
        self._observes += 1
        obs: dict = {"t": t, "v_meas": v_meas.tolist(), "i": self._observes}  # "i": ours, the pairer ignores it
        if self.report_fallbacks:
            if self._not_applied:
                obs["fallbacks"] = self._not_applied
            if self._held:
                obs["held"] = self._held
        self._not_applied = []
        self._held = []
        before, tau = self.pairer.unpaired, self.pairer.tau
        cmd = self.pairer.observe(obs)
        if cmd is not None:
            self._learn(((cmd, obs),))
        self._unpaired += self.pairer.unpaired - before
        if self.pairer.tau != tau:
            self.tau_changes.append((self._predicts, self.pairer.tau))
        self.pairer.events.clear()  # the server records these; nothing here reads them

    def _learn(self, pairs) -> None:
        for cmd, obs in pairs:
            self._paired += 1
            self.learned.append((cmd.seq, obs["i"]))
            t0 = time.perf_counter()
            result = self.compensator.learn(cmd.state, np.asarray(cmd.delta_v, dtype=float),
                                            np.asarray(obs["v_meas"], dtype=float))
            if result.learned:
                self._update.add(time.perf_counter() - t0)

    def set_learning(self, on: bool) -> None:
        if on:
            self.compensator.unfreeze()
        else:
            self.compensator.freeze()

    def take_stats(self) -> dict:
        summary = self.compensator.learner.summary()
        lp, lu = self._timed.predict_timer, self._timed.update_timer
        out = {
            # the learner's own calls (what Table 1 reports), mean and median
            "predict_ms": lp.mean_ms(),
            "update_ms": lu.mean_ms(),
            "predict_ms_p50": lp.p50_ms(),
            "update_ms_p50": lu.p50_ms(),
            # the whole compensator call around it (checks, normalisation, label)
            "comp_predict_ms": self._predict.mean_ms(),
            "comp_update_ms": self._update.mean_ms(),
            "n_predict_timed": lp.n,
            "n_update": self._update.n,
            "paired": self._paired,
            "unpaired": self._unpaired,
            "fallbacks": self._fallbacks,
            "tau_used": self.pairer.tau,
            "tau_estimate": self.pairer.delay.state.estimate,
            "tau_confidence": self.pairer.delay.state.confidence,
            "model_size": summary.get("model_size"),
            "samples": self.compensator.learner_samples,
            "guard": self.compensator.guard.summary() if self.compensator.guard is not None else None,
            "clips": self.compensator.clip_counts(),
        }
        self._reset_stats()
        return out

    def close(self) -> None:
        pass
