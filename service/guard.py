"""The do-no-harm guard: per axis, how much of the learner's Δv to apply, from evidence.

For every learned sample the compensator knows, per axis (normalised by the output bounds):

* ``p``  — what the model predicts for the sample's state now, before learning it (prequential:
  the model is scored on data it has not seen);
* ``e0`` — the error the robot would have had without compensation. In a unit-gain loop a Δv
  added to the command moves the measured velocity by Δv, so e0 = ε − Δv (the Δv the compensator
  credits the robot with: the Δv applied, through its label filter).

Applying g·p would then have left the error e0 + g·p. Over an exponentially weighted window the
mean square of that is S_ee + 2g·S_ep + g²·S_pp, least at g* = −S_ep / S_pp, and below the
uncompensated S_ee for every g in (0, 2g*). The guard applies

    g = clip(min(g*, 2·(g* − z·se(g*))), 0, 1)

g* − z·se is a lower confidence bound on g*, so g stays below twice it: no harm with confidence,
and the full estimate g* once the evidence is strong (taking the bound itself would give away
part of a good model for ever on a noisy axis). While evidence is thin (few samples, or a model
whose predictions do not line up with the errors) g stays near 0 and compensation is ramped in
as the evidence grows; on an axis where the model stops helping g falls back towards 0, and it
rises again when the model helps. (The exponential window's effective size is about twice its nominal one, so the
standard error errs large and the bound is conservative: the effective z is about 1.4 × z.)
While ``coupled`` (the compensator's joint ramp-in, ``guard_joint_ramp``), every axis gets the
smallest axis's gain. The gain is also held at or below the same bound taken over the recent
window alone (the last
fifth of the window, with ``recent_z`` standard errors): a change that makes the model harm now (a
repaired wheel that the model still compensates) shows there first, while the whole window still
vouches for the model.
Samples are correlated in time (a 100 Hz stream of a smooth motion), so the
standard error counts ``correlation`` consecutive samples as one, and the gain stays 0 until the
window holds more than two such independent samples.

With ``block`` > 1 the standard errors come from the means of ``block`` consecutive active
samples instead (g* still from every sample; with the zero rule a block can span a stop), each
block counted as at least one independent sample. A velocity measured from successive poses carries
the poses' noise differentiated: the noise of consecutive samples cancels in their mean (the mean
of ten holds the pose noise over ten periods, not over one), while the model's error, smooth
along the path, stays. Per sample that noise counts in full, and on an axis measured from a noisy
pose (ω from the heading) it can dwarf what the model corrects: the bound then keeps the gain at
0 although the model helps. The block sums advance once per block; the gain is set every sample.

Pure numpy, no I/O; the state round-trips through ``get_state``/``from_state``.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from ffcomp.service.errors import ConfigError, StateError


CORRELATION = 10.0
"""consecutive samples counted as one independent sample in the standard error"""
RECENT_FRACTION = 0.2
"""the recent window's length as a fraction of the guard window"""
RESPONSE = 1.0
"""default time constant (samples) of the robot's response to a Δv, as the guard models it; 1 = at once"""
CHANGE_Z = 3.0
"""default: standard errors of the difference between the recent and the whole window's g* that
count as a change; 0 = never"""
RECENT_Z = 1.0
"""default: standard errors below the recent window's estimate that bound the gain too; 0 = no bound"""
GUARD_WINDOW_MIN = 5.0 * CORRELATION
"""a shorter window never holds enough independent samples for the gain to open"""


class HarmGuard:
    def __init__(self, n_axes: int, window: float = 500.0, z: float = 2.0, response: float = RESPONSE,
                 change_z: float = CHANGE_Z, correlation: float = CORRELATION, recent_z: float = RECENT_Z,
                 block: int = 1) -> None:
        if not window >= 1.0 or not np.isfinite(window):
            raise ConfigError(f"guard_window must be a number of samples >= 1, got {window!r}")
        if not z >= 0.0 or not np.isfinite(z):
            raise ConfigError(f"guard_z must be >= 0, got {z!r}")
        if not response >= 1.0 or not np.isfinite(response):
            raise ConfigError(f"guard_response must be a number of samples >= 1 (1: at once), got {response!r}")
        if not change_z >= 0.0 or not np.isfinite(change_z):
            raise ConfigError(f"guard_change_z must be >= 0 (0: never), got {change_z!r}")
        if not recent_z >= 0.0 or not np.isfinite(recent_z):
            raise ConfigError(f"guard_recent_z must be >= 0 (0: no bound from the recent window), got {recent_z!r}")
        if not correlation >= 1.0 or not np.isfinite(correlation):
            raise ConfigError(f"guard correlation must be >= 1 sample, got {correlation!r}")
        if isinstance(block, bool) or not isinstance(block, int) or not 1 <= block <= window:
            raise ConfigError(f"guard_block must be a whole number of samples in [1, guard_window], got {block!r}")
        self.n_axes = n_axes
        self.beta = 1.0 - 1.0 / float(window)
        self.z = float(z)
        self.response = float(response)
        self.change_z = float(change_z)
        self.recent_z = float(recent_z)
        # the low-pass makes consecutive scored samples alike for longer (an EMA of time constant s
        # spreads a sample over about 2s), so fewer of them are independent
        self.correlation = float(correlation)
        self.beta_recent = 1.0 - 1.0 / max(float(window) * RECENT_FRACTION, 2.0 * self.correlation + 1.0)
        self.block = block
        # in the block sums a block is one independent sample at least (a block longer than
        # `correlation` is still one: its mean has one value)
        self.block_correlation = max(self.correlation, float(block))
        # the windows' decay over one block (a block advances the sums once, by `block` samples)
        self.beta_block = self.beta ** block
        self.beta_recent_block = self.beta_recent ** block
        self.coupled = False
        """every axis gets the smallest axis's gain (the compensator sets it while compensation ramps in)"""
        self.reset()

    def reset(self) -> None:
        n = self.n_axes
        self.s_ee = np.zeros(n)
        self.s_ep = np.zeros(n)
        self.s_pp = np.zeros(n)
        self.weight = np.zeros(n)
        """Σ βᵏ over the samples seen, per axis (the window's effective size)"""
        self.realised = np.zeros((2, n))
        """Δv_applied and the prediction p as the robot would have realised them (first-order lag)"""
        self.recent = np.zeros((4, n))
        """the same four sums (s_ee, s_ep, s_pp, weight) over the recent window"""
        self.changes = np.zeros(n, dtype=np.int64)
        """per axis: times the recent evidence disagreed with the window's and replaced it"""
        self.block_sums = np.zeros((8, n))
        """block > 1: the four sums over block means, whole window (rows 0–3) and recent (rows 4–7)"""
        self.pending = np.zeros((3, n))
        """the block being gathered (block > 1): sums of e0 and p, and its sample count, per axis"""
        self._block_estimates: tuple[tuple[np.ndarray, np.ndarray], ...] | None = None
        """the standard errors and evidence of the block sums (whole, recent), until they change"""
        self.gain = np.zeros(n)
        self.gain_list: list[float] = [0.0] * n
        """the same gains as Python floats, for the predict hot path"""

    def observe(self, e0: np.ndarray, p: np.ndarray, active: np.ndarray, dva: np.ndarray | None = None) -> None:
        """One sample: counterfactual error e0 = ε − Δv, prediction p, the Δv credited to the robot
        (all normalised), and on which axes the sample counts (an axis whose Δv would have been
        forced to zero tells nothing). With a response time, the robot is taken to realise a Δv
        through a first-order lag: e0 = ε − lag(Δv), and the model is scored by lag(p), what
        applying it would have changed."""
        on = active.astype(np.float64)
        if self.response > 1.0:
            dva = np.zeros_like(e0) if dva is None else dva
            self.realised += on / self.response * (np.array([dva, p]) - self.realised)
            e0, p = e0 + dva - self.realised[0], self.realised[1].copy()
        b = np.where(active, self.beta, 1.0)
        self.s_ee = b * self.s_ee + on * e0 * e0
        self.s_ep = b * self.s_ep + on * e0 * p
        self.s_pp = b * self.s_pp + on * p * p
        self.weight = b * self.weight + on
        br = np.where(active, self.beta_recent, 1.0)
        self.recent = br * self.recent + on * np.array([e0 * e0, e0 * p, p * p, np.ones_like(p)])
        if self.block > 1:
            self._gather(e0, p, active)
        # each window's estimate once per sample: the change test and the gain both use them
        whole = self._whole()
        recent = self._recent()
        if self.change_z > 0.0 and self._drop_changed(whole, recent):
            whole = self._whole()
        self._set_gain(whole, recent)

    def _gather(self, e0: np.ndarray, p: np.ndarray, active: np.ndarray) -> None:
        """Add an active sample to the block; a full block's means go into the block sums."""
        q = self.pending
        if active.all():  # the compensator's case: every axis counts, or none
            q[0] += e0
            q[1] += p
            q[2] += 1.0
        elif not active.any():
            return
        else:  # an inactive axis's block is left as it is (not even + 0.0, which would turn a -0.0 sum)
            q[0] = np.where(active, q[0] + e0, q[0])
            q[1] = np.where(active, q[1] + p, q[1])
            q[2] = np.where(active, q[2] + 1.0, q[2])
        full = q[2] >= self.block
        if not full.any():
            return
        n = float(self.block)
        e0, p = q[0] / n, q[1] / n
        on = full * n
        sums = on * np.array([e0 * e0, e0 * p, p * p, np.ones_like(p)])
        bs = self.block_sums
        # an axis whose block is not full is left as it is (not even + 0.0)
        bs[:4] = np.where(full, self.beta_block * bs[:4] + sums, bs[:4])
        bs[4:] = np.where(full, self.beta_recent_block * bs[4:] + sums, bs[4:])
        q[:, full] = 0.0
        self._block_estimates = None

    def block_sums_changed(self) -> None:
        """Forget the block sums' estimates: for code that changes ``block_sums`` in place (the
        compensator's compiled step)."""
        self._block_estimates = None

    def _whole(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self._window((self.s_ee, self.s_ep, self.s_pp, self.weight), 0)

    def _recent(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self._window(tuple(self.recent), 1)

    def _window(self, sums: tuple[np.ndarray, ...], which: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(g*, its standard error, evidence) of one window (0: whole, 1: recent): with blocks, g*
        from the samples and the standard error from the block means, evidence where both have it."""
        if self.block == 1:
            return _estimate(*sums, self.correlation)
        g_star, _, ok = _estimate(*sums, self.correlation)
        if self._block_estimates is None:  # they change once per block
            bs = self.block_sums
            c = self.block_correlation
            self._block_estimates = (_estimate(*bs[:4], c)[1:], _estimate(*bs[4:], c)[1:])
        se, ok_blocks = self._block_estimates[which]
        return g_star, se, ok & ok_blocks

    def _drop_changed(self, whole: tuple[np.ndarray, ...], recent: tuple[np.ndarray, ...]) -> bool:
        """Where the recent window's g* differs from the whole window's by more than CHANGE_Z
        standard errors, the robot (or the model) changed: the window keeps only the recent evidence,
        so that evidence from before the change (e.g. a failed wheel, since repaired) no longer
        vouches for a compensation that now harms. True if any axis changed."""
        (g_all, se_all, ok_all), (g_new, se_new, ok_new) = whole, recent
        changed = ok_all & ok_new & (np.abs(g_new - g_all) > self.change_z * np.hypot(se_all, se_new))
        if not changed.any():
            return False
        self.changes += changed
        self.s_ee, self.s_ep, self.s_pp, self.weight = (np.where(changed, r, a) for r, a in zip(
            self.recent, (self.s_ee, self.s_ep, self.s_pp, self.weight)))
        if self.block > 1:
            self.block_sums[:4] = np.where(changed, self.block_sums[4:], self.block_sums[:4])
            self._block_estimates = None
        return True

    def settle(self) -> None:
        """The gains of a compensator that stops learning: the whole window's alone. The recent
        window's bound answers a change while evidence of it comes in; a frozen model gets no more,
        and its gains must not keep a dip of the moment it was frozen (a corner of its path)."""
        self._set_gain(self._whole(), None)

    def refresh(self) -> None:
        """The gains again from the evidence, the recent window's bound included (learning resumes)."""
        self._set_gain(self._whole(), self._recent())

    def _set_gain(self, whole: tuple[np.ndarray, ...], recent: tuple[np.ndarray, ...] | None) -> None:
        g_star, se, ok = whole
        g = _bound(g_star, se, self.z)
        g[~ok | ~np.isfinite(g)] = 0.0
        if recent is not None and self.recent_z > 0.0:
            # the recent window's own bound, where it holds evidence (before, it is the whole window)
            r_star, r_se, r_ok = recent
            r = _bound(r_star, r_se, self.recent_z)
            r[~np.isfinite(r)] = 0.0
            g = np.where(r_ok, np.minimum(g, r), g)
        if self.coupled:
            g = np.full_like(g, g.min())
        self.gain = g
        self.gain_list = g.tolist()

    # ------------------------------------------------------------------ reporting and state
    def summary(self) -> dict[str, Any]:
        """Per axis: applied gain, the would-be RMS errors (normalised) without and with the
        model's full Δv, and the window's effective size."""
        w = np.maximum(self.weight, 1e-300)
        rms_off = np.sqrt(self.s_ee / w)
        rms_full = np.sqrt(np.maximum(self.s_ee + 2 * self.s_ep + self.s_pp, 0.0) / w)
        return {"gain": self.gain_list, "rms_uncompensated": rms_off.tolist(),
                "rms_full_model": rms_full.tolist(), "evidence": self.weight.tolist(),
                "changes": self.changes.tolist()}

    def get_state(self) -> dict[str, Any]:
        return {"s_ee": self.s_ee.tolist(), "s_ep": self.s_ep.tolist(), "s_pp": self.s_pp.tolist(),
                "weight": self.weight.tolist(), "realised": self.realised.tolist(), "recent": self.recent.tolist(),
                "changes": self.changes.tolist(), "block_sums": self.block_sums.tolist(),
                "pending": self.pending.tolist()}

    def set_state(self, state: dict[str, Any]) -> None:
        try:
            arrays = {k: np.asarray(state[k], dtype=np.float64) for k in ("s_ee", "s_ep", "s_pp", "weight")}
        except (KeyError, TypeError, ValueError) as exc:
            raise StateError(f"cannot restore guard state: {exc!r:.120}") from None
        for k, a in arrays.items():
            if a.shape != (self.n_axes,) or not np.isfinite(a).all():
                raise StateError(f"guard state {k} must be {self.n_axes} finite numbers, got {state[k]!r:.80}")
        # the realised Δv, the recent window, the change count and the blocks came later: a state
        # without them restores with them empty
        extra: dict[str, np.ndarray] = {}
        for k, shape in (("realised", (2, self.n_axes)), ("recent", (4, self.n_axes)), ("changes", (self.n_axes,)),
                         ("block_sums", (8, self.n_axes)), ("pending", (3, self.n_axes))):
            try:
                a = np.asarray(state.get(k, np.zeros(shape)), dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise StateError(f"cannot restore guard state {k}: {exc!r:.120}") from None
            if a.shape != shape or not np.isfinite(a).all():
                raise StateError(f"guard state {k} must be {shape} finite numbers, got {state[k]!r:.80}")
            extra[k] = a
        pending = extra["pending"]
        counts = pending[2]
        if not (((counts >= 0) & (counts < self.block) & (counts == np.floor(counts))).all()
                and not pending[:2, counts == 0].any()):
            raise StateError(f"guard state pending: its counts must be whole numbers below guard_block "
                             f"({self.block}), with empty sums where 0, got {state['pending']!r:.80}")
        self.s_ee, self.s_ep, self.s_pp, self.weight = (arrays[k] for k in ("s_ee", "s_ep", "s_pp", "weight"))
        self.realised, self.recent = extra["realised"], extra["recent"]
        self.changes = extra["changes"].astype(np.int64)
        self.block_sums, self.pending = extra["block_sums"], pending
        self._block_estimates = None
        self.refresh()

    def copy(self) -> "HarmGuard":
        out = HarmGuard.__new__(HarmGuard)
        out.__dict__.update(self.__dict__)
        for k in ("s_ee", "s_ep", "s_pp", "weight", "gain", "recent", "changes", "realised", "block_sums", "pending"):
            setattr(out, k, getattr(self, k).copy())
        out.gain_list = list(self.gain_list)
        return out


def _bound(g_star: np.ndarray, se: np.ndarray, z: float) -> np.ndarray:
    """The gain a window's estimate allows: below twice its lower confidence bound, in [0, 1]."""
    return np.clip(np.minimum(g_star, 2.0 * (g_star - z * se)), 0.0, 1.0)


def _estimate(s_ee: np.ndarray, s_ep: np.ndarray, s_pp: np.ndarray, weight: np.ndarray,
              correlation: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(g*, its standard error, whether there is evidence) per axis, from one window's sums."""
    s_pp_pos = np.maximum(s_pp, 1e-300)
    g_star = -s_ep / s_pp_pos
    # residual variance of e0 + g*·p per sample, and the standard error of g* with every
    # `correlation` samples counted as one; below two independent samples' worth, no evidence
    resid = np.maximum(s_ee - s_ep * s_ep / s_pp_pos, 0.0)
    dof = weight - 2.0 * correlation
    se = np.sqrt(resid / np.maximum(dof, 1.0) * correlation / s_pp_pos)
    return g_star, se, (s_pp > 0.0) & (dof > 0.0)
