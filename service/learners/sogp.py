"""Sparse online Gaussian process (Csató & Opper 2002), faithful to OTL's C++ SOGP by default.

Model: basis vectors (BVs) b_1..b_M, weights α (M × n_out), C (M × M) and Q ≈ K_BV⁻¹. Predictive
mean αᵀk(x), variance k* + kᵀCk + σ² (one value shared by all outputs). Gaussian RBF kernel
k(x, x') = a · exp(−½ Σ_i ((x_i − x'_i) / l_i)²), isotropic or one l_i per input.

The default (``safe=False, forgetting=0``) is OTL step for step: same branches, floors (s² ≥ 1e-12,
γ < 1e-12 → 0, η from the un-floored γ), relative novelty test γ ≥ ε·k*, add-then-delete at
capacity with the score ‖α_i‖²/(Q_ii + C_ii) and the swap-last-into-slot order, so OTL's golden
traces are reproduced to round-off (tests/test_sogp.py). Two opt-in improvements:

``safe=True`` (numerical safety). OTL's posterior loses positive-definiteness when the noise is
small and data repeat: on a smooth 1-D trajectory the BV Gram matrix reaches cond ≈ 1e10, so
C = K⁻¹ΣK⁻¹ − K⁻¹ becomes the tiny difference of huge numbers, round-off makes Σ indefinite,
k* + kᵀCk < 0 is floored, r ≈ −1/σ² and the model turns NaN (§4.1 of the reference). Safe mode:

1. *Bounded conditioning* (libsogp's geometric deletion, made relative): after every full update,
   a BV whose own novelty 1/Q_ii (squared feature-space distance from the span of the other BVs)
   is below ``GEO_RATIO·ε·k*`` is removed with the KL-optimal formulas. Admission needs γ ≥ ε·k*,
   so this only drops BVs that later arrivals made redundant; it keeps cond(K_BV) ≲ M/(0.1 ε)
   (≈ 1e6 instead of 1e10), where C is representable to ~1e-10.
2. *Detection before any change*: every step checks the invariants of an exact posterior,
   0 ≤ γ ≤ s² ≤ k* (γ = k* − kᵀQk, s² − γ = kᵀ(Q + C)k the projected posterior variance), to a
   tolerance of 1e-9·k*, and that the intermediates are finite.
3. *Repair* on a violation (and every ``refresh_every`` updates): Q and C are rebuilt in O(M³) from
   a jittered Cholesky factor K = LLᵀ in whitened coordinates, where the posterior is
   S = I + LᵀCL with 0 ≺ S ⪯ I: S is symmetrised, its eigenvalues clipped to [1e-10, 1], and
   C = L⁻ᵀ(S − I)L⁻¹, Q = L⁻ᵀL⁻¹ (see _sogp_repair.py). If the step still fails the check, the least
   novel BV is removed (KL-optimal) and the repair repeated (≤ MAX_ESCALATIONS rounds); only then
   is the sample skipped (counted in summary()).
4. *Guarded arithmetic*: η = (s² + σ²)/(s² − γ + σ²) ≥ 1 (same value as 1/(1 + γr) in exact
   arithmetic, never a division by ≈ 0) and the predictive latent variance is clamped to [0, k*];
   non-finite means cannot arise, and would be reported as 0.

``forgetting = ρ`` in [0, 1) (exponential forgetting, OTL has none): every update first scales
C ← (1 − ρ)C, i.e. the posterior covariance at the BVs relaxes towards the prior,
Σ ← (1 − ρ)Σ + ρK. Old evidence is down-weighted by (1 − ρ)^age, so new data count as if only the
last ≈ 1/ρ samples had been seen, while Σ stays bounded by the prior K (no RLS-style covariance
wind-up). α is kept: where no new data arrive the mean stays, only less certain. The scaling is
fused into the rank-1 update of C, so it costs one multiply per entry. ρ = 1e-3 (≈ 10 s of memory
at 100 Hz) re-adapts to a +0.2 step within a few hundred updates where OTL keeps ≈ 85 % of the error.
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from ffcomp.service.errors import ConfigError, InputError, StateError
from ffcomp.service.learners import _sogp_kernels as kern
from ffcomp.service.learners._sogp_repair import repair
from ffcomp.service.learners.base import Learner, check_int, check_positive
from ffcomp.service.learners.state import pack_array, unpack_array


# Safe mode: geometric deletion of a BV whose own novelty 1/Q_ii < GEO_RATIO · ε · k*.
GEO_RATIO = 0.1
# Safe mode: periodic refresh of Q and C every REFRESH_FACTOR · capacity updates by default.
REFRESH_FACTOR = 10
# Safe mode: repair/delete rounds before a sample is skipped.
MAX_ESCALATIONS = 4


class SOGP(Learner):
    """Sparse online GP regression with a Gaussian RBF kernel; multi-output with shared BVs."""

    name = "sogp"
    format_version = 1

    def __init__(
        self,
        n_in: int,
        n_out: int,
        *,
        length_scale: float | Sequence[float] = 0.5,
        amplitude: float = 1.0,
        noise: float = 0.1,
        epsilon: float = 1e-3,
        capacity: int = 100,
        safe: bool = False,
        forgetting: float = 0.0,
        refresh_every: int = 0,
    ) -> None:
        """Keyword parameters (OTL has no defaults; ours are the original ROS code's, affw):

        length_scale (0.5): RBF length-scale l, one number (isotropic) or one per input (ARD), > 0.
        amplitude (1.0):  kernel amplitude a = k(x, x) (a variance), > 0.
        noise (0.1):      observation-noise VARIANCE σ² (added to s² and to the predictive
                          variance), > 0.
        epsilon (1e-3):   relative novelty threshold: x becomes a BV when γ ≥ ε·k(x,x); in (0, 1].
        capacity (100):   maximum number of BVs (KL-score deletion beyond it), integer ≥ 1.
        safe (False):     numerical-safety mode (geometric deletion, PD detection and repair,
                          guarded η and variance, never a non-finite prediction). False = OTL.
        forgetting (0.0): per-update forgetting rate ρ in [0, 1): C ← (1 − ρ)C on each update;
                          memory ≈ 1/ρ samples. 0 = none (OTL).
        refresh_every (0): safe mode only: also rebuild Q and C every this many updates
                          (0 = REFRESH_FACTOR · capacity).
        """
        super().__init__(n_in, n_out)
        self._ls = self._check_length_scale(length_scale, self.n_in)
        self._amplitude = check_positive("amplitude", amplitude)
        self._noise = check_positive("noise", noise)
        self._epsilon = check_positive("epsilon", epsilon)
        if self._epsilon > 1.0:
            raise ConfigError(f"epsilon must be in (0, 1] (relative to k(x,x)), got {epsilon!r}")
        self._capacity = check_int("capacity", capacity, 1)
        if not isinstance(safe, (bool, np.bool_)):
            raise ConfigError(f"safe must be a bool, got {safe!r}")
        self._safe = bool(safe)
        rho = check_positive("forgetting", forgetting, allow_zero=True)
        if rho >= 1.0:
            raise ConfigError(f"forgetting must be in [0, 1), got {forgetting!r}")
        self._forgetting = rho
        self._refresh_every = check_int("refresh_every", refresh_every, 0)

        self._par = np.zeros(kern.P_LS + self.n_in)
        self._par[kern.P_AMP] = self._amplitude
        self._par[kern.P_NOISE] = self._noise
        self._par[kern.P_EPS] = self._epsilon
        self._par[kern.P_KEEP] = 1.0 - rho
        self._par[kern.P_GEO] = GEO_RATIO * self._epsilon * self._amplitude
        self._par[kern.P_SAFE] = 1.0 if self._safe else 0.0
        self._par[kern.P_LS:] = 1.0 / np.asarray(self._ls, dtype=np.float64)
        self._refresh_period = self._refresh_every or REFRESH_FACTOR * self._capacity
        self._allocate()

    # ------------------------------------------------------------------ construction helpers
    @staticmethod
    def _check_length_scale(value: Any, n_in: int) -> list[float]:
        if isinstance(value, (list, tuple, np.ndarray)):
            vals = list(np.asarray(value, dtype=object).ravel())
            if len(vals) != n_in:
                raise ConfigError(
                    f"length_scale must be one number or {n_in} numbers (one per input), "
                    f"got {len(vals)}"
                )
            return [check_positive("length_scale", v) for v in vals]
        return [check_positive("length_scale", value)] * n_in

    def _allocate(self) -> None:
        n = self._capacity + 1
        self._bv = np.zeros((n, self.n_in))
        self._alpha = np.zeros((n, self.n_out))
        self._c = np.zeros((n, n))
        self._q = np.zeros((n, n))
        self._ist = np.zeros(kern.IST_LEN, dtype=np.int64)
        self._n_samples = 0
        self._wk = np.zeros((kern.N_WORK, max(n, self.n_out)))  # scratch, never part of the state

    # ------------------------------------------------------------------ protocol
    @property
    def params(self) -> dict[str, Any]:
        ls: float | list[float] = self._ls[0] if len(set(self._ls)) == 1 else list(self._ls)
        return {
            "length_scale": ls,
            "amplitude": self._amplitude,
            "noise": self._noise,
            "epsilon": self._epsilon,
            "capacity": self._capacity,
            "safe": self._safe,
            "forgetting": self._forgetting,
            "refresh_every": self._refresh_every,
        }

    @property
    def n_bv(self) -> int:
        return int(self._ist[kern.M])

    def reset(self) -> None:
        self._allocate()

    def summary(self) -> dict[str, Any]:
        ist = self._ist
        return {
            "learner": self.name,
            "n_samples": self._n_samples,
            "model_size": int(ist[kern.M]),
            "capacity": self._capacity,
            "full_updates": int(ist[kern.N_FULL]),
            "sparse_updates": int(ist[kern.N_SPARSE]),
            "deletions": int(ist[kern.N_DEL]),
            "geometric_deletions": int(ist[kern.N_GEO]),
            "repairs": int(ist[kern.N_REPAIR]),
            "refreshes": int(ist[kern.N_REFRESH]),
            "skipped": int(ist[kern.N_SKIP]),
            "safe": self._safe,
            "forgetting": self._forgetting,
        }

    # The public calls take a fast path for a contiguous float64 vector of the right length (the
    # kernels check finiteness themselves and refuse before touching anything); anything else, or
    # a refused vector, goes through the base class's checks, which raise the usual InputError.
    @staticmethod
    def _plain_vector(v: Any, n: int) -> bool:
        return (type(v) is np.ndarray and v.dtype == np.float64 and v.shape == (n,)
                and v.flags.c_contiguous)

    def predict(self, x: Any) -> np.ndarray:
        """Predictive mean only: O(M·n_in), skips the O(M²) variance (bit-identical to the mean
        of predict_std)."""
        if self._plain_vector(x, self.n_in):
            mean = np.empty(self.n_out)
            if kern.predict_mean(x, self._bv, self._alpha, self._ist, self._par, self._wk, mean):
                return mean
        return super().predict(x)

    def predict_std(self, x: Any) -> tuple[np.ndarray, np.ndarray]:
        if self._plain_vector(x, self.n_in):
            out = np.empty((2, self.n_out))
            if kern.predict_std(x, self._bv, self._alpha, self._c, self._ist, self._par, self._wk, out):
                return out[0], out[1]
        return super().predict_std(x)

    def _predict(self, x: np.ndarray) -> np.ndarray:
        mean = np.empty(self.n_out)
        if not kern.predict_mean(x, self._bv, self._alpha, self._ist, self._par, self._wk, mean):
            raise InputError(f"x must be finite, got {x.tolist()}")
        return mean

    def _predict_std(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        out = np.empty((2, self.n_out))
        if not kern.predict_std(x, self._bv, self._alpha, self._c, self._ist, self._par, self._wk, out):
            raise InputError(f"x must be finite, got {x.tolist()}")
        return out[0], out[1]

    def predict_var(self, x: Any) -> tuple[np.ndarray, float]:
        """(mean, predictive variance incl. σ²) as OTL's predict returns them (faithful mode: not
        clamped, may be negative once the model has degraded; safe mode: latent part in [0, k*])."""
        xa = self._check(x, self.n_in, "x")
        mean = np.empty(self.n_out)
        var = kern.predict_var(xa, self._bv, self._alpha, self._c, self._ist, self._par, self._wk, mean)
        return mean, float(var)

    def update(self, x: Any, y: Any) -> None:
        if self._plain_vector(x, self.n_in) and self._plain_vector(y, self.n_out):
            self._update(x, y)
        else:
            super().update(x, y)

    def _update(self, x: np.ndarray, y: np.ndarray) -> None:
        args = (x, y, self._bv, self._alpha, self._c, self._q, self._ist, self._par, self._wk,
                self._capacity)
        status = kern.update(*args)
        if status == kern.BAD_INPUT:
            self._check(x, self.n_in, "x")
            self._check(y, self.n_out, "y")
            raise InputError("x and y must be finite")  # not reached: the checks above raise
        if status == kern.NEEDS_REPAIR:  # safe mode only; nothing was changed
            for _ in range(MAX_ESCALATIONS):
                self._repair()
                self._ist[kern.N_REPAIR] += 1
                status = kern.update(*args)
                if status == kern.DONE or self._ist[kern.M] <= 1:
                    break
                # Still inconsistent: the BV set is too ill-conditioned for C to be represented
                # accurately. Drop its least novel BV (KL-optimal removal) and repair again.
                j = kern.least_novel_index(self._q, int(self._ist[kern.M]))
                kern.remove_bv(j, self._bv, self._alpha, self._c, self._q, self._ist, self._wk)
                self._ist[kern.N_GEO] += 1
            if status != kern.DONE:
                self._ist[kern.N_SKIP] += 1
                return
        self._n_samples += 1
        if self._safe and self._ist[kern.N_SINCE] >= self._refresh_period:
            self._repair()
            self._ist[kern.N_REFRESH] += 1

    def _repair(self) -> None:
        repair(self._bv, self._alpha, self._c, self._q, int(self._ist[kern.M]), self._par)
        self._ist[kern.N_SINCE] = 0

    # ------------------------------------------------------------------ state
    def basis(self) -> dict[str, np.ndarray]:
        """Copies of the live model: BVs, α, C, Q (in OTL's storage order)."""
        m = self.n_bv
        return {
            "bv": self._bv[:m].copy(),
            "alpha": self._alpha[:m].copy(),
            "C": self._c[:m, :m].copy(),
            "Q": self._q[:m, :m].copy(),
        }

    def _get_data(self) -> dict[str, Any]:
        b = self.basis()
        return {
            "n_samples": self._n_samples,
            "counters": pack_array(self._ist),
            "bv": pack_array(b["bv"]),
            "alpha": pack_array(b["alpha"]),
            "C": pack_array(b["C"]),
            "Q": pack_array(b["Q"]),
        }

    def _set_data(self, data: dict[str, Any]) -> None:
        ist = unpack_array(data["counters"], "counters")
        if ist.shape != (kern.IST_LEN,) or ist.dtype != np.int64:
            raise StateError(f"sogp counters must be {kern.IST_LEN} int64, got {ist.shape} {ist.dtype}")
        m = int(ist[kern.M])
        if not 0 <= m <= self._capacity:
            raise StateError(f"sogp state has {m} BVs, capacity is {self._capacity}")
        shapes = {"bv": (m, self.n_in), "alpha": (m, self.n_out), "C": (m, m), "Q": (m, m)}
        arrays = {}
        for key, shape in shapes.items():
            a = unpack_array(data[key], key)
            if a.shape != shape or a.dtype != np.float64:
                raise StateError(f"sogp {key} must be float64 of shape {shape}, got {a.shape} {a.dtype}")
            if not np.isfinite(a).all():  # a model that has gone bad is not worth restoring
                raise StateError(f"sogp state holds non-finite {key}")
            arrays[key] = a
        n_samples = int(data["n_samples"])
        if n_samples < 0:
            raise StateError(f"sogp n_samples must be >= 0, got {n_samples}")
        self._allocate()
        self._ist[:] = ist
        self._bv[:m] = arrays["bv"]
        self._alpha[:m] = arrays["alpha"]
        self._c[:m, :m] = arrays["C"]
        self._q[:m, :m] = arrays["Q"]
        self._n_samples = n_samples
