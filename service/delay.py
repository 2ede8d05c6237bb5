"""The command -> measurement delay τ of one robot, measured online from its own traffic.

A robot executes the command it received τ_cmd after it was sent and the measurement of that motion
is stamped τ_meas later, so the measured velocity *changes* follow the commanded velocity changes
(v_des + Δv actually applied) by τ = τ_cmd + τ_meas, on the sender's clock. Over a sliding window
of measurements this estimator correlates the measured changes with the commanded changes shifted
by each candidate lag and takes the lag of the highest correlation (refined between grid points by
a parabola). Differences, not the velocities themselves: a smooth trajectory makes the correlation
of velocities almost flat in the lag, while its changes (accelerations, the heading controller's
corrections, compensation steps) line up sharply.

Lags shorter than ``MIN_LAG_PERIODS`` command periods are not searched: an AI that steers on the
measured pose (a heading controller, position feedback) puts each frame's noise into its next
commands, and the same noise is in the velocity measured from that frame, so commands and
measurements correlate at lags of about zero whatever the robot's delay (measured in the SSL
simulation: a peak at 20 ms with a true delay of 130 ms). No radio + vision link is that fast.

Confidence: the share of the last ``VOTES`` windows whose significant peak lies within one command
period of their median. ``tau = "auto"`` (docs/wire.md, "Delay") follows the median only when the
confidence reaches ``CONFIDENT``, by at most ``MAX_STEP`` command periods per window and within
[``lo``, ``hi``]. Pure: numpy only, called by the learning worker (never on the predict path).
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

WINDOW = 6.0  # s of measurements per estimate
EVERY = 1.0  # s of measurement stamps between estimates
VOTES = 5  # windows whose agreement makes the confidence
CONFIDENT = 0.8  # share of agreeing windows before "auto" moves
Z_MIN = 6.0  # a peak counts when its correlation is this many standard errors above zero
MAX_STEP = 0.5  # command periods "auto" may move per window
MIN_MEAS = 100  # measurements in a window before it is used
MIN_LAG_PERIODS = 3  # shorter lags are not considered: see the module doc


@dataclass(frozen=True, slots=True)
class DelayState:
    estimate: float | None
    """median of the agreeing windows' peaks (s), None until one window was significant"""
    confidence: float
    """share of the last VOTES windows within one period of the estimate"""
    period: float | None
    """median command interval seen (s)"""
    windows: int
    """windows evaluated since the last reset"""


class DelayEstimator:
    """One robot's τ estimate; ``add`` each measurement, ``update`` when it says so."""

    def __init__(self, tau: float, n_axes: int, *, auto: bool = False, lo: float = 0.0,
                 hi: float | None = None, capacity: int = 4096) -> None:
        self.configured = float(tau)
        self.auto = bool(auto)
        self.n_axes = n_axes
        self.lo = float(lo)
        self.hi = float(hi) if hi is not None else max(2.0 * tau, tau + 0.1)
        self.tau = float(tau)
        """the τ pairing uses: the configured one, or with auto the estimate once confident"""
        self._t: deque[float] = deque(maxlen=capacity)
        self._v: deque[list[float]] = deque(maxlen=capacity)
        self._votes: deque[float] = deque(maxlen=VOTES)
        self._next = -math.inf
        self.state = DelayState(None, 0.0, None, 0)

    def reset(self) -> None:
        """Forget the measurements (a clock step: old stamps no longer compare); keep τ in use."""
        self._t.clear()
        self._v.clear()
        self._next = -math.inf

    def add(self, t: float, v_meas: list[float]) -> bool:
        """Remember one measurement; True when an estimate is due (call :meth:`update`)."""
        if self._t and t < self._t[-1]:
            return False  # out of order: the window stays sorted
        self._t.append(t)
        self._v.append(v_meas)
        if self._next == -math.inf:
            self._next = t + EVERY
        if t >= self._next:
            self._next = t + EVERY
            return True
        return False

    def update(self, cmd_t: np.ndarray, cmd_u: np.ndarray) -> DelayState:
        """One estimate from the measurement window and the commands (stamps, v_cmd applied)."""
        st = self.state
        est = self._window_peak(cmd_t, cmd_u)
        period = _period(cmd_t) or st.period
        if est is not None:
            self._votes.append(est)
        estimate, confidence = st.estimate, 0.0
        if self._votes and period:
            votes = np.array(self._votes)
            estimate = float(np.median(votes))
            confidence = float(np.sum(np.abs(votes - estimate) <= period + 1e-9)) / VOTES
        self.state = DelayState(estimate, confidence, period, st.windows + 1)
        if self.auto and estimate is not None and period and confidence >= CONFIDENT:
            step = MAX_STEP * period
            target = min(max(estimate, self.lo), self.hi)
            self.tau = self.tau + max(-step, min(step, target - self.tau))
        return self.state

    def _window_peak(self, cmd_t: np.ndarray, cmd_u: np.ndarray) -> float | None:
        if len(self._t) < MIN_MEAS or len(cmd_t) < MIN_MEAS:
            return None
        mt = np.fromiter(self._t, dtype=np.float64, count=len(self._t))
        keep = mt >= mt[-1] - WINDOW
        mt = mt[keep]
        mv = np.array(self._v, dtype=np.float64)[keep]
        period = _period(cmd_t)
        if period is None or len(mt) < MIN_MEAS:
            return None
        lags = np.arange(max(self.lo, MIN_LAG_PERIODS * period), self.hi + 0.5 * period, period)
        if len(lags) < 3:
            return None
        # nearest command to each (measurement stamp - lag); only measurements with one close by
        target = mt[None, :] - lags[:, None]
        j = np.clip(np.searchsorted(cmd_t, target), 1, len(cmd_t) - 1)
        left = cmd_t[j - 1]
        j = np.where(target - left < cmd_t[j] - target, j - 1, j)
        ok = np.all(np.abs(cmd_t[j] - target) <= 0.5 * period + 1e-9, axis=0)
        ok = ok[1:] & ok[:-1] & (np.diff(mt) <= 1.5 * period)  # consecutive pairs only
        if ok.sum() < MIN_MEAS:
            return None
        du = np.diff(cmd_u[j], axis=1)[:, ok]  # (lags, pairs, axes)
        dv = np.diff(mv, axis=0)[ok]  # (pairs, axes)
        du = du - du.mean(axis=1, keepdims=True)
        dv = dv - dv.mean(axis=0)
        su = np.sqrt(np.mean(du * du, axis=(0, 1)))  # per axis, over every lag
        sv = np.sqrt(np.mean(dv * dv, axis=0))
        axes = (su > 1e-9) & (sv > 1e-9)
        if not axes.any():
            return None  # standing still: nothing to line up
        zu = du[:, :, axes] / su[axes]
        zv = dv[:, axes] / sv[axes]
        n = zv.size
        r = np.einsum("lpa,pa->l", zu, zv) / np.sqrt(np.einsum("lpa,lpa->l", zu, zu) * float(np.sum(zv * zv)))
        k = int(np.argmax(r))
        if r[k] * math.sqrt(n) < Z_MIN:
            return None
        offset = 0.0
        if 0 < k < len(r) - 1:
            a, b, c = r[k - 1], r[k], r[k + 1]
            den = a - 2 * b + c
            if den < 0:
                offset = 0.5 * (a - c) / den
        return float(lags[k] + offset * period)


def _period(t: np.ndarray) -> float | None:
    if len(t) < 3:
        return None
    d = np.diff(t)
    d = d[d > 0]
    return float(np.median(d)) if len(d) else None
