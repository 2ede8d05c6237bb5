"""Recursive least squares: a linear model with bias, one shared covariance, forgetting.

Faithful to OTL's ``RLS`` in every respect but the default
forgetting mode:

* regressor φ = [x + dither; 1] (bias last), weights start at 0, P₀ = I/δ;
* one gain g shared by all outputs (a single P), a-priori error e_o = y_o − w_oᵀφ,
  w_o ← w_o + e_o·g;
* ``noise`` is OTL's *input dither*: each input component (not the bias) gets
  noise·U(−1, 1) during training only. Our generator is a seeded splitmix64 whose 64-bit state
  is part of ``get_state()``, so a restored snapshot replays bit for bit;
* ``predict_std`` returns a zero standard deviation: like OTL, this RLS carries no predictive
  variance (P is a *parameter* covariance up to an unknown noise scale, not a predictive one).

**Forgetting and covariance wind-up** (option ``forgetting``):

* ``"exponential"`` — OTL exactly: g = u/(λ + φᵀu) with u = Pφ, P ← (P − g uᵀ)/λ. In
  information form R = P⁻¹ this is R ← λR + φφᵀ: *all* information decays, including along
  directions the inputs never excite. On rank-deficient inputs (a robot driving a circle: ω
  constant and collinear with the bias, α ≡ 0, so 3 of 7 directions are excited) P grows like
  λ⁻ᵗ there — trace(P) ≈ 4e14 (λ = 0.999) or 1e132 / NaN (λ = 0.99) after 30 000 samples.
* ``"regularised"`` (default) — exponential forgetting *towards the prior* instead of towards
  zero information (Kulhavý & Zarrop's "forgetting with an alternative", the regularised
  exponential forgetting of Gunnarsson):

      R ← λR + (1 − λ)R₀ + φφᵀ,     R₀ = P₀⁻¹ = δI,     g = R⁻¹φ (with the new R).

  Equivalently each step minimises (w − w_prev)ᵀ(λR + (1 − λ)R₀)(w − w_prev) + ‖y − Wφ‖²: the
  old estimate's certainty decays as before but never below the prior's. Consequences:
  R ≥ R₀ by induction, so **P ≤ P₀ in the matrix order, for any input sequence** (trace(P) can
  never exceed its initial (n_in+1)/δ); unexcited directions simply stay at the prior; excited
  directions forget exactly like OTL up to the tiny extra (1 − λ)δ per step, so tracking speed
  (memory ≈ 1/(1 − λ) samples) is essentially unchanged. R is also well conditioned (between δ and
  δ + max‖φ‖²/(1 − λ)), which is why we keep R and solve with a 7×7 Cholesky factor each step
  instead of propagating P: O(n³/6) ≈ 60 multiply-adds, well under a microsecond compiled.

  Measured on the circle at λ = 0.99 after a +0.2 offset step (max a-priori error in samples
  300–1000 / 1000–2000 after the step): exponential 3e-3 / 1.4e-3 (already losing precision to
  wind-up), regularised 1.2e-2 / 9e-5, directional forgetting (Kulhavý 1987, Bittanti et al.
  1990: discount only the information along the current φ) 7.8e-2 / 4.2e-2. Directional
  forgetting also bounds P, but it discounts one direction per step, so its memory grows with
  the number of excited directions; that is why it was not chosen.

``trace_max_factor`` is a coarse backstop for the exponential mode only: a step that would leave
trace(P) above trace_max_factor·trace(P₀) is redone without forgetting (λ = 1, which can only
shrink P). It bounds P but then stops forgetting altogether, so it is a last resort; it never
triggers on well-excited data (e.g. OTL's golden trace). Both modes keep their matrix exactly
symmetric by construction (only one triangle is computed, then mirrored).
"""
from __future__ import annotations

import copy
import math
from typing import Any

import numba
import numpy as np
from numba import types

from ffcomp.service.errors import ConfigError, InputError, StateError
from ffcomp.service.learners.base import Learner, check_int, check_number, check_positive
from ffcomp.service.learners.state import pack_array, unpack_array

FORGETTING_MODES = ("regularised", "exponential")

_MASK64 = (1 << 64) - 1
# Larger inputs or targets would overflow φφᵀ or the weights (1e100² is still finite; 1e200² is not).
MAX_ABS = 1e100


@numba.njit(cache=True, nogil=True)
def _splitmix_uniform(rng: np.ndarray) -> float:
    """One U(−1, 1) draw from a splitmix64 stream; rng[0] is its 64-bit state (advanced)."""
    s = rng[0] + np.uint64(0x9E3779B97F4A7C15)
    rng[0] = s
    z = s
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    u = float(z >> np.uint64(11)) * (1.0 / 9007199254740992.0)  # [0, 1) with 53 bits
    return 2.0 * u - 1.0


@numba.njit(cache=True, nogil=True)
def _too_large(x: np.ndarray, y: np.ndarray) -> bool:
    for v in x:
        if abs(v) > MAX_ABS:
            return True
    for v in y:
        if abs(v) > MAX_ABS:
            return True
    return False


@numba.njit(cache=True, nogil=True)
def _regressor(x: np.ndarray, noise: float, rng: np.ndarray, phi: np.ndarray) -> None:
    n = x.shape[0]
    for i in range(n):
        phi[i] = x[i] + noise * _splitmix_uniform(rng) if noise > 0.0 else x[i]
    phi[n] = 1.0


@numba.njit(cache=True, nogil=True)
def _apply_gain(W: np.ndarray, y: np.ndarray, phi: np.ndarray, g: np.ndarray) -> None:
    """w_o ← w_o + (y_o − w_oᵀφ)·g, with the a-priori error (old weights)."""
    m = phi.shape[0]
    for o in range(W.shape[0]):
        e = y[o]
        for j in range(m):
            e -= W[o, j] * phi[j]
        for j in range(m):
            W[o, j] += e * g[j]


@numba.njit(cache=True, nogil=True)
def _update_exponential(
    P: np.ndarray, W: np.ndarray, x: np.ndarray, y: np.ndarray, lam: float, noise: float,
    rng: np.ndarray, trace_max: float, phi: np.ndarray, u: np.ndarray, g: np.ndarray,
) -> int:
    """OTL's step in place on P and W. Returns 1 if the trace backstop suppressed forgetting,
    0 otherwise, −1 (and changes nothing) if the sample is too large to process."""
    if _too_large(x, y):
        return -1
    m = P.shape[0]
    _regressor(x, noise, rng, phi)
    r = 0.0
    for i in range(m):
        acc = 0.0
        for j in range(m):
            acc += P[i, j] * phi[j]
        u[i] = acc
        r += phi[i] * acc
    # trace of (P − u uᵀ/(λ + r))/λ, without forming it
    uu = 0.0
    tr = 0.0
    for i in range(m):
        uu += u[i] * u[i]
        tr += P[i, i]
    lam_eff = lam
    skipped = 0
    if not ((tr - uu / (lam + r)) / lam <= trace_max):
        lam_eff = 1.0
        skipped = 1
    den = lam_eff + r
    for i in range(m):
        g[i] = u[i] / den
    _apply_gain(W, y, phi, g)
    for i in range(m):
        for j in range(i, m):
            v = (P[i, j] - g[i] * u[j]) / lam_eff
            P[i, j] = v
            P[j, i] = v
    return skipped


@numba.njit(cache=True, nogil=True)
def _update_regularised(
    R: np.ndarray, W: np.ndarray, x: np.ndarray, y: np.ndarray, lam: float, prior: float,
    noise: float, rng: np.ndarray, phi: np.ndarray, L: np.ndarray, g: np.ndarray,
) -> int:
    """R ← λR + (1 − λ)·prior·I + φφᵀ, then g = R⁻¹φ by Cholesky, then the weights; in place.
    Returns 0, or −1 (and changes nothing) if the sample is too large to process."""
    if _too_large(x, y):
        return -1
    m = R.shape[0]
    _regressor(x, noise, rng, phi)
    c = (1.0 - lam) * prior
    for i in range(m):
        for j in range(i, m):
            v = lam * R[i, j] + phi[i] * phi[j]
            if i == j:
                v += c
            R[i, j] = v
            R[j, i] = v
    # R = L Lᵀ. R ≥ prior·I > 0 always, so the pivots are ≥ prior (no failure branch needed).
    for j in range(m):
        s = R[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        d = math.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, m):
            s = R[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / d
    for i in range(m):  # L z = φ
        s = phi[i]
        for k in range(i):
            s -= L[i, k] * g[k]
        g[i] = s / L[i, i]
    for i in range(m - 1, -1, -1):  # Lᵀ g = z
        s = g[i]
        for k in range(i + 1, m):
            s -= L[k, i] * g[k]
        g[i] = s / L[i, i]
    _apply_gain(W, y, phi, g)
    return 0


@numba.njit(cache=True, nogil=True)
def _finite(v: np.ndarray) -> bool:
    for i in range(v.shape[0]):
        if not math.isfinite(v[i]):
            return False
    return True


# The public kernels compile once, eagerly, for exactly these types (like the LWPR kernels): a
# sample is any 1-D float64 array, the model's arrays are as allocated. Anything else raises
# TypeError and the caller takes the checked path.
_SAMPLE = types.Array(types.float64, 1, "A", readonly=True)
_MAT = types.float64[:, ::1]
_VEC = types.float64[::1]
# params: lam, delta (the prior), noise, trace_max, regularised (1.0) or exponential (0.0)
(PAR_LAM, PAR_DELTA, PAR_NOISE, PAR_TRACE_MAX, PAR_REGULARISED) = range(5)


@numba.njit(types.boolean(_SAMPLE, _MAT, _VEC), cache=True, nogil=True)
def predict_into(x: np.ndarray, W: np.ndarray, out: np.ndarray) -> bool:
    """out = W·[x; 1]; False (nothing written) if x has the wrong length or is not finite."""
    n_out, m = W.shape
    if x.shape[0] != m - 1 or out.shape[0] != n_out or not _finite(x):
        return False
    for o in range(n_out):
        acc = W[o, m - 1]
        for j in range(m - 1):
            acc += W[o, j] * x[j]
        out[o] = acc
    return True


@numba.njit(types.int64(_SAMPLE, _SAMPLE, _MAT, _MAT, types.uint64[::1], _VEC, _MAT, _MAT), cache=True, nogil=True)
def update(x: np.ndarray, y: np.ndarray, M: np.ndarray, W: np.ndarray, rng: np.ndarray, par: np.ndarray,
           L: np.ndarray, scratch: np.ndarray) -> int:
    """One sample in place (M is R or P by mode; L and scratch rows are work space). Returns the
    mode's status (0, or 1: the trace backstop suppressed forgetting), −1 (nothing changed) if the
    sample is too large, −2 (nothing changed) if it has the wrong length or is not finite."""
    n_out, m = W.shape
    if x.shape[0] != m - 1 or y.shape[0] != n_out or not (_finite(x) and _finite(y)):
        return -2
    phi, a, b = scratch[0], scratch[1], scratch[2]
    if par[PAR_REGULARISED] != 0.0:
        return _update_regularised(M, W, x, y, par[PAR_LAM], par[PAR_DELTA], par[PAR_NOISE], rng, phi, L, a)
    return _update_exponential(M, W, x, y, par[PAR_LAM], par[PAR_NOISE], rng, par[PAR_TRACE_MAX], phi, a, b)


_F64 = np.dtype(np.float64)


class RLS(Learner):
    """Multi-output recursive least squares with bias and wind-up-free forgetting.

    Parameters (keyword only):
        lam: forgetting factor λ ∈ (0, 1] (OTL's ``lambda``; memory ≈ 1/(1 − λ) samples). 0.99.
        delta: P₀ = I/δ (OTL). 0.1.
        noise: input dither amplitude (OTL's ``noise``), training only. 0.0.
        seed: seed of the dither generator (only matters when noise > 0). 0.
        forgetting: "regularised" (forget towards the prior: P ≤ P₀ always; default) or
            "exponential" (OTL exactly; winds up on rank-deficient inputs).
        trace_max_factor: exponential mode only: forgetting is skipped on any step that would
            leave trace(P) > trace_max_factor·trace(P₀). ``math.inf`` disables it. 1e4.
    """

    name = "rls"
    format_version = 1

    def __init__(
        self,
        n_in: int,
        n_out: int,
        *,
        lam: float = 0.99,
        delta: float = 0.1,
        noise: float = 0.0,
        seed: int = 0,
        forgetting: str = "regularised",
        trace_max_factor: float = 1e4,
    ) -> None:
        super().__init__(n_in, n_out)
        self.lam = check_positive("lam", lam)
        if self.lam > 1.0:
            raise ConfigError(f"lam must be in (0, 1], got {lam!r}")
        self.delta = check_positive("delta", delta)
        self.noise = check_positive("noise", noise, allow_zero=True)
        self.seed = check_int("seed", seed, 0, _MASK64)
        if forgetting not in FORGETTING_MODES:
            raise ConfigError(f"forgetting must be one of {', '.join(FORGETTING_MODES)}; got {forgetting!r}")
        self.forgetting = forgetting
        tmf = math.inf if trace_max_factor == math.inf else check_number("trace_max_factor", trace_max_factor)
        if tmf < 1.0:
            raise ConfigError(f"trace_max_factor must be >= 1 (or inf to disable), got {trace_max_factor!r}")
        self.trace_max_factor = tmf
        m = self.n_in + 1
        self._trace_max = tmf * m / self.delta
        self._regularised = forgetting == "regularised"
        self._par = np.array([self.lam, self.delta, self.noise, self._trace_max, float(self._regularised)])
        # work space of the update kernel (never part of the state)
        self._scratch = np.zeros((3, m))
        self._L = np.zeros((m, m))
        self.reset()

    # ------------------------------------------------------------------ protocol
    @property
    def params(self) -> dict[str, Any]:
        return {
            "lam": self.lam,
            "delta": self.delta,
            "noise": self.noise,
            "seed": self.seed,
            "forgetting": self.forgetting,
            "trace_max_factor": self.trace_max_factor,
        }

    def reset(self) -> None:
        m = self.n_in + 1
        # regularised mode keeps the information matrix R = P⁻¹, exponential mode keeps P
        self._M = np.eye(m) * self.delta if self._regularised else np.eye(m) / self.delta
        self._W = np.zeros((self.n_out, m))
        self._rng = np.array([self.seed], dtype=np.uint64)
        self._n_samples = 0
        self._n_guarded = 0

    def summary(self) -> dict[str, Any]:
        P = self.P
        # Diagnostics must work on a wound-up (non-finite) exponential-mode P too.
        eig = np.linalg.eigvalsh(P) if np.isfinite(P).all() else np.array([math.nan])
        return {
            "learner": self.name,
            "n_samples": self._n_samples,
            "model_size": int(self._W.size),
            "forgetting": self.forgetting,
            "trace_P": float(np.trace(P)),
            "min_eig_P": float(eig[0]),
            "max_eig_P": float(eig[-1]),
            "forgetting_skipped": self._n_guarded,
        }

    def copy(self) -> "RLS":
        """An independent copy: arrays copied, hyper-parameters (never mutated) shared. The server
        publishes the residual with every model; deepcopy cost several times this."""
        out = copy.copy(self)
        for name in ("_M", "_W", "_rng", "_par", "_scratch", "_L"):
            setattr(out, name, getattr(self, name).copy())
        return out

    @property
    def P(self) -> np.ndarray:
        """The shared covariance P (n_in+1 square, bias last), a copy."""
        return np.linalg.inv(self._M) if self._regularised else self._M.copy()

    @property
    def weights(self) -> np.ndarray:
        """A copy of the weights, shape (n_out, n_in+1), bias last."""
        return self._W.copy()

    # ------------------------------------------------------------------ hooks
    # The public calls take a fast path, as LWPR's do: a float64 ndarray goes straight to the
    # kernel, which checks length and finiteness and refuses before touching anything; other
    # input, or input the kernel refuses, goes through the base class checks (InputError).
    def predict(self, x: Any) -> np.ndarray:
        out = np.empty(self.n_out)
        if type(x) is np.ndarray and x.dtype is _F64:
            try:
                if predict_into(x, self._W, out):
                    return out
            except TypeError:  # e.g. 2-D: numba has no specialisation for it
                pass
        if not predict_into(self._check(x, self.n_in, "x"), self._W, out):
            raise InputError("x must be finite")  # not reached: _check raised
        return out

    def _predict(self, x: np.ndarray) -> np.ndarray:
        return self.predict(x)

    def _predict_std(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.predict(x), np.zeros(self.n_out)

    def update(self, x: Any, y: Any) -> None:
        status = -2
        if type(x) is np.ndarray and x.dtype is _F64 and type(y) is np.ndarray and y.dtype is _F64:
            try:
                status = update(x, y, self._M, self._W, self._rng, self._par, self._L, self._scratch)
            except TypeError:
                pass
        if status == -2:
            xa, ya = self._check(x, self.n_in, "x"), self._check(y, self.n_out, "y")
            status = update(xa, ya, self._M, self._W, self._rng, self._par, self._L, self._scratch)
        if status < 0:
            raise InputError(f"rls: |x| and |y| must be <= {MAX_ABS:g}, got x={np.asarray(x).tolist()}, "
                             f"y={np.asarray(y).tolist()}")
        self._n_guarded += status
        self._n_samples += 1

    def _update(self, x: np.ndarray, y: np.ndarray) -> None:
        self.update(x, y)

    def _get_data(self) -> dict[str, Any]:
        return {
            ("R" if self._regularised else "P"): pack_array(self._M),
            "W": pack_array(self._W),
            "rng_state": int(self._rng[0]),
            "n_samples": self._n_samples,
            "n_guarded": self._n_guarded,
        }

    def _set_data(self, data: dict[str, Any]) -> None:
        m = self.n_in + 1
        key = "R" if self._regularised else "P"
        M = unpack_array(data[key], key).astype(np.float64, copy=False)
        W = unpack_array(data["W"], "W").astype(np.float64, copy=False)
        if M.shape != (m, m) or W.shape != (self.n_out, m):
            raise StateError(
                f"rls state has {key} {M.shape} and W {W.shape}; expected {(m, m)} and {(self.n_out, m)}"
            )
        if not (np.isfinite(M).all() and np.isfinite(W).all()):
            raise StateError(f"rls state holds non-finite {key} or W")
        rng_state = data["rng_state"]
        if not isinstance(rng_state, int) or not 0 <= rng_state <= _MASK64:
            raise StateError(f"rls rng_state must be a 64-bit unsigned integer, got {rng_state!r}")
        self._M = np.ascontiguousarray(M)
        self._W = np.ascontiguousarray(W)
        self._rng = np.array([rng_state], dtype=np.uint64)
        self._n_samples = int(data["n_samples"])
        self._n_guarded = int(data["n_guarded"])
