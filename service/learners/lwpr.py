"""Locally Weighted Projection Regression, following the reference C library (LWPR 1.2.6).

Every output dimension has its own, independent set of receptive fields (RFs); inputs and
outputs are divided by ``norm_in`` / ``norm_out``; each RF fits a local linear model by
incremental PLS and learns its distance metric D = MᵀM by stochastic gradient descent
(optionally with IDBD learning rates).  Fed the same stream with the same settings, this class
reproduces the reference's golden traces bit for bit (tests/test_lwpr.py).

Speed: one predict and one update are each a single compiled numba call (:mod:`._lwpr_kernels`,
no fastmath so the arithmetic stays the reference's) on a model held as preallocated,
contiguous per-RF records whose capacity doubles as RFs are added.  A float64 input vector
skips numpy's checks (the kernel checks length and finiteness and refuses before touching
anything).  The kernels have fixed signatures and compile when this module is first imported:
~18 s of CPU once per installation, afterwards loaded from numba's on-disk cache (~0.3 s), so
no sample ever waits for the compiler.

Decisions where the reference C library is quirky:

* **Pruning rule.** When the second-highest activation exceeds ``w_prune`` the C library deletes
  the RF with the *smaller* trace(D), i.e. the *wider* one; the Matlab code and the documentation
  delete the *narrower* one.  ``prune_rule="wider"`` (default) reproduces the C library,
  ``prune_rule="narrower"`` the Matlab/documented rule.  With the default ``w_prune=1.0`` neither
  fires for either kernel (activations never exceed 1), so the default model only grows.
* **Value returned by an update.** ``update_return`` gives exactly what ``lwpr_update``
  returns: a *post-update* blend of the trustworthy RFs that were updated (an
  optimistic "training" fit, not a prediction made before learning).
* **sum_w** is updated inside the regression step (C order), so the metric update sees a W that
  already includes the current sample; an RF becomes trustworthy once n_1 > 2N (C rule, not the
  Matlab "all n_r > 2N").
* **N = 1 read of e_cv[-1]** in the C code is replaced by a harmless in-range read: the value is
  never used (the metric is not updated that early).
* **diag_only with a full init_D**: like the C library, only the diagonal of M (and of D) is
  learned; off-diagonal entries of D stay as initialised.
* Cached slopes (``predict_J``) are not implemented; they only change the speed of the C library.

Memory bound (not in the reference): at most ``max_rfs`` RFs per output.  When a new RF is needed
and the cap is reached, ``rf_cap_policy="recycle"`` (default) re-initialises the RF that has gone
longest without being updated at the new centre (so the model keeps tracking a drifting operating
range with bounded memory); ``"stop"`` refuses new RFs (the model is then frozen in size and
unseen regions keep predicting from existing RFs or 0).  ``summary()`` counts both events.
"""
from __future__ import annotations

import copy
import math
from typing import Any

import numpy as np

from ffcomp.service.errors import ConfigError, InputError, StateError
from ffcomp.service.learners import _lwpr_kernels as K
from ffcomp.service.learners.base import Learner, check_int, check_number, check_positive_array
from ffcomp.service.learners.state import pack_array, unpack_array

_KERNELS = {"gaussian": K.KERNEL_GAUSSIAN, "bisquare": K.KERNEL_BISQUARE}
_PRUNE_RULES = {"wider": K.PRUNE_WIDER, "narrower": K.PRUNE_NARROWER}
_CAP_POLICIES = {"recycle": K.CAP_RECYCLE, "stop": K.CAP_STOP}
# RF slots allocated at first (then doubled as RFs are added). An RF record is 409 floats (3.3 KB)
# for 6 inputs: 16 slots x 3 outputs was 157 KB per model before it learned anything, twice per
# robot on the server (working + published), i.e. 314 MB for 1000 robots (issue #16).
_INITIAL_CAPACITY = 2
_F64 = np.dtype(np.float64)


def _in_range(name: str, value: Any, lo: float, hi: float, *, lo_open: bool = True,
              hi_open: bool = False) -> float:
    v = check_number(name, value)
    bad_lo = v <= lo if lo_open else v < lo
    bad_hi = v >= hi if hi_open else v > hi
    if bad_lo or bad_hi:
        lb, hb = ("(" if lo_open else "["), (")" if hi_open else "]")
        raise ConfigError(f"{name} must be in {lb}{lo}, {hi}{hb}, got {value!r}")
    return v


def _flag(name: str, value: Any) -> bool:
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)) and value in (0, 1):
        return bool(value)
    raise ConfigError(f"{name} must be a bool (or 0/1), got {value!r}")


def _choice(name: str, value: Any, options: dict[str, int]) -> str:
    if not isinstance(value, str) or value.lower() not in options:
        raise ConfigError(f"{name} must be one of {', '.join(map(repr, options))}, got {value!r}")
    return value.lower()


def _plain(a: Any) -> Any:
    """A parameter value as given, turned into plain floats / lists (exact)."""
    arr = np.asarray(a, dtype=np.float64)
    return float(arr) if arr.ndim == 0 else arr.tolist()


class LWPR(Learner):
    """LWPR regressor (reference C library semantics); see the module docstring.

    Parameters (keyword-only, defaults of ``lwpr_init_model`` unless noted):

    norm_in (1.0)      input normalisation, scalar or one per input (x̃ = x / norm_in)
    norm_out (1.0)     output normalisation, scalar or one per output
    kernel             "gaussian" (default) or "bisquare"
    diag_only (True)   learn only the diagonal of the distance metric
    update_D (True)    learn the distance metric at all
    init_D (25.0)      initial metric of new RFs: scalar (spherical), vector (diagonal) or an
                       SPD n_in×n_in matrix (its Cholesky factor is the initial M)
    init_alpha (50.0)  metric learning rate, scalar or n_in×n_in matrix
    meta (False)       IDBD adaptation of the learning rates; meta_rate (250.0) its rate
    penalty (1e-6)     weight of the Σ D² regulariser
    w_gen (0.1)        create an RF when no activation exceeds this
    w_prune (1.0)      prune one of two RFs when the second activation exceeds this
    init_lambda (0.999), final_lambda (0.99999), tau_lambda (0.9999)   forgetting schedule
    init_S2 (1e-10)    initial SSs2 of a projection
    add_threshold (0.5) add a PLS projection when MSE_R / MSE_{R-1} < this
    cutoff (0.001)     prediction ignores RFs with activation <= cutoff (C-example value)
    prune_rule         "wider" (C library, default) or "narrower" (Matlab / documentation)
    max_rfs (1000)     cap on RFs per output (not in the reference); rf_cap_policy "recycle"
                       (default) or "stop" decides what happens at the cap
    model_name ("")    free text (the reference's ``name``)
    """

    name = "lwpr"
    format_version = 1

    def __init__(
        self,
        n_in: int,
        n_out: int,
        *,
        norm_in: Any = 1.0,
        norm_out: Any = 1.0,
        kernel: str = "gaussian",
        diag_only: bool = True,
        update_D: bool = True,
        init_D: Any = 25.0,
        init_alpha: Any = 50.0,
        meta: bool = False,
        meta_rate: float = 250.0,
        penalty: float = 1e-6,
        w_gen: float = 0.1,
        w_prune: float = 1.0,
        init_lambda: float = 0.999,
        final_lambda: float = 0.99999,
        tau_lambda: float = 0.9999,
        init_S2: float = 1e-10,
        add_threshold: float = 0.5,
        cutoff: float = 0.001,
        prune_rule: str = "wider",
        max_rfs: int = 1000,
        rf_cap_policy: str = "recycle",
        model_name: str = "",
        **unknown: Any,
    ) -> None:
        super().__init__(n_in, n_out)
        if unknown:
            raise ConfigError(
                f"unknown parameter(s) for learner 'lwpr': {', '.join(sorted(unknown))}")
        N, M = self.n_in, self.n_out
        self._norm_in = check_positive_array("norm_in", norm_in, (N,))
        self._norm_out = check_positive_array("norm_out", norm_out, (M,))
        self.kernel = _choice("kernel", kernel, _KERNELS)
        self.diag_only = _flag("diag_only", diag_only)
        self.update_D = _flag("update_D", update_D)
        self.meta = _flag("meta", meta)
        self.meta_rate = _in_range("meta_rate", meta_rate, 0.0, math.inf)
        self.penalty = _in_range("penalty", penalty, 0.0, math.inf, lo_open=False)
        self.w_gen = _in_range("w_gen", w_gen, 0.0, 1.0)
        self.w_prune = _in_range("w_prune", w_prune, 0.0, math.inf)
        self.init_lambda = _in_range("init_lambda", init_lambda, 0.0, 1.0)
        self.final_lambda = _in_range("final_lambda", final_lambda, 0.0, 1.0)
        self.tau_lambda = _in_range("tau_lambda", tau_lambda, 0.0, 1.0, lo_open=False)
        self.init_S2 = _in_range("init_S2", init_S2, 0.0, math.inf)
        self.add_threshold = _in_range("add_threshold", add_threshold, 0.0, math.inf)
        self.cutoff = _in_range("cutoff", cutoff, 0.0, 1.0, lo_open=False, hi_open=True)
        self.prune_rule = _choice("prune_rule", prune_rule, _PRUNE_RULES)
        self.rf_cap_policy = _choice("rf_cap_policy", rf_cap_policy, _CAP_POLICIES)
        self.max_rfs = check_int("max_rfs", max_rfs, 1, 1_000_000)
        if not isinstance(model_name, str):
            raise ConfigError(f"model_name must be a string, got {model_name!r}")
        self.model_name = model_name
        self._init_D_param = init_D
        self._init_alpha_param = init_alpha
        init_D_mat, init_M_mat = self._metric_from_param(init_D)
        init_alpha_mat = check_positive_array("init_alpha", init_alpha, (N, N))

        o_ni, o_no, o_d, o_m, o_a, size = K.fp_offsets(N, M)
        fp = np.zeros(size)
        fp[K.FP_W_GEN] = self.w_gen
        fp[K.FP_W_PRUNE] = self.w_prune
        fp[K.FP_INIT_LAMBDA] = self.init_lambda
        fp[K.FP_FINAL_LAMBDA] = self.final_lambda
        fp[K.FP_TAU_LAMBDA] = self.tau_lambda
        fp[K.FP_INIT_S2] = self.init_S2
        fp[K.FP_ADD_THRESHOLD] = self.add_threshold
        fp[K.FP_PENALTY] = self.penalty
        fp[K.FP_META_RATE] = self.meta_rate
        fp[K.FP_CUTOFF] = self.cutoff
        fp[K.FP_N_IN] = N
        fp[K.FP_N_OUT] = M
        fp[K.FP_KERNEL] = _KERNELS[self.kernel]
        fp[K.FP_DIAG_ONLY] = self.diag_only
        fp[K.FP_UPDATE_D] = self.update_D
        fp[K.FP_META] = self.meta
        fp[K.FP_PRUNE_RULE] = _PRUNE_RULES[self.prune_rule]
        fp[K.FP_MAX_RFS] = self.max_rfs
        fp[K.FP_CAP_POLICY] = _CAP_POLICIES[self.rf_cap_policy]
        # D stays exactly diagonal when only its diagonal is learned from a diagonal start
        off_diagonal = init_D_mat - np.diag(np.diag(init_D_mat))
        fp[K.FP_D_DIAGONAL] = self.diag_only and not np.any(off_diagonal)
        fp[o_ni:o_no] = self._norm_in
        fp[o_no:o_d] = self._norm_out
        fp[o_d:o_m] = init_D_mat.ravel(order="F")
        fp[o_m:o_a] = init_M_mat.ravel(order="F")
        fp[o_a:size] = init_alpha_mat.ravel(order="F")
        self._fp = fp
        self._reclen = K.record_length(N)
        self._ws = np.zeros(K.workspace_size(N, M))
        self.reset()

    # ----------------------------------------------------------------------------- parameters
    def _metric_from_param(self, init_D: Any) -> tuple[np.ndarray, np.ndarray]:
        """(D, M) with M the upper Cholesky factor, as the reference's three setters compute it."""
        N = self.n_in
        try:
            a = np.asarray(init_D, dtype=np.float64)
        except (TypeError, ValueError):
            raise ConfigError(
                f"init_D must be a number, a vector or a matrix, got {init_D!r:.80}") from None
        if not np.all(np.isfinite(a)):
            raise ConfigError(f"init_D must be finite, got {init_D!r:.80}")
        if a.ndim <= 1:
            if a.ndim == 1 and a.shape != (N,):
                raise ConfigError(f"init_D as a vector must have {N} entries, got {a.shape[0]}")
            diag = np.full(N, float(a)) if a.ndim == 0 else a
            if not np.all(diag > 0):
                raise ConfigError(f"init_D must be positive, got {init_D!r:.80}")
            return np.diag(diag), np.diag(np.sqrt(diag))
        if a.shape != (N, N):
            raise ConfigError(f"init_D must be a number, {N} numbers or a {N}x{N} matrix, "
                              f"got shape {a.shape}")
        if not np.array_equal(a, a.T):
            raise ConfigError("init_D must be symmetric")
        ok, R = K.cholesky_upper(np.ascontiguousarray(a.ravel(order="F")), N)
        if not ok:
            raise ConfigError("init_D must be positive definite")
        return a.copy(), R.reshape((N, N), order="F")

    @property
    def params(self) -> dict[str, Any]:
        return {
            "norm_in": self._norm_in.tolist(),
            "norm_out": self._norm_out.tolist(),
            "kernel": self.kernel,
            "diag_only": self.diag_only,
            "update_D": self.update_D,
            "init_D": _plain(self._init_D_param),
            "init_alpha": _plain(self._init_alpha_param),
            "meta": self.meta,
            "meta_rate": self.meta_rate,
            "penalty": self.penalty,
            "w_gen": self.w_gen,
            "w_prune": self.w_prune,
            "init_lambda": self.init_lambda,
            "final_lambda": self.final_lambda,
            "tau_lambda": self.tau_lambda,
            "init_S2": self.init_S2,
            "add_threshold": self.add_threshold,
            "cutoff": self.cutoff,
            "prune_rule": self.prune_rule,
            "max_rfs": self.max_rfs,
            "rf_cap_policy": self.rf_cap_policy,
            "model_name": self.model_name,
        }

    # ----------------------------------------------------------------------------- model store
    def reset(self) -> None:
        self._data = np.zeros((self.n_out, min(_INITIAL_CAPACITY, self.max_rfs), self._reclen))
        self._ist = np.zeros((self.n_out, K.IST_SIZE), dtype=np.int64)
        self._n_samples = 0
        self._ws[:] = 0.0

    _ARRAYS = ("_norm_in", "_norm_out", "_fp", "_ws", "_data", "_ist")  # everything an update writes

    def copy(self) -> "LWPR":
        """An independent copy: the arrays are copied, the rest (hyper-parameters, ints, strings,
        never mutated after construction) is shared. The server publishes one per robot every
        50 ms; deepcopy walked every object in the interpreter, this copies the arrays.

        The RF store is copied up to the RFs in use plus the one free slot that the kernel needs
        for its next update (see update()), not its doubled capacity: a published model is only
        read, and a copy that learns grows again as the original would have."""
        out = copy.copy(self)
        for name in self._ARRAYS:
            if name != "_data":
                setattr(out, name, getattr(self, name).copy())
        used = min(int(self._ist[:, K.IST_NUM].max()) + 1, self._data.shape[1])
        out._data = self._data[:, :used].copy()
        return out

    def _grow(self) -> None:
        """Double the RF capacity (up to max_rfs); RF records are copied unchanged."""
        cap = self._data.shape[1]
        new = np.zeros((self.n_out, min(2 * cap, self.max_rfs), self._reclen))
        new[:, :cap] = self._data
        self._data = new

    # ----------------------------------------------------------------------------- learning
    # The public calls are overridden with a fast path: a float64 ndarray goes straight to the
    # kernel, which checks its length and finiteness itself and refuses before touching
    # anything (numpy's own checks would cost more than the whole prediction).  Other input, and
    # input the kernel refuses or numba cannot take (e.g. 2-D), goes through the base class
    # checks, which convert it or raise InputError naming the problem.
    def _sample(self, v: Any, n: int, what: str) -> Any:
        if type(v) is np.ndarray and v.dtype is _F64:
            return v
        return self._check(v, n, what)

    def predict(self, x: Any) -> np.ndarray:
        x = self._sample(x, self.n_in, "x")
        y = np.empty(self.n_out)
        try:
            ok = K.predict_mean(x, self._data, self._ist, self._fp, y)
        except TypeError:
            ok = K.predict_mean(self._check(x, self.n_in, "x"), self._data, self._ist, self._fp, y)
        if not ok:
            self._check(x, self.n_in, "x")  # raises InputError naming the problem
            raise InputError("x must be finite")  # not reached
        return y

    def predict_std(self, x: Any) -> tuple[np.ndarray, np.ndarray]:
        """(mean, conf): conf is the reference's confidence bound (local predictive variances
        plus the spread between local models); 1e20·norm_out where no RF contributes."""
        out = self._predict_conf(x, None)
        return out[0], out[1]

    def predict_full(self, x: Any, cutoff: float | None = None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(y, conf, max_w) per output, like ``lwpr_predict`` with conf and max_w requested.
        No RF contributing gives y = 0 and conf = 1e20·norm_out (reference convention)."""
        out = self._predict_conf(x, cutoff)
        return out[0], out[1], out[2]

    def _predict_conf(self, x: Any, cutoff: float | None) -> np.ndarray:
        x = self._sample(x, self.n_in, "x")
        fp = self._fp
        if cutoff is not None:
            fp = fp.copy()
            fp[K.FP_CUTOFF] = _in_range("cutoff", cutoff, 0.0, 1.0, lo_open=False, hi_open=True)
        out = np.empty((3, self.n_out))
        try:
            ok = K.predict_conf(x, self._data, self._ist, fp, out)
        except TypeError:
            ok = K.predict_conf(self._check(x, self.n_in, "x"), self._data, self._ist, fp, out)
        if not ok:
            self._check(x, self.n_in, "x")
            raise InputError("x must be finite")  # not reached
        return out

    def _predict(self, x: np.ndarray) -> np.ndarray:
        return self.predict(x)

    def _predict_std(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.predict_std(x)

    def update(self, x: Any, y: Any) -> None:
        x = self._sample(x, self.n_in, "x")
        y = self._sample(y, self.n_out, "y")
        try:
            biggest = K.update(x, y, self._data, self._ist, self._fp, self._ws)
        except TypeError:
            biggest = K.update(self._check(x, self.n_in, "x"), self._check(y, self.n_out, "y"),
                               self._data, self._ist, self._fp, self._ws)
        if biggest < 0:  # nothing was touched; raise the base class's InputError
            self._check(x, self.n_in, "x")
            self._check(y, self.n_out, "y")
            raise InputError("x and y must be finite")  # not reached: one check above raises
        self._n_samples += 1
        # the kernel adds at most one RF per output and call: keep one free slot ready
        if biggest >= self._data.shape[1] and self._data.shape[1] < self.max_rfs:
            self._grow()

    def _update(self, x: np.ndarray, y: np.ndarray) -> None:
        self.update(x, y)

    def update_return(self, x: Any, y: Any) -> np.ndarray:
        """Learn one sample and return what the reference's ``lwpr_update`` returns (a copy)."""
        self.update(x, y)
        return self._ws[:self.n_out].copy()

    # ----------------------------------------------------------------------------- diagnostics
    def _rf_field(self, d: int, name: str) -> np.ndarray:
        start, stop, shape = K.field_slices(self.n_in)[name]
        num = int(self._ist[d, K.IST_NUM])
        return self._data[d, :num, start:stop].reshape((num,) + shape)

    def rfs(self, d: int) -> dict[str, np.ndarray]:
        """All fields of output d's RFs (copies; matrices column-major as stored → transposed
        back to (row, col))."""
        out = {}
        for name, (_, _, shape) in K.field_slices(self.n_in).items():
            v = self._rf_field(d, name).copy()
            out[name] = np.swapaxes(v, 1, 2) if len(shape) == 2 else v
        return out

    @property
    def model_size(self) -> int:
        return int(self._ist[:, K.IST_NUM].sum())  # summary() walks every RF

    def summary(self) -> dict[str, Any]:
        N = self.n_in
        counts = [int(v) for v in self._ist[:, K.IST_NUM]]
        nregs, traces = [], []
        for d in range(self.n_out):
            nregs.extend(self._rf_field(d, "nReg").tolist())
            D = self._rf_field(d, "D")
            traces.extend((np.trace(D, axis1=1, axis2=2) / N).tolist())
        return {
            "learner": self.name,
            "n_samples": self._n_samples,
            "model_size": sum(counts),
            "rfs_per_output": counts,
            "mean_nreg": float(np.mean(nregs)) if nregs else 0.0,
            "max_nreg": int(max(nregs)) if nregs else 0,
            "mean_trD_over_N": float(np.mean(traces)) if traces else 0.0,
            "n_pruned": [int(v) for v in self._ist[:, K.IST_PRUNED]],
            "n_recycled": [int(v) for v in self._ist[:, K.IST_RECYCLED]],
            "n_refused": [int(v) for v in self._ist[:, K.IST_REFUSED]],
            "max_rfs": self.max_rfs,
        }

    # ----------------------------------------------------------------------------- state
    def _get_data(self) -> dict[str, Any]:
        kmax = int(self._ist[:, K.IST_NUM].max())
        fields = {}
        for name, (start, stop, shape) in K.field_slices(self.n_in).items():
            v = self._data[:, :kmax, start:stop].reshape((self.n_out, kmax) + shape)
            fields[name] = pack_array(v)
        return {
            "n_samples": self._n_samples,
            "counters": pack_array(self._ist),
            "last_update_yp": pack_array(self._ws[:self.n_out]),
            "rf": fields,
        }

    def _set_data(self, data: dict[str, Any]) -> None:
        try:
            ist = unpack_array(data["counters"], "counters")
            last_yp = unpack_array(data["last_update_yp"], "last_update_yp")
            n_samples = data["n_samples"]
            rf = data["rf"]
        except (KeyError, TypeError) as exc:
            raise StateError(f"lwpr state data is missing {exc}") from None
        if ist.shape != (self.n_out, K.IST_SIZE) or ist.dtype != np.int64:
            raise StateError(f"lwpr counters must be int64 of shape ({self.n_out}, {K.IST_SIZE})")
        if last_yp.shape != (self.n_out,):
            raise StateError(f"lwpr last_update_yp must have shape ({self.n_out},)")
        if not isinstance(n_samples, int) or n_samples < 0:
            raise StateError(f"lwpr n_samples must be a non-negative int, got {n_samples!r}")
        kmax = int(ist[:, K.IST_NUM].max())
        if ist.min() < 0 or kmax > self.max_rfs:
            raise StateError(f"lwpr RF counts {ist[:, K.IST_NUM].tolist()} are invalid "
                             f"(max_rfs={self.max_rfs})")
        slices = K.field_slices(self.n_in)
        if not isinstance(rf, dict) or set(rf) != set(slices):
            raise StateError("lwpr state rf fields do not match this version's layout")
        cap = _INITIAL_CAPACITY
        while cap <= kmax:  # the capacity the doubling rule would have reached
            cap *= 2
        cap = min(cap, self.max_rfs)
        store = np.zeros((self.n_out, cap, self._reclen))
        for name, (start, stop, shape) in slices.items():
            v = unpack_array(rf[name], f"rf.{name}")
            if v.shape != (self.n_out, kmax) + shape or v.dtype != np.float64:
                raise StateError(f"lwpr rf.{name} has shape {v.shape}, expected "
                                 f"{(self.n_out, kmax) + shape}")
            store[:, :kmax, start:stop] = v.reshape(self.n_out, kmax, stop - start)
        nreg = store[:, :kmax, slices["nReg"][0]]
        for d in range(self.n_out):
            n = int(ist[d, K.IST_NUM])
            if n and (np.any(nreg[d, :n] < 1) or np.any(nreg[d, :n] > self.n_in)):
                raise StateError("lwpr rf.nReg out of range")
        if not np.all(np.isfinite(store)):
            raise StateError("lwpr state contains non-finite numbers")
        self._data = store
        self._ist = np.ascontiguousarray(ist)
        self._ws[:self.n_out] = last_yp
        self._n_samples = n_samples

