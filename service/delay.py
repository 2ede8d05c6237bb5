"""The command -> measurement delay τ of one robot, measured online from its own traffic.

A robot executes the command it received τ_cmd after it was sent and the measurement of that motion
is stamped τ_meas later, so on the sender's clock the measured velocity follows the commanded one
(v_des + Δv actually applied) by τ = τ_cmd + τ_meas, smoothed by the robot's own response. The
estimator explains each window of measurements by the commands through a dead time L and a first
order lag T (the motors), ``v_meas(t) ≈ G·y(t − L) + b`` with ``y`` the commands low-passed with
time constant T and G a full gain matrix (every measured axis on every commanded axis), and keeps
the (T, L) of the best Gaussian log-likelihood, n·Σ log(unexplained / total variance) over the
measured axes, summed over the recent windows with forgetting. Modelling T is what makes L the dead
time: fitting the delay alone also absorbs the motors' lag. The lag's response is tried in two
forms, the velocity at the end of a command's period and its mean over that period (a velocity
from two successive poses, or from encoder counts, is such a mean): one form alone fits the other
kind of measurement best with L off by up to half a period, which is where τ would flip between two
lags. The gain matrix is what keeps a robot whose axes couple (unequal wheels) from reading as a
lag: on a circle the commands rotate, and a coupling between x and y turns them like a time shift
does, which a per-axis gain cannot absorb.
The log-likelihood weighs each axis by how much of it the commands explain, so an axis the
measurement noise dominates (ω differentiated from a noisy heading) cannot outvote the others with
its variance.

Lags shorter than ``MIN_LAG_PERIODS`` command periods are not searched: an AI that steers on the
measured pose (a heading controller, position feedback) puts each frame's noise into its next
commands, and the same noise is in the velocity measured from that frame, so commands and
measurements correlate at lags of about zero whatever the robot's delay. No radio + vision link is
that fast.

Confidence: the share of the last ``VOTES`` windows whose own best lag lies within 1.5 command
periods of the estimate. ``tau = "auto"`` (docs/wire.md, "Delay") follows the estimate only while
the confidence reaches ``CONFIDENT``, towards the best lag of the summed table (whole command
periods) within [``lo``, ``hi``], straight there the first time it is confident and by at most
``MAX_STEP`` periods per window after that; once there, it moves again only for an estimate more
than ``HOLD_PERIODS`` away. :attr:`DelayEstimator.settled`
tells the pairer when samples paired with τ may be learned (service/pairer.py defers the others).
Pure: numpy only, called by the learning worker (never on the predict path).
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

WINDOW = 6.0  # s of measurements per estimate
EVERY = 2.0  # s of measurement stamps between estimates with tau = "auto"
EVERY_CHECK = 6.0  # ... and with a configured τ (the estimate only checks it: a third of the cost)
MAX_FIT = 600  # measurements per window fitted at most (evenly thinned beyond 100 Hz): bounds the cost
VOTES = 5  # windows whose agreement makes the confidence
CONFIDENT = 0.8  # share of agreeing windows before "auto" moves
MAX_STEP = 1.0  # command periods "auto" may move per window
MIN_MEAS = 100  # measurements in a window before it is used
MIN_FIT = 50  # of them usable (a command next to each lag) after thinning
MIN_LAG_PERIODS = 3  # shorter lags are not considered: see the module doc
LAG_PERIODS = (0, 1, 1.5, 2, 2.5, 3, 4, 5, 6.5, 8)  # first-order time constants tried, in command periods
# ... each as the velocity at the end of a command's period and as its mean over that period
RESPONSES = tuple((k, mean) for k in LAG_PERIODS for mean in (False, True) if k or not mean)
MEMORY = 30.0  # s: windows this old weigh 1/e in the estimate
AGREE_PERIODS = 1.5  # a window agrees with the estimate when its best lag is this close
HOLD_PERIODS = 0.75  # a settled τ moves only for an estimate farther than this (command periods)
GIVE_UP_WINDOWS = 15  # "auto" not confident for this many windows in a row: τ in use counts as settled


@dataclass(frozen=True, slots=True)
class DelayState:
    estimate: float | None
    """the dead time that best explains the recent windows (s), None until one was usable"""
    confidence: float
    """share of the last VOTES windows within AGREE_PERIODS command periods of the estimate"""
    period: float | None
    """median command interval seen (s)"""
    windows: int
    """windows evaluated (a clock step's reset keeps the count)"""


class DelayEstimator:
    """One robot's τ estimate; ``add`` each measurement, ``update`` when it says so."""

    def __init__(self, tau: float, n_axes: int, *, auto: bool = False, lo: float = 0.0,
                 hi: float | None = None, capacity: int = 2048, every: float | None = None) -> None:
        self.configured = float(tau)
        self.auto = bool(auto)
        self.n_axes = n_axes
        self.lo = float(lo)
        self.hi = float(hi) if hi is not None else max(2.0 * tau, tau + 0.1)
        self.every = float(every) if every is not None else (EVERY if auto else EVERY_CHECK)
        self.tau = float(tau)
        """the τ pairing uses: the configured one, or with auto the estimate once confident"""
        # the measurements, in a ring of plain arrays: kept Python lists would be thousands of
        # objects per robot for the cyclic garbage collector to walk (service/pairing.py)
        self._tbuf = np.zeros(capacity)
        self._vbuf = np.zeros((capacity, n_axes))
        self._n = 0  # measurements held (<= capacity)
        self._end = 0  # ring index of the next write
        self._last_t = -math.inf
        self._votes: deque[float] = deque(maxlen=VOTES)
        self._sum: np.ndarray | None = None  # score tables summed with forgetting
        self._lags: np.ndarray | None = None
        self._best = self.tau  # the lag of the summed table's minimum (whole periods)
        self._settled = not self.auto
        self._has_settled = self._settled  # once settled on a confident estimate, τ moves in steps of MAX_STEP periods
        self._unconfident = 0  # windows since the last confident one (or the start)
        self._next = -math.inf
        self.state = DelayState(None, 0.0, None, 0)

    @property
    def settled(self) -> bool:
        """Whether measurements paired by time with :attr:`tau` are worth learning now: always with
        a configured τ; with auto once τ reached a confident estimate (or after ``GIVE_UP_WINDOWS``
        windows in a row that gave none: then τ as it is), and not while τ moves towards a new
        estimate in several steps. A label paired a few periods off teaches the model the lag."""
        return self._settled

    def reset(self) -> None:
        """Forget the measurements (a clock step: old stamps no longer compare); keep τ in use."""
        self._n = self._end = 0
        self._last_t = -math.inf
        self._next = -math.inf
        self._votes.clear()

    def add(self, t: float, v_meas: list[float]) -> bool:
        """Remember one measurement; True when an estimate is due (call :meth:`update`)."""
        if t < self._last_t:
            return False  # out of order: the window stays sorted
        self._last_t = t
        i = self._end
        self._tbuf[i] = t
        self._vbuf[i] = v_meas
        cap = len(self._tbuf)
        self._end = (i + 1) % cap
        if self._n < cap:
            self._n += 1
        if self._next == -math.inf:
            self._next = t + self.every
        if t >= self._next:
            self._next = t + self.every
            return True
        return False

    def update(self, cmd_t: np.ndarray, cmd_u: np.ndarray) -> DelayState:
        """One estimate from the measurement window and the commands (stamps, v_cmd applied)."""
        st = self.state
        period = _period(cmd_t) or st.period
        table = self._window_table(cmd_t, cmd_u, period)
        estimate, confidence = st.estimate, st.confidence
        if table is not None:
            lags, score = table
            if self._sum is None or self._sum.shape != score.shape or self._lags is None \
                    or not np.allclose(self._lags, lags):
                self._sum, self._lags = np.zeros_like(score), lags
            self._sum = self._sum * math.exp(-self.every / MEMORY) + score
            self._votes.append(float(lags[np.unravel_index(np.argmin(score), score.shape)[1]]))
            estimate = _refined_min(lags, self._sum)
            self._best = float(lags[np.unravel_index(np.argmin(self._sum), self._sum.shape)[1]])
            votes = np.array(self._votes)
            confidence = float(np.sum(np.abs(votes - estimate) <= AGREE_PERIODS * period + 1e-9)) / VOTES
        self.state = DelayState(estimate, confidence, period, st.windows + 1)
        if self.auto and estimate is not None and period and confidence >= CONFIDENT:
            # the best lag on the grid of whole periods, not the refined estimate rounded: between
            # two commands a τ could leave every measurement farther than the pairing tolerance
            # from both (tolerance < half a period), and the valley is lopsided (a lag longer than
            # the dead time is partly explained by a shorter time constant, a shorter one is not),
            # which pulls the refined minimum towards the longer side
            # before the first settle nothing is paired by time with τ (the pairer defers), so there
            # is nothing for steps to keep smooth, and stepping only keeps the robot from learning
            step = MAX_STEP * period if self._has_settled else math.inf
            target = min(max(self._best, self.lo), self.hi)
            if self._settled and abs(estimate - self.tau) <= HOLD_PERIODS * period:
                # a delay between two commands' lags would otherwise flip τ between them with the
                # noise of the estimate, and every flip pairs a stretch of samples one period off
                target = self.tau
            self.tau = target if abs(target - self.tau) <= step else self.tau + math.copysign(step, target - self.tau)
            self._settled = abs(target - self.tau) <= 1e-9
            self._has_settled |= self._settled
            self._unconfident = 0
        elif self.auto:
            self._unconfident += 1
            if self._unconfident >= GIVE_UP_WINDOWS:
                # no confident estimate for long: τ as it is counts, and the first confident one
                # is still gone to straight (what was learned meanwhile was paired without one)
                self._settled = True
        return self.state

    def _window_table(self, cmd_t: np.ndarray, cmd_u: np.ndarray, period: float | None
                      ) -> tuple[np.ndarray, np.ndarray] | None:
        """(lags, minus the log-likelihood per (time constant, lag)) of the current window, or None."""
        if period is None or self._n < MIN_MEAS or len(cmd_t) < MIN_MEAS:
            return None
        order = (np.arange(self._end - self._n, self._end)) % len(self._tbuf)  # oldest first
        mt = self._tbuf[order]
        order = order[mt >= mt[-1] - WINDOW]
        order = order[:: max(1, -(-len(order) // MAX_FIT))]
        mt = self._tbuf[order]
        mv = self._vbuf[order]
        lags = np.arange(max(self.lo, MIN_LAG_PERIODS * period), self.hi + 0.5 * period, period)
        if len(lags) < 3 or len(mt) < MIN_MEAS:
            return None
        # nearest command to each (measurement stamp - lag); only measurements with one close by,
        # and only once the low-pass has seen enough commands before them
        target = mt[None, :] - lags[:, None]
        j = np.clip(np.searchsorted(cmd_t, target), 1, len(cmd_t) - 1)
        j = np.where(target - cmd_t[j - 1] < cmd_t[j] - target, j - 1, j)
        ok = np.all(np.abs(cmd_t[j] - target) <= 0.5 * period + 1e-9, axis=0)
        ok &= (mt - lags[-1]) >= cmd_t[0] + 8 * max(LAG_PERIODS) * period
        j = j[:, ok]
        v = mv[ok]
        if len(v) < MIN_FIT:
            return None
        v = v - v.mean(axis=0)
        vv = np.sum(v * v, axis=0)
        out_axes = vv > 1e-12
        in_axes = np.ptp(cmd_u, axis=0) > 1e-9
        if not out_axes.any() or not in_axes.any():
            return None
        v, vv = v[:, out_axes], vv[out_axes]
        u = cmd_u[:, in_axes]
        eye = np.eye(u.shape[1])
        # every (response, lag) at once: (responses, lags, measurements, commanded axes)
        y = np.stack([_low_pass(u, k, mean) for k, mean in RESPONSES])[:, j]
        y -= y.mean(axis=2, keepdims=True)
        # every measured axis on every commanded axis (a gain matrix): a robot whose axes couple
        # (unequal wheels) turns a circle's commands, and a per-axis fit reads that rotation as a lag
        yt = y.swapaxes(2, 3)
        c = yt @ y  # (responses, lags, commanded, commanded)
        b = yt @ v  # (responses, lags, commanded, measured)
        ridge = 1e-9 * np.trace(c, axis1=2, axis2=3)[..., None, None] + 1e-300
        explained = np.sum(b * np.linalg.solve(c + ridge * eye, b), axis=2)
        resid = np.clip(vv - explained, 1e-9 * vv, vv)
        # the Gaussian log-likelihood of the fit (up to constants): an axis the noise dominates
        # (ω measured from the heading) weighs by how much it explains, not by its variance
        score = len(v) * np.sum(np.log(resid / vv), axis=2)
        return lags, score


def _low_pass(u: np.ndarray, periods: float, mean: bool = False) -> np.ndarray:
    """A first-order lag of time constant ``periods`` command periods driven by the commands, each
    held over its period, per column (causal FIR): its value at the end of each period, or with
    ``mean`` its mean over the period. A velocity measured from two successive poses (or encoder
    counts) is such a mean, so the command of the period itself already shows in it; one sampled
    from a filter is closer to the value. The fit tries both: the likelihood picks."""
    if periods == 0:
        return u
    a = math.exp(-1.0 / periods)
    n = math.ceil(8 * periods)  # a^n < 4e-4: the kernel is cut there
    if mean:
        g = periods * (1.0 - a)  # share of the period's mean still owed to the earlier commands
        kernel = np.empty(n)
        kernel[0] = 1.0 - g
        kernel[1:] = g * (1.0 - a) * a ** np.arange(n - 1)
    else:
        kernel = (1.0 - a) * a ** np.arange(n)
    kernel /= kernel.sum()
    out = np.empty_like(u)
    for c in range(u.shape[1]):
        out[:, c] = np.convolve(u[:, c], kernel)[: len(u)]
    return out


def _refined_min(lags: np.ndarray, table: np.ndarray) -> float:
    """The lag of the table's minimum, refined between grid points by a parabola."""
    row, k = np.unravel_index(np.argmin(table), table.shape)
    r = table[row]
    if 0 < k < len(r) - 1:
        a, b, c = r[k - 1], r[k], r[k + 1]
        den = a - 2 * b + c
        if den > 0:
            return float(lags[k] + 0.5 * (a - c) / den * (lags[1] - lags[0]))
    return float(lags[k])


def _period(t: np.ndarray) -> float | None:
    if len(t) < 3:
        return None
    d = np.diff(t)
    d = d[d > 0]
    return float(np.median(d)) if len(d) else None
