"""The pairing rules of docs/wire.md ("Pairing rules"): which command a measurement answers.

One :class:`Pairer` per robot, owned by the learning worker (the in-process simulation uses the
same class). It holds the robot's :class:`~ffcomp.service.pairing.CommandHistory`, applies the
client's fallback notices (the Δv really applied), watches the sender's clock for steps, holds
observes that arrive before their command, defers the ones paired by time while ``tau = "auto"``
has not settled, learns each command once, and feeds the delay estimator. Pure: no clock of its
own, no I/O.
"""
from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from ffcomp.service.delay import CONFIDENT, DelayEstimator
from ffcomp.service.pairing import Command, CommandHistory

CLOCK_STEP = 0.25  # s: a stamp this far behind the newest one of its kind is a clock step (docs/wire.md)
SEQ_SLACK = 0.25  # s: with seq, t_meas - t_cmd may exceed τ by this much at most
HOLD = 0.1  # s: an observe at most this far ahead of the newest command is held for it
HOLD_MAX = 32  # observes held per robot
SEQ_AHEAD = 64  # an unknown seq at most this far past the newest one is early, not wrong
FALLBACK_WAIT = 64  # commands a fallback notice waits for its (late) command
DEFER_RELEASE = 16  # deferred observes re-paired per command once τ settled: a burst would hold the worker
_IMPLAUSIBLE = frozenset(("ahead", "seq_t_mismatch", "seq_unknown"))
TAU_WARN_PERIODS = 1.5  # the estimate and the configured τ this many command periods apart: an event


Released = tuple[tuple[Command, dict[str, Any]], ...]
"""held or deferred observes that pair now: (the command, its measurement) each"""
_NOTHING: Released = ()  # shared: the usual answer allocates nothing (the worker runs this per message)
_OWN_EPOCH: Any = object()  # _try's default: the epoch now (a deferred observe brings the one it came in)


class PairingCounts:
    """Why observes were or were not learned (docs/wire.md); ``unpaired`` is their total."""

    __slots__ = ("duplicates", "early_held", "early_paired", "early_expired", "ahead", "seq_unknown",
                 "seq_t_mismatch", "no_command", "clock_steps", "clock_gaps", "clock_skipped", "fallbacks",
                 "deferred", "deferred_paired", "deferred_expired", "early_deferred")

    def __init__(self) -> None:
        for k in self.__slots__:
            setattr(self, k, 0)

    def as_dict(self) -> dict[str, int]:
        return {k: getattr(self, k) for k in self.__slots__}


class Pairer:
    def __init__(self, *, tau: float, tolerance: float, capacity: int, n_axes: int, tau_auto: bool = False) -> None:
        self.history = CommandHistory(capacity)
        self.tolerance = float(tolerance)
        self.n_axes = n_axes
        self.delay = DelayEstimator(tau, n_axes, auto=tau_auto)
        self.counts = PairingCounts()
        self.unpaired = 0  # observes that gave no sample, every reason together
        self._held: deque[dict[str, Any]] = deque()
        # (observe, clock epoch it came in) paired by time while "auto" τ had not settled: re-paired
        # with the settled τ, as long as their commands are still in the history (so at most that many)
        self._deferred: deque[tuple[dict[str, Any], float | None]] = deque()
        # seq -> (commands still to wait for it, the seq whose Δv it got instead or None: v_des)
        self._fallback_wait: dict[int, tuple[int, int | None]] = {}
        self._obs_t: float | None = None  # newest observe stamp (clock-step check)
        self._epoch: float | None = None  # first command stamp after a detected step or gap
        self._zero = (0.0,) * n_axes
        self.events: list[tuple[str, str, dict[str, Any]]] = []  # (event, message, detail), drained by the worker
        self._warned_tau = False

    @property
    def tau(self) -> float:
        """The τ pairing uses now (configured, or the estimate with ``tau = "auto"``)."""
        return self.delay.tau

    @property
    def held(self) -> int:
        return len(self._held)

    @property
    def deferred(self) -> int:
        """observes waiting for τ to settle"""
        return len(self._deferred)

    # ------------------------------------------------------------------ commands
    def command(self, t: float, seq: int, state: np.ndarray, delta_v: Any) -> Released:
        """Remember a command (what predict answered); the held and deferred observes that pair now."""
        hist = self.history
        newest = hist.newest_t
        if newest is not None:
            if t < newest - CLOCK_STEP:  # the sender's clock stepped back: old stamps mean nothing now
                self.counts.clock_steps += 1
                self.events.append(("clock_step", f"command stamps went back {newest - t:.3f} s: a new clock epoch",
                                    {"from": newest, "to": t, "side": "predict"}))
                self._new_epoch(t)
            elif t > newest + CLOCK_STEP:  # a forward step, or a pause: commands before it are stale
                self.counts.clock_gaps += 1
                self._epoch = t
        elif self._epoch is None:
            self._epoch = t
        if self._fallback_wait:
            notice = self._fallback_wait.pop(seq, None)
            if notice is not None:
                delta_v = self._zero if notice[1] is None else self._delta_v_of(notice[1])
                self.counts.fallbacks += 1
            self._age_fallbacks()
        hist.add_values(t, seq, state, delta_v)
        out = self._release() if self._held else _NOTHING
        if self._deferred and self.delay.settled:
            out = out + self._release_deferred()
        return out

    def _new_epoch(self, t: float | None) -> None:
        for _ in range(len(self._held)):  # they wait for commands of the old clock
            self._give_up("early_expired")
        self._held.clear()
        for _ in range(len(self._deferred)):
            self._give_up("deferred_expired")
        self._deferred.clear()
        self.history.clear()
        self._fallback_wait.clear()
        self.delay.reset()
        self._epoch = t
        self._obs_t = None  # the old clock's observe stamps too: the first new one is no second step

    def _age_fallbacks(self) -> None:
        for s in list(self._fallback_wait):
            left, source = self._fallback_wait[s]
            if left <= 1:
                del self._fallback_wait[s]
            else:
                self._fallback_wait[s] = (left - 1, source)

    def _delta_v_of(self, seq: int) -> Any:
        """The Δv answered for ``seq`` (a held fallback got it); zero if that command is gone."""
        j = self.history.find_seq(seq, depth=4 * FALLBACK_WAIT)
        return self._zero if j is None else self.history.command(j).delta_v

    def mark_fallbacks(self, seqs: list[int], held: list[list[int]] | None = None) -> None:
        """The client used v_des unchanged for ``seqs``, and v_des plus the Δv answered for
        ``from_seq`` for each (seq, from_seq) of ``held``: their applied Δv."""
        hist = self.history
        notices: list[tuple[int, int | None]] = [(s, None) for s in seqs]
        if held:
            notices += [(s, f) for s, f in held]
        for s, source in notices:
            i = hist.find_seq(s, depth=4 * FALLBACK_WAIT)
            if i is not None:
                hist.set_delta_v(i, self._zero if source is None else self._delta_v_of(source))
                self.counts.fallbacks += 1
            elif len(self._fallback_wait) < 4 * FALLBACK_WAIT:  # its command has not arrived yet
                self._fallback_wait[s] = (FALLBACK_WAIT, source)

    # ------------------------------------------------------------------ observes
    def observe(self, obs: dict[str, Any]) -> Command | None:
        """The command this measurement labels (its delta_v: the one applied), after applying the
        observe's fallback notices; None when there is none (yet: it may be held)."""
        fb, held = obs.get("fallbacks"), obs.get("held")
        if fb or held:
            self.mark_fallbacks(fb or [], held)
        t = obs["t"]
        last = self._obs_t
        if last is not None and t < last - CLOCK_STEP:
            # stamps went back: the commands held were stamped by the old clock
            self.counts.clock_steps += 1
            self.counts.clock_skipped += 1
            self.unpaired += 1
            self.events.append(("clock_step", f"observe stamps went back {last - t:.3f} s: a new clock epoch",
                                {"from": last, "to": t, "side": "observe"}))
            self._new_epoch(None)
            self._obs_t = t
            return None
        verdict = self._try(obs)
        # a stamp no command can explain must not make the next ones look like a step, nor stop
        # the delay estimator (it keeps its window in stamp order and drops older stamps)
        plausible = type(verdict) is Command or verdict not in _IMPLAUSIBLE
        if plausible and (last is None or t > last):
            self._obs_t = t
        out: Command | None = None
        if type(verdict) is Command:
            out = verdict
        elif verdict == "early":
            self.counts.early_held += 1
            self._held.append(obs)
            if len(self._held) > HOLD_MAX:
                self._held.popleft()
                self._give_up("early_expired")
        elif verdict == "deferred":
            self._defer(obs)
        else:
            self._give_up(verdict)
        if plausible and self.delay.add(t, obs["v_meas"]):
            ts, u = self.history.recent(t - 8.0, self.n_axes)
            self._check_tau(self.delay.update(ts, u))
        return out

    def _check_tau(self, st: Any) -> None:
        """One event when a confident estimate and the configured τ part by > 1.5 periods (and back)."""
        d = self.delay
        if st.estimate is None or not st.period or st.confidence < CONFIDENT:
            return
        off = abs(st.estimate - d.configured) > TAU_WARN_PERIODS * st.period
        if off != self._warned_tau:
            self._warned_tau = off
            what = "differs from" if off else "agrees again with"
            self.events.append(("tau_mismatch" if off else "tau_agrees",
                                f"measured delay {st.estimate * 1e3:.1f} ms {what} the configured tau "
                                f"{d.configured * 1e3:.1f} ms (period {st.period * 1e3:.1f} ms)",
                                {"tau": d.configured, "tau_estimate": st.estimate, "confidence": st.confidence,
                                 "period": st.period, "tau_used": d.tau, "auto": d.auto}))

    def _give_up(self, reason: str) -> None:
        setattr(self.counts, reason, getattr(self.counts, reason) + 1)
        self.unpaired += 1

    def _release(self) -> Released:
        out: list[tuple[Command, dict[str, Any]]] = []
        keep: deque[dict[str, Any]] = deque()
        for obs in self._held:
            v = self._try(obs)
            if type(v) is Command:
                self.counts.early_paired += 1
                out.append((v, obs))
            elif v == "early":
                keep.append(obs)
            elif v == "deferred":  # its command came, but τ has not settled
                self.counts.early_deferred += 1
                self._defer(obs)
            else:
                self._give_up("early_expired")
        self._held = keep
        return tuple(out)

    def _defer(self, obs: dict[str, Any]) -> None:
        self.counts.deferred += 1
        # kept for seconds, thousands per robot: without the notices (applied already, up to 64 seqs
        # each) and with tuples for lists, so that the garbage collector stops walking them
        kept = {k: tuple(v) if type(v) is list else v for k, v in obs.items() if k != "fallbacks" and k != "held"}
        self._deferred.append((kept, self._epoch))
        if len(self._deferred) > self.history.capacity:  # its command is about to leave the history
            self._deferred.popleft()
            self._give_up("deferred_expired")

    def _release_deferred(self) -> Released:
        """Re-pair the oldest deferred observes with the settled τ (their own verdicts now)."""
        out: list[tuple[Command, dict[str, Any]]] = []
        dq, hist = self._deferred, self.history
        for _ in range(min(DEFER_RELEASE, len(dq))):
            obs, epoch = dq.popleft()
            v = self._try(obs, epoch)
            if type(v) is Command:
                self.counts.deferred_paired += 1
                out.append((v, obs))
            elif v == "early":  # τ got shorter than when it came: its command (and the later ones') is to come
                dq.appendleft((obs, epoch))
                break
            else:
                if v == "no_command" and len(hist) >= hist.capacity \
                        and obs["t"] - self.delay.tau < hist.t_of(0) - self.tolerance:
                    v = "deferred_expired"  # its command left the history while it waited
                self._give_up(v)
        return tuple(out)

    def _try(self, obs: dict[str, Any], epoch: float | None = _OWN_EPOCH) -> Command | str:
        """The command, or the reason there is none ("early": wait for the command; "deferred":
        wait for τ to settle)."""
        if epoch is _OWN_EPOCH:
            epoch = self._epoch
        hist = self.history
        t = obs["t"]
        tau = self.delay.tau
        tol = self.tolerance
        seq = obs.get("seq")
        if seq is not None:
            i = hist.find_seq(seq)
            if i is None:
                newest = hist.newest_seq
                if newest is None or newest < seq <= newest + SEQ_AHEAD:
                    return "early"
                return "seq_unknown"
            lag = t - hist.t_of(i)
            if not -tol <= lag <= tau + SEQ_SLACK:  # seq wins, but t must be plausible for it
                return "seq_t_mismatch"
        else:
            target = t - tau
            newest = hist.newest_t
            if newest is None or target > newest + tol:
                return "early" if newest is not None and target <= newest + HOLD else "ahead"
            if epoch is not None and target < epoch - tol and t >= epoch:
                return "clock_skipped"  # measured after a step/gap, its command would be from before it
            if not self.delay.settled:
                return "deferred"  # tau = "auto" has no τ to pair with yet (docs/wire.md, "Delay")
            i = hist.nearest(target, tol)
            if i is None:
                return "no_command"
        if hist.is_used(i):
            return "duplicates"
        hist.set_used(i)
        return hist.command(i)

    def summary(self) -> dict[str, Any]:
        d = self.delay
        st = d.state
        return {
            "tau": d.configured, "tau_auto": d.auto, "tau_used": d.tau, "tau_estimate": st.estimate,
            "confidence": st.confidence, "period": st.period, "windows": st.windows, "settled": d.settled,
        }

