"""The one protocol every online learner implements (in the spirit of river's learn_one/predict_one).

A learner maps x ∈ R^n_in to y ∈ R^n_out and learns from one (x, y) pair at a time.

* ``predict(x)`` has no side effect on the model (tests compare state before and after).
* ``update(x, y)`` validates both arguments *before* touching any state, so a bad sample raises
  :class:`InputError` and changes nothing.
* ``get_state()`` returns a plain msgpack-able dict (str keys; int/float/bool/str/bytes/list/dict
  values; arrays via :func:`ffcomp.service.learners.state.pack_array`) carrying ``learner`` and
  ``format_version``; ``Learner.from_state(state)`` rebuilds a learner whose predictions and later
  learning are identical bit for bit.
* ``summary()`` is a small JSON-able dict for diagnostics; it always has ``learner``,
  ``n_samples`` (updates applied since the last reset) and ``model_size`` (receptive fields, basis
  vectors, weights … whatever bounds the learner's memory).
* Every hyper-parameter is a keyword argument with a documented default; ``params`` returns them.
  Invalid values raise :class:`ConfigError` at construction, naming the parameter.
"""
from __future__ import annotations

import abc
import copy
import math
from typing import Any, ClassVar

import numpy as np

from ffcomp.service.errors import ConfigError, InputError, StateError


class Learner(abc.ABC):
    """Abstract base: subclasses implement the ``_predict``/``_update``/state hooks on checked arrays."""

    #: registry name, e.g. "lwpr"
    name: ClassVar[str] = ""
    #: bump when the layout of ``get_state()["data"]`` changes
    format_version: ClassVar[int] = 1

    def __init__(self, n_in: int, n_out: int) -> None:
        self.n_in = check_int("n_in", n_in, 1)
        self.n_out = check_int("n_out", n_out, 1)

    # ----------------------------------------------------------------------------- public API
    def predict(self, x: Any) -> np.ndarray:
        """Prediction for one input, shape (n_out,). Zero before any learning. No side effect."""
        return self._predict(self._check(x, self.n_in, "x"))

    def predict_std(self, x: Any) -> tuple[np.ndarray, np.ndarray]:
        """(mean, standard deviation) per output; the learner's own notion of confidence."""
        return self._predict_std(self._check(x, self.n_in, "x"))

    def update(self, x: Any, y: Any) -> None:
        """Learn one sample. Raises InputError (and changes nothing) on a malformed sample."""
        xa = self._check(x, self.n_in, "x")
        ya = self._check(y, self.n_out, "y")
        self._update(xa, ya)

    def copy(self) -> "Learner":
        """An independent deep copy (used by the server to publish models without tearing)."""
        return copy.deepcopy(self)

    @property
    @abc.abstractmethod
    def params(self) -> dict[str, Any]:
        """All hyper-parameters as plain values (what the constructor would need to rebuild it)."""

    @abc.abstractmethod
    def reset(self) -> None:
        """Forget everything learned; hyper-parameters stay."""

    @abc.abstractmethod
    def summary(self) -> dict[str, Any]:
        """Diagnostics: at least learner, n_samples, model_size."""

    @property
    def model_size(self) -> int:
        """summary()["model_size"]; learners whose summary is costly answer it directly."""
        return int(self.summary()["model_size"])

    def get_state(self) -> dict[str, Any]:
        return {
            "learner": self.name,
            "format_version": self.format_version,
            "n_in": self.n_in,
            "n_out": self.n_out,
            "params": self.params,
            "data": self._get_data(),
        }

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> "Learner":
        if not isinstance(state, dict):
            raise StateError(f"state must be a dict, got {type(state).__name__}")
        if state.get("learner") != cls.name:
            raise StateError(f"state is for learner {state.get('learner')!r}, not {cls.name!r}")
        if state.get("format_version") != cls.format_version:
            raise StateError(
                f"{cls.name} state format_version {state.get('format_version')!r} is not supported "
                f"(this version reads {cls.format_version})"
            )
        try:
            obj = cls(state["n_in"], state["n_out"], **state["params"])
            obj._set_data(state["data"])
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, StateError):
                raise
            raise StateError(f"cannot restore {cls.name} state: {exc}") from exc
        return obj

    # ----------------------------------------------------------------------------- hooks
    @abc.abstractmethod
    def _predict(self, x: np.ndarray) -> np.ndarray: ...

    @abc.abstractmethod
    def _predict_std(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...

    @abc.abstractmethod
    def _update(self, x: np.ndarray, y: np.ndarray) -> None: ...

    @abc.abstractmethod
    def _get_data(self) -> dict[str, Any]: ...

    @abc.abstractmethod
    def _set_data(self, data: dict[str, Any]) -> None: ...

    # ----------------------------------------------------------------------------- checks
    @staticmethod
    def _check(v: Any, n: int, what: str) -> np.ndarray:
        # Fast path for the common case: a float64 vector of the right length.
        if type(v) is np.ndarray and v.dtype == np.float64 and v.shape == (n,):
            a = v
        else:
            try:
                raw = np.asarray(v)
                # Numbers only: numpy would happily parse strings ("1.5") or booleans as floats.
                if raw.dtype.kind not in "iuf":
                    raise TypeError(f"elements of type {raw.dtype} are not real numbers")
                a = raw.astype(np.float64, copy=False)
            except (TypeError, ValueError) as exc:
                raise InputError(f"{what} must be {n} numbers, got {v!r:.80}") from exc
            if a.ndim != 1 or a.shape[0] != n:
                raise InputError(f"{what} must have shape ({n},), got shape {a.shape}")
        # A finite sum proves every element finite; summing a short list in Python is cheaper than
        # np.isfinite(a).all() (tiny-array ufunc overhead). Only when the sum is
        # not finite (NaN/Inf present, or an overflow of huge finite values) do the exact check.
        if not math.isfinite(sum(a.tolist())) and not np.isfinite(a).all():
            raise InputError(f"{what} must be finite, got {a.tolist()}")
        return np.ascontiguousarray(a)


def check_number(name: str, value: Any) -> float:
    """One finite real hyper-parameter; raises ConfigError naming it. Bools and strings are
    refused although float() takes them (float(True) == 1.0, float("1e9") == 1e9)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ConfigError(f"{name} must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ConfigError(f"{name} must be finite, got {value!r}")
    return v


def check_positive(name: str, value: Any, *, allow_zero: bool = False) -> float:
    """One finite hyper-parameter > 0 (>= 0 with allow_zero); raises ConfigError naming it."""
    v = check_number(name, value)
    if v < 0 or (v == 0 and not allow_zero):
        raise ConfigError(f"{name} must be {'>= 0' if allow_zero else '> 0'}, got {value!r}")
    return v


def check_int(name: str, value: Any, lo: int, hi: int | None = None) -> int:
    """Validate one integer hyper-parameter in [lo, hi] (no upper bound if hi is None); bools and
    floats are refused (2.0 is a float, not a count). Raises ConfigError naming it."""
    ok = isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))
    if not ok or value < lo or (hi is not None and value > hi):
        bounds = f">= {lo}" if hi is None else f"in [{lo}, {hi}]"
        raise ConfigError(f"{name} must be an integer {bounds}, got {value!r}")
    return int(value)


def check_positive_array(name: str, value: Any, shape: tuple[int, ...]) -> np.ndarray:
    """A positive finite number (broadcast to ``shape``) or an array of that shape of them, as a
    new float64 array; raises ConfigError naming the parameter."""
    what = f"a positive number or {'x'.join(map(str, shape))} positive finite numbers"
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be {what}, got {value!r:.80}") from None
    if a.ndim == 0:
        a = np.full(shape, float(a))
    if a.shape != shape or not np.all(np.isfinite(a)) or not np.all(a > 0):
        raise ConfigError(f"{name} must be {what}, got {value!r:.80}")
    return a.copy()
