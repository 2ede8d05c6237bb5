"""The adaptive compensation feedforward controller (paper §3; the sign of ε as in README, "The controller").

State      s(t) = [v_des(t), a_des(t), extra(t)]              (a_des only if ``use_acc``)
Prediction v_cmd(t) = v_des(t) + Δv,  Δv = π(s(t))            (zero before learning)
Error      ε = v_meas(t+τ) − v_des(t)
Label      Δv⁺ = Δv_credited(t) − k ⊙ clip(ε, ±error_clip),  clipped to ±output_bounds

Δv_credited is the Δv applied through a first-order filter: each sample moves it 1/R of the way
to the Δv applied, R = ``label_filter`` (1: the Δv applied itself). Learning from the label is an
iteration on Δv through the robot's response; unfiltered, it stops contracting once the
measurement's timing is off by half a period (pairing to the nearest command, a velocity that is
the mean over its period), and the parts of Δv the robot cannot follow (a figure-eight, where Δv
turns fast) wind up. docs/learning.md gives the analysis.

The learner sees normalised data: x̃ = s ⊘ input_bounds and ỹ = Δv ⊘ output_bounds (as the
original ROS code does for every learner), so learner hyper-parameters are dimensionless.

Two optional parts around the learner (both on in the ssl_omni preset):

* a fast linear residual (``residual_lam`` > 0): an RLS with short memory learns what the learner
  still gets wrong, ỹ − learner(x̃), and its prediction is added to the learner's. The learner keeps
  its long memory of the non-linear part; the residual follows slow drift (wear, a sagging
  battery) and steps (a new floor) within a few seconds, and fades as the learner catches up.
* the do-no-harm guard (``guard``, :mod:`ffcomp.service.guard`): per axis, Δv is scaled by a gain in
  [0, 1] estimated from the evidence that compensating helps; after ``min_samples`` it ramps
  compensation in instead of switching it on at once, and withdraws it on an axis where it stops
  helping.

Pure: no I/O, no clock, no threads. Time alignment (which measurement answers which command)
is the caller's job (:mod:`ffcomp.service.pairing`).
"""
from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from ffcomp.service.errors import ConfigError, InputError, StateError
from ffcomp.service.guard import GUARD_WINDOW_MIN, HarmGuard
from ffcomp.service.learners import Learner, from_state, make
from ffcomp.service.learners.base import check_positive_array
from ffcomp.service.learners.rls import MAX_ABS as RLS_MAX_ABS

_ERR_WINDOW = 100  # samples in the running error statistic reported by summary()
GOOD_EVERY = 500  # learned samples between copies of the model as its last good state
_ERR_STAT_MAX = 1e150  # |ε| beyond this counts as this in the running statistic (no overflow)
SETTINGS_ADDED_LATER: dict[str, Any] = {"guard_response": 1.0, "guard_change_z": 0.0, "guard_recent_z": 0.0,
                                       "label_filter": 1.0, "guard_joint_ramp": False, "guard_block": 1}
"""settings added after state format 2, with the values that behave as the code did without them"""


@dataclass(frozen=True)
class CompensatorSettings:
    """Per robot class. Per-axis values accept one number (broadcast) or one per axis."""

    n_axes: int = 3
    """number of velocity axes (SSL omni: vx, vy, ω → 3; tracked: v, ω → 2)"""
    use_acc: bool = True
    """include a_des in the learner input"""
    n_extra: int = 0
    """number of extra inputs (e.g. IMU roll and pitch → 2)"""
    input_bounds: Sequence[float] | float = 1.0
    """per learner input (v axes, then a axes, then extras): s is divided by these"""
    output_bounds: Sequence[float] | float = 1.0
    """per axis: |Δv| never exceeds these; labels are divided by them"""
    error_clip: Sequence[float] | float = 1.0
    """per axis: ε is clipped to ±error_clip before the label is formed"""
    k: Sequence[float] | float = 1.0
    """per axis adaptation rate, in (0, 1] for a convergent iteration"""
    zero_if_v_des_zero: bool = True
    """force Δv = 0 while v_des is exactly zero (no creep at standstill)"""
    min_samples: int = 500
    """no compensation until the learner has seen this many samples"""
    guard: bool = True
    """scale Δv per axis by the do-no-harm guard's gain (service/guard.py); False: apply it whole"""
    guard_window: float = 500.0
    """samples in the guard's exponentially weighted evidence window"""
    guard_z: float = 2.0
    """how many standard errors below its estimate the guard's gain is taken (0: the estimate)"""
    guard_response: float = 1.0
    """samples: the robot's response time to a Δv as the guard models it (a first-order lag), so a Δv
    that changes faster than the robot follows is credited only with what the robot realised of
    it; 1 = the robot follows at once (the unit-gain loop). It acts on the Δv the label filter
    credits, so with label_filter > 1 the two lags add up"""
    guard_change_z: float = 3.0
    """the guard drops its older evidence on an axis when the recent window's estimate differs from
    the whole window's by this many standard errors (the robot changed, e.g. a wheel was repaired);
    0 = never"""
    guard_recent_z: float = 1.0
    """the guard's gain also stays at or below its bound over the recent window alone, this many
    standard errors below that window's estimate (a model that harms since a change is cut back
    before the whole window shows it); 0 = no bound from the recent window"""
    guard_block: int = 1
    """samples: the guard's standard errors are taken over the means of this many consecutive
    samples, in which the noise of a velocity measured from successive poses cancels
    (service/guard.py); 1 = per sample"""
    guard_joint_ramp: bool = True
    """for the first guard_window samples after min_samples every axis gets the smallest axis's
    gain, so that compensation ramps in on all axes together: compensating one axis changes
    another's error (xy faster on a worn wheel turns the robot more), which that axis's guard cannot
    credit to the other while its own evidence is still thin. Afterwards the gains are per axis
    again, so an axis with nothing to learn holds the others back for one window only"""
    residual_lam: float = 0.0
    """forgetting factor λ of the fast linear residual stacked on the learner (memory ≈ 1/(1 − λ)
    samples); 0 = no residual"""
    label_filter: float = 1.0
    """R ≥ 1: the label and the guard credit the robot with the Δv applied through a first-order
    filter, each sample given to learn (frozen ones too) moving the credited Δv 1/R of the way to
    the Δv applied; 1 = unfiltered, the original controller's label (the default here, for a
    plant that follows at once). The presets use 1.5, which keeps learning contracting for
    timing errors up to one period on robots whose lag is 1 to 10 periods (docs/learning.md)"""

    @classmethod
    def from_recorded(cls, d: dict[str, Any]) -> "CompensatorSettings":
        """Settings as a log or a saved state recorded them: a setting added since then takes the value
        that behaves as the code did before it existed (so old logs rebuild and replay exactly)."""
        return cls.from_dict({**SETTINGS_ADDED_LATER, **d})

    @property
    def n_in(self) -> int:
        return self.n_axes * (2 if self.use_acc else 1) + self.n_extra

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "CompensatorSettings":
        """Build from a config mapping; unknown keys are a ConfigError that names them."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ConfigError(
                f"unknown compensator setting(s): {', '.join(unknown)}; known: {', '.join(sorted(names))}"
            )
        return cls(**d)

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = [float(e) for e in v] if isinstance(v, (list, tuple, np.ndarray)) else v
        return out

    def __post_init__(self) -> None:
        if not isinstance(self.n_axes, int) or isinstance(self.n_axes, bool) or self.n_axes < 1:
            raise ConfigError(f"n_axes must be a positive integer, got {self.n_axes!r}")
        if not isinstance(self.n_extra, int) or isinstance(self.n_extra, bool) or self.n_extra < 0:
            raise ConfigError(f"n_extra must be a non-negative integer, got {self.n_extra!r}")
        if not isinstance(self.min_samples, int) or isinstance(self.min_samples, bool) or self.min_samples < 0:
            raise ConfigError(f"min_samples must be a non-negative integer, got {self.min_samples!r}")
        if not isinstance(self.guard_block, int) or isinstance(self.guard_block, bool) or self.guard_block < 1:
            raise ConfigError(f"guard_block must be a positive integer (samples; 1: per sample), "
                              f"got {self.guard_block!r}")
        for name in ("use_acc", "zero_if_v_des_zero", "guard", "guard_joint_ramp"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"{name} must be true or false, got {getattr(self, name)!r}")
        check_positive_array("input_bounds", self.input_bounds, (self.n_in,))
        check_positive_array("output_bounds", self.output_bounds, (self.n_axes,))
        check_positive_array("error_clip", self.error_clip, (self.n_axes,))
        for name in ("guard_window", "guard_z", "guard_response", "guard_change_z", "guard_recent_z", "residual_lam",
                     "label_filter"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"{name} must be a finite number, got {v!r}")
        if self.guard_block > self.guard_window:
            raise ConfigError(f"guard_block ({self.guard_block}) must not exceed guard_window ({self.guard_window!r}): "
                              f"the guard's standard errors are taken over blocks within the window")
        if self.guard_window < GUARD_WINDOW_MIN or self.guard_z < 0:
            raise ConfigError(f"guard_window must be >= {GUARD_WINDOW_MIN:g} samples (the guard needs more than two "
                              f"independent samples' worth of evidence) and guard_z >= 0, got "
                              f"{self.guard_window!r}, {self.guard_z!r}")
        if self.guard_response < 1 or self.guard_change_z < 0 or self.guard_recent_z < 0:
            raise ConfigError(f"guard_response must be >= 1 sample (1: at once), guard_change_z >= 0 (0: never) and "
                              f"guard_recent_z >= 0 (0: off), got {self.guard_response!r}, {self.guard_change_z!r}, "
                              f"{self.guard_recent_z!r}")
        if not 0.0 <= self.residual_lam < 1.0:
            raise ConfigError(f"residual_lam must be in [0, 1) (0: no residual), got {self.residual_lam!r}")
        if self.label_filter < 1.0:
            raise ConfigError(f"label_filter must be >= 1 (1: unfiltered), got {self.label_filter!r}")
        k = check_positive_array("k", self.k, (self.n_axes,))
        if (k >= 2).any():  # the error contracts by |1 − k·G| per pass: k = 2 never converges (G = 1)
            raise ConfigError(f"k must be in (0, 2) per axis (the label iteration diverges beyond), got {self.k!r}")


@dataclass(frozen=True)
class Prediction:
    delta_v: np.ndarray
    """the compensation that is applied (already clipped, zero when not compensating)"""
    v_cmd: np.ndarray
    """v_des + delta_v: the command to send"""
    state: np.ndarray
    """raw learner input s = [v_des, a_des, extra]; keep it to form the label later"""
    compensating: bool
    """False while below min_samples or when Δv was forced to zero"""


@dataclass(frozen=True)
class LearnResult:
    label: np.ndarray
    """Δv⁺, clipped to the output bounds"""
    error: np.ndarray
    """ε = v_meas − v_des (unclipped)"""
    learned: bool
    """False when frozen (the label is computed but not learned)"""
    restored: bool = False
    """the model predicted a non-finite Δv for this state and was put back to its last good state
    (or a fresh one) before learning the sample"""


@dataclass
class _Stats:
    n_learned: int = 0
    n_frozen_skipped: int = 0
    err_ms: np.ndarray = field(default_factory=lambda: np.zeros(0))
    err_count: int = 0
    n_nonfinite: int = 0
    n_restored: int = 0
    """times the model went non-finite and was put back to its last good state"""
    error_clipped: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    """per axis: paired samples (learned or frozen) whose |ε| exceeded error_clip"""
    label_clipped: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    """per axis: labels cut to the output bound"""
    prediction_clipped: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    """per axis: samples whose model prediction (scored before learning, by the guard) lay beyond
    the output bound; reported as None when the guard is off (nothing scores the predictions)"""

    @classmethod
    def fresh(cls, n_axes: int) -> "_Stats":
        z = lambda: np.zeros(n_axes, dtype=np.int64)  # noqa: E731
        return cls(err_ms=np.zeros(n_axes), error_clipped=z(), label_clipped=z(), prediction_clipped=z())

    def copy(self) -> "_Stats":
        return dataclasses.replace(self, err_ms=self.err_ms.copy(), error_clipped=self.error_clipped.copy(),
                                   label_clipped=self.label_clipped.copy(),
                                   prediction_clipped=self.prediction_clipped.copy())


class Compensator:
    """One robot's controller: a learner plus the rules around it."""

    def __init__(self, learner: Learner, settings: CompensatorSettings | None = None) -> None:
        self.settings = settings or CompensatorSettings()
        s = self.settings
        if learner.n_in != s.n_in or learner.n_out != s.n_axes:
            raise ConfigError(
                f"learner has n_in={learner.n_in}, n_out={learner.n_out}; settings need "
                f"n_in={s.n_in}, n_out={s.n_axes}"
            )
        self.learner = learner
        self.frozen = False
        self._in_bounds = check_positive_array("input_bounds", s.input_bounds, (s.n_in,))
        self._out_bounds = check_positive_array("output_bounds", s.output_bounds, (s.n_axes,))
        self._out_list: list[float] = self._out_bounds.tolist()  # never mutated, like the array
        self._err_clip = check_positive_array("error_clip", s.error_clip, (s.n_axes,))
        self._k = check_positive_array("k", s.k, (s.n_axes,))
        self._zeros = np.zeros(s.n_axes)
        self._stats = _Stats.fresh(s.n_axes)
        self._dv_filtered = np.zeros(s.n_axes)
        """the label filter's output after the last sample (stays zero with label_filter = 1)"""
        self.guard = (HarmGuard(s.n_axes, s.guard_window, s.guard_z, s.guard_response, s.guard_change_z,
                                recent_z=s.guard_recent_z, block=s.guard_block) if s.guard else None)
        if self.guard is not None:
            self.guard.coupled = self._ramping(0)
        self.residual = make("rls", s.n_in, s.n_axes, lam=s.residual_lam, delta=0.1) if s.residual_lam > 0 else None
        self._good: tuple[Learner, Learner | None] | None = None
        """copies of learner and residual taken while they predicted finite values (never mutated:
        a restore copies them again, so copies of the compensator may share them)"""
        self._steps = _CompiledSteps.for_compensator(self)
        """the compiled predict and learn steps, or None (the learner has none): Python path"""

    def copy(self) -> "Compensator":
        """A copy that shares nothing mutable with this one (settings and bound vectors are never
        mutated and stay shared)."""
        out = copy.copy(self)
        out.learner = self.learner.copy()
        out.residual = self.residual.copy() if self.residual is not None else None
        out.guard = self.guard.copy() if self.guard is not None else None
        out._stats = self._stats.copy()
        out._dv_filtered = self._dv_filtered.copy()
        if self._steps is not None:
            out._steps = self._steps.copy()
        return out

    def __getstate__(self) -> dict[str, Any]:
        """For pickle (the learning process hands published models over a private socket,
        service/learning_process.py): everything but the compiled steps, which hold a module."""
        d = self.__dict__.copy()
        d["_steps"] = None
        return d

    def __setstate__(self, d: dict[str, Any]) -> None:
        self.__dict__.update(d)
        self._steps = _CompiledSteps.for_compensator(self)

    def _model(self, x: np.ndarray) -> np.ndarray:
        """The model's normalised prediction: the learner plus the residual."""
        y = self.learner.predict(x)
        if self.residual is not None:
            y = y + self.residual.predict(x)
        return y

    # ------------------------------------------------------------------ inputs
    def state_of(self, v_des: Any, a_des: Any = None, extra: Any = None) -> np.ndarray:
        """s = [v_des, a_des, extra] as one checked float vector (a_des None → zeros)."""
        s = self.settings
        v = _checked(v_des, s.n_axes, "v_des")
        parts = [v]
        if s.use_acc:
            parts.append(self._zeros if a_des is None else _checked(a_des, s.n_axes, "a_des"))
        if s.n_extra:
            if extra is None:
                raise InputError(f"extra must have {s.n_extra} values for this robot, got none")
            parts.append(_checked(extra, s.n_extra, "extra"))
        elif extra is not None and len(np.atleast_1d(extra)) != 0:
            raise InputError(f"this robot takes no extra inputs, got {extra!r:.80}")
        return np.concatenate(parts) if len(parts) > 1 else v.copy()

    # ------------------------------------------------------------------ predict
    def predict(self, v_des: Any, a_des: Any = None, extra: Any = None) -> Prediction:
        state = self.state_of(v_des, a_des, extra)
        return self.predict_state(state)

    def predict_state(self, state: np.ndarray) -> Prediction:
        """Predict from an already assembled (and checked) state vector."""
        s = self.settings
        v_des = state[: s.n_axes]
        # any() on the list: ndarray.any() has more Python-level overhead, on the hot path
        if not self.trained or (s.zero_if_v_des_zero and not any(v_des.tolist())):
            return Prediction(self._zeros.copy(), v_des.copy(), state, False)
        dv = self._model(state / self._in_bounds) * self._out_bounds
        if not math.isfinite(sum(dv.tolist())):
            # A learner gone numerically bad must never reach the robot: fall back to v_des.
            self._stats.n_nonfinite += 1
            return Prediction(self._zeros.copy(), v_des.copy(), state, False)
        # = np.clip(dv, -ob, ob, out=dv), bit for bit, without np.clip's wrapper overhead
        np.maximum(dv, -self._out_bounds, out=dv)
        np.minimum(dv, self._out_bounds, out=dv)
        if self.guard is not None:
            dv *= self.guard.gain
        return Prediction(dv, v_des + dv, state, True)

    def predict_lists(self, state: np.ndarray) -> tuple[list[float], list[float], bool]:
        """predict_state's (delta_v, v_cmd, compensating) as lists of Python floats, for the server's
        hot path (the wire wants lists; for a few axes Python floats beat numpy's per-call cost).

        Bit for bit the same numbers: the same IEEE operations element by element (x * out_bound,
        the same left-to-right sum for the finiteness test, clip, v_des + Δv)."""
        steps = self._steps
        if steps is not None and self.trained and type(state) is np.ndarray and state.dtype is _F64:
            out = steps.predict(self, state)
            if out is not None:
                return out
        s = self.settings
        n = s.n_axes
        v_des = state.tolist()[:n]
        if not self.trained or (s.zero_if_v_des_zero and not any(v_des)):
            return [0.0] * n, v_des, False
        bounds = self._out_list
        dv = [y * b for y, b in zip(self._model(state / self._in_bounds).tolist(), bounds)]
        if not math.isfinite(sum(dv)):
            self._stats.n_nonfinite += 1  # as predict_state: never send a non-finite Δv
            return [0.0] * n, v_des, False
        dv = [b if d > b else (-b if d < -b else d) for d, b in zip(dv, bounds)]
        if self.guard is not None:
            dv = [d * g for d, g in zip(dv, self.guard.gain_list)]
        return dv, [v + d for v, d in zip(v_des, dv)], True

    # ------------------------------------------------------------------ learn
    def label(self, delta_v_credited: np.ndarray, v_des: np.ndarray, v_meas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(Δv⁺, ε) for one executed command, given the Δv credited (the label filter's output). Pure."""
        err = v_meas - v_des
        lab = delta_v_credited - self._k * np.clip(err, -self._err_clip, self._err_clip)
        np.clip(lab, -self._out_bounds, self._out_bounds, out=lab)
        return lab, err

    def learn(self, state: Any, delta_v_applied: Any, v_meas: Any) -> LearnResult:
        """Learn from one executed command: its state s(t), the Δv applied at t, and v_meas(t+τ).

        One compiled call (service/compensator_kernels.py, the GIL released) where it can: a
        learning compensator with compiled steps, float64 arrays, a finite prediction, and not a
        sample at which the last good state is copied. Otherwise, and whenever that call declines,
        the Python path below, which computes the same numbers bit for bit."""
        steps = self._steps
        if (steps is not None and not self.frozen and self._stats.n_learned % GOOD_EVERY != 0
                and type(state) is np.ndarray and state.dtype is _F64
                and type(delta_v_applied) is np.ndarray and delta_v_applied.dtype is _F64
                and type(v_meas) is np.ndarray and v_meas.dtype is _F64):
            res = steps.learn(self, state, delta_v_applied, v_meas)
            if res is not None:
                return res
        return self._learn_python(state, delta_v_applied, v_meas)

    def _learn_python(self, state: Any, delta_v_applied: Any, v_meas: Any) -> LearnResult:
        s = self.settings
        st = _checked(state, s.n_in, "state")
        dva = _checked(delta_v_applied, s.n_axes, "delta_v_applied")
        vm = _checked(v_meas, s.n_axes, "v_meas")
        # the Δv credited: kept only once the sample is taken, so that a refused one changes nothing
        dvc = self._dv_filtered + (dva - self._dv_filtered) / s.label_filter if s.label_filter > 1.0 else dva
        lab, err = self.label(dvc, st[: s.n_axes], vm)
        x = st / self._in_bounds
        y = lab / self._out_bounds
        learning = not self.frozen
        guarding = self.guard is not None and learning  # frozen: the guard's gains stay as they are
        restored = False
        p = slow = None
        if learning:
            # the model's prediction for this state before it learns the sample: the residual's
            # target, the guard's prequential evidence, and the check that the model is still sound
            slow = self.learner.predict(x)
            p = slow + self.residual.predict(x) if self.residual is not None else slow
            if not np.isfinite(p).all():
                self._restore_good()
                restored = True
                slow = self.learner.predict(x)
                p = slow + self.residual.predict(x) if self.residual is not None else slow
            elif self._stats.n_learned % GOOD_EVERY == 0:
                self._good = (self.learner.copy(), self.residual.copy() if self.residual is not None else None)
        if learning:
            # The learner may still refuse the sample (e.g. RLS: magnitudes beyond 1e100), so the
            # statistics are touched only after it accepted: a refused sample changes nothing.
            self.learner.update(x, y)
            if self.residual is not None:
                self.residual.update(x, y - slow)
            self._stats.n_learned += 1
        else:
            self._stats.n_frozen_skipped += 1
        if s.label_filter > 1.0:
            self._dv_filtered = dvc
        self._track_error(err, lab)
        if guarding and np.isfinite(p).all():
            self._stats.prediction_clipped += np.abs(p) > 1.0
            moving = not (s.zero_if_v_des_zero and not any(st[: s.n_axes].tolist()))
            # the error without compensation in a unit-gain loop, from the clipped error the label
            # uses: bounded by (error_clip + output bound) / output bound, so one wild measurement
            # cannot overflow the guard's sums
            e0 = (np.clip(err, -self._err_clip, self._err_clip) - dvc) / self._out_bounds
            self.guard.coupled = self._ramping(self._stats.n_learned)
            self.guard.observe(e0, np.clip(p, -1.0, 1.0), np.full(s.n_axes, moving), dvc / self._out_bounds)
        return LearnResult(lab, err, learning, restored)

    def _ramping(self, n_learned: int) -> bool:
        """Does the guard couple the axes after n_learned samples (guard_joint_ramp)?"""
        s = self.settings
        return s.guard_joint_ramp and n_learned < s.min_samples + s.guard_window

    def _restore_good(self) -> None:
        """The learner (or the residual) went non-finite: back to the last good copies, or fresh."""
        self._stats.n_restored += 1
        if self._good is None:
            self.learner.reset()
            if self.residual is not None:
                self.residual.reset()
            return
        learner, residual = self._good
        self.learner = learner.copy()
        if self.residual is not None and residual is not None:
            self.residual = residual.copy()

    def _track_error(self, err: np.ndarray, lab: np.ndarray) -> None:
        st = self._stats
        st.err_count += 1
        a = 1.0 / min(st.err_count, _ERR_WINDOW)
        e = np.clip(err, -_ERR_STAT_MAX, _ERR_STAT_MAX)  # its square stays finite
        st.err_ms += a * (e * e - st.err_ms)
        st.error_clipped += np.abs(err) > self._err_clip
        st.label_clipped += np.abs(lab) >= self._out_bounds


    # ------------------------------------------------------------------ admin
    @property
    def learner_samples(self) -> int:
        return self._stats.n_learned

    @property
    def trained(self) -> bool:
        """The learner has seen min_samples: predictions are applied from now on."""
        return self._stats.n_learned >= self.settings.min_samples

    @property
    def error_rms(self) -> list[float]:
        """RMS of the recent velocity errors ε, per axis."""
        return np.sqrt(self._stats.err_ms).tolist()

    def freeze(self) -> None:
        self.frozen = True
        if self.guard is not None:
            self.guard.settle()

    def unfreeze(self) -> None:
        self.frozen = False
        if self.guard is not None:
            self.guard.refresh()

    def reset(self) -> None:
        """Forget the model and the counters; settings and freeze flag stay."""
        self.learner.reset()
        if self.residual is not None:
            self.residual.reset()
        self._stats = _Stats.fresh(self.settings.n_axes)
        self._dv_filtered = np.zeros(self.settings.n_axes)
        if self.guard is not None:
            self.guard.coupled = self._ramping(0)
            self.guard.reset()

    def clip_counts(self) -> dict[str, list[int] | None]:
        st = self._stats
        return {"error_clipped": st.error_clipped.tolist(), "label_clipped": st.label_clipped.tolist(),
                "prediction_clipped": st.prediction_clipped.tolist() if self.guard is not None else None}

    def summary(self) -> dict[str, Any]:
        st = self._stats
        return {
            "learner": self.learner.summary(),
            "samples": st.n_learned,
            "frozen": self.frozen,
            "compensating": self.trained,
            "frozen_skipped": st.n_frozen_skipped,
            "nonfinite_predictions": st.n_nonfinite,
            "restored_nonfinite": st.n_restored,
            "error_rms": self.error_rms,
            "guard": self.guard.summary() if self.guard is not None else None,
            "residual": self.residual is not None,
            "clips": self.clip_counts(),
        }

    def get_state(self) -> dict[str, Any]:
        st = self._stats
        return {
            "format_version": 2,
            "settings": self.settings.to_dict(),
            "frozen": self.frozen,
            "n_learned": st.n_learned,
            "n_frozen_skipped": st.n_frozen_skipped,
            "err_ms": st.err_ms.tolist(),
            "err_count": st.err_count,
            "learner": self.learner.get_state(),
            "residual": self.residual.get_state() if self.residual is not None else None,
            "guard": self.guard.get_state() if self.guard is not None else None,
            "clips": {k: getattr(st, k).tolist() for k in ("error_clipped", "label_clipped", "prediction_clipped")},
            "restored": st.n_restored,
            "dv_filtered": self._dv_filtered.tolist(),
            "good": None if self._good is None else {
                "learner": self._good[0].get_state(),
                "residual": self._good[1].get_state() if self._good[1] is not None else None},
        }

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> "Compensator":
        try:
            version = state.get("format_version")
            if version not in (1, 2):
                raise StateError(f"compensator state format_version {version!r} unsupported")
            settings = dict(state["settings"])
            if version == 1:  # before the guard and the residual: restored as it ran, without them
                settings.update(guard=False, residual_lam=0.0)
            comp = cls(from_state(state["learner"]), CompensatorSettings.from_recorded(settings))
            comp.frozen = bool(state["frozen"])
            try:
                err_ms = np.asarray(state["err_ms"], dtype=np.float64)
                ok = err_ms.shape == (comp.settings.n_axes,) and bool(np.isfinite(err_ms).all())
            except ValueError:  # e.g. strings
                ok = False
            if not ok:
                raise StateError(f"compensator err_ms must be {comp.settings.n_axes} finite numbers, "
                                 f"got {state['err_ms']!r:.80}")
            stats = _Stats.fresh(comp.settings.n_axes)
            stats.n_learned = int(state["n_learned"])
            stats.n_frozen_skipped = int(state["n_frozen_skipped"])
            stats.err_ms = err_ms
            stats.err_count = int(state["err_count"])
            if version == 2:
                for name, counts in state["clips"].items():
                    arr = np.asarray(counts, dtype=np.int64)
                    if name not in ("error_clipped", "label_clipped", "prediction_clipped") or arr.shape != (comp.settings.n_axes,):
                        raise StateError(f"compensator clips.{name!r:.40} must be {comp.settings.n_axes} counts")
                    setattr(stats, name, arr)
                if (state["residual"] is None) != (comp.residual is None):
                    raise StateError("compensator residual state does not match settings.residual_lam")
                if comp.residual is not None:
                    residual = from_state(state["residual"])
                    want = (comp.residual.name, comp.learner.n_in, comp.settings.n_axes, comp.settings.residual_lam)
                    got = (residual.name, residual.n_in, residual.n_out, getattr(residual, "lam", None))
                    if got != want:
                        raise StateError(f"compensator residual is {got}, settings need {want} (learner, n_in, n_out, lam)")
                    comp.residual = residual
                if (state["guard"] is None) != (comp.guard is None):
                    raise StateError("compensator guard state does not match settings.guard")
                if comp.guard is not None:
                    comp.guard.coupled = comp._ramping(stats.n_learned)
                    comp.guard.set_state(state["guard"])
                    if comp.frozen:
                        comp.guard.settle()  # as freeze() left it
                stats.n_restored = int(state.get("restored", 0))
                comp._dv_filtered = _restored_vector(state.get("dv_filtered"), comp.settings.n_axes, "dv_filtered")
                good = state.get("good")
                if good is not None:
                    comp._good = (from_state(good["learner"]),
                                  from_state(good["residual"]) if good["residual"] is not None else None)
            comp._stats = stats
        except (KeyError, TypeError, AttributeError, ValueError) as exc:
            raise StateError(f"cannot restore compensator state: {exc}") from exc
        return comp


def _restored_vector(v: Any, n: int, what: str) -> np.ndarray:
    """n finite floats from a saved state; zeros for a state from before the field existed."""
    if v is None:
        return np.zeros(n)
    try:
        a = np.array(v, dtype=np.float64)  # a copy: the compiled learn step writes into it
    except (TypeError, ValueError):
        a = None
    if a is None or a.shape != (n,) or not np.isfinite(a).all():
        raise StateError(f"compensator {what} must be {n} finite numbers, got {v!r:.80}")
    return a


def _checked(v: Any, n: int, what: str) -> np.ndarray:
    return Learner._check(v, n, what)


_F64 = np.dtype(np.float64)


class _CompiledSteps:
    """The compiled predict and learn steps of a compensator whose learner is LWPR (with or
    without the RLS residual); see service/compensator_kernels.py. Holds the constants of the
    calls; the model's arrays are read from the compensator at each call, so a learner that grew,
    was reset or restored is always the one used."""

    def __init__(self, ck: Any, comp: Compensator) -> None:
        s = comp.settings
        n, n_in = s.n_axes, s.n_in
        self.ck = ck
        o_ib, o_ob, o_ec, o_k, size = ck.cp_offsets(n_in, n)
        cp = np.zeros(size)
        cp[ck.CP_N_AXES] = n
        cp[ck.CP_ZERO_RULE] = s.zero_if_v_des_zero
        cp[ck.CP_GUARD] = comp.guard is not None
        cp[ck.CP_RESIDUAL] = comp.residual is not None
        if comp.guard is not None:
            g = comp.guard
            cp[ck.CP_BETA], cp[ck.CP_Z], cp[ck.CP_CORRELATION] = g.beta, g.z, g.correlation
            cp[ck.CP_RESPONSE], cp[ck.CP_CHANGE_Z], cp[ck.CP_BETA_RECENT] = g.response, g.change_z, g.beta_recent
            cp[ck.CP_RECENT_Z] = g.recent_z
            cp[ck.CP_BLOCK], cp[ck.CP_BETA_BLOCK] = g.block, g.beta_block
            cp[ck.CP_BETA_RECENT_BLOCK], cp[ck.CP_BLOCK_CORRELATION] = g.beta_recent_block, g.block_correlation
        cp[ck.CP_LABEL_FILTER] = s.label_filter
        cp[o_ib:o_ob] = comp._in_bounds
        cp[o_ob:o_ec] = comp._out_bounds
        cp[o_ec:o_k] = comp._err_clip
        cp[o_k:size] = comp._k
        self.cp = cp
        self.n = n
        m = n_in + 1
        # stand-ins for an absent residual or guard (the kernels never touch them then)
        self.no_residual = (np.zeros((m, m)), np.zeros((n, m)), np.zeros(1, dtype=np.uint64), np.zeros(5),
                            np.zeros((m, m)), np.zeros((3, m)))
        self.no_guard = (*(np.zeros(n) for _ in range(5)), np.zeros((2, n)), np.zeros((4, n)),
                         np.zeros(n, dtype=np.int64), np.zeros((8, n)), np.zeros((3, n)))
        self.out_r = np.zeros(2)

    @classmethod
    def for_compensator(cls, comp: Compensator) -> "_CompiledSteps | None":
        if comp.learner.name != "lwpr" or (comp.residual is not None and comp.residual.name != "rls"):
            return None
        from ffcomp.service import compensator_kernels  # compiled once; only LWPR users load it

        return cls(compensator_kernels, comp)

    def copy(self) -> "_CompiledSteps":
        out = copy.copy(self)
        out.out_r = np.zeros(2)  # the only array a call writes
        return out

    def predict(self, comp: Compensator, state: np.ndarray) -> tuple[list[float], list[float], bool] | None:
        ck, n, lrn = self.ck, self.n, comp.learner
        rW = comp.residual._W if comp.residual is not None else self.no_residual[1]
        gain = comp.guard.gain if comp.guard is not None else self.no_guard[4]
        out = np.empty(2 * n)
        try:
            status = ck.predict_step(state, lrn._data, lrn._ist, lrn._fp, rW, self.cp, gain, out)
        except TypeError:  # e.g. a 2-D state: numba has no specialisation for it
            return None
        if status == ck.REFUSED:
            return None
        vals = out.tolist()
        if status == ck.DONE:
            return vals[:n], vals[n:], True
        if status == ck.NONFINITE:
            comp._stats.n_nonfinite += 1  # never send a non-finite Δv
        return [0.0] * n, vals[n:], False

    def learn(self, comp: Compensator, state: np.ndarray, dva: np.ndarray, vm: np.ndarray) -> LearnResult | None:
        ck, n, lrn, st = self.ck, self.n, comp.learner, comp._stats
        r, g = comp.residual, comp.guard
        res = (r._M, r._W, r._rng, r._par, r._L, r._scratch) if r is not None else self.no_residual
        gs = ((g.s_ee, g.s_ep, g.s_pp, g.weight, g.gain, g.realised, g.recent, g.changes, g.block_sums, g.pending)
              if g is not None else self.no_guard)
        lab, err, out_r = np.empty(n), np.empty(n), self.out_r
        a = 1.0 / min(st.err_count + 1, _ERR_WINDOW)
        coupled = g is not None and comp._ramping(st.n_learned + 1)
        try:
            status = ck.learn_step(state, dva, vm, lrn._data, lrn._ist, lrn._fp, lrn._ws, *res, self.cp, a, float(coupled),
                                   st.err_ms, st.error_clipped, st.label_clipped, st.prediction_clipped, *gs,
                                   comp._dv_filtered, lab, err, out_r)
        except TypeError:  # e.g. a 2-D array: the Python path names the problem
            return None
        if status == ck.NONFINITE or status == ck.REFUSED:
            return None  # nothing changed: the Python path restores the model or raises
        lrn._n_samples += 1  # as LWPR.update: count, keep one free RF slot
        if out_r[1] >= lrn._data.shape[1] and lrn._data.shape[1] < lrn.max_rfs:
            lrn._grow()
        if status == ck.RESIDUAL_REFUSED:
            raise InputError(f"rls: the residual refused the sample (|x| or |y| beyond {RLS_MAX_ABS:g})")
        if r is not None:
            r._n_guarded += int(out_r[0])
            r._n_samples += 1
        st.n_learned += 1
        st.err_count += 1
        if g is not None:
            g.coupled = coupled
            g.gain_list = g.gain.tolist()
            g.block_sums_changed()  # the kernel may have advanced them in place
        return LearnResult(lab, err, True, False)
