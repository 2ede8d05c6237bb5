"""The reference LWPR C library (a shared object built by the user), driven through ctypes.

Only for ``ffcomp bench learners --lwpr-c PATH``: the repo ships none of the library's code, the
user builds ``liblwpr.so`` from its own sources and passes its path. ``LWPR_Model`` is declared
here field by field (the library's public struct, built without MATLAB), so parameters are set
the way a C program sets them: the flags and thresholds as fields, init_D / init_alpha by the
library's setters, norm_in / norm_out in the arrays the library allocated.

Two ways of calling it, matching the two ways our LWPR is timed:

* :meth:`CLwpr.predict` / :meth:`CLwpr.update` from Python (ctypes marshalling included, as our
  public methods include numba's dispatcher);
* :func:`c_loop_kernels`: numba loops that call the C functions directly from compiled code,
  with no Python between calls, to compare with our kernels called from a numba loop.
"""
from __future__ import annotations

import ctypes
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

_D = ctypes.c_double
_PD = ctypes.POINTER(ctypes.c_double)


class _Model(ctypes.Structure):
    _fields_ = [
        ("nIn", ctypes.c_int), ("nInStore", ctypes.c_int), ("nOut", ctypes.c_int), ("n_data", ctypes.c_int),
        ("mean_x", _PD), ("var_x", _PD), ("name", ctypes.c_char_p),
        ("diag_only", ctypes.c_int), ("meta", ctypes.c_int),
        ("meta_rate", _D), ("penalty", _D),
        ("init_alpha", _PD), ("norm_in", _PD), ("norm_out", _PD), ("init_D", _PD), ("init_M", _PD),
        ("w_gen", _D), ("w_prune", _D), ("init_lambda", _D), ("final_lambda", _D), ("tau_lambda", _D),
        ("init_S2", _D), ("add_threshold", _D),
        ("kernel", ctypes.c_int), ("update_D", ctypes.c_int),
        ("sub", ctypes.c_void_p), ("ws", ctypes.c_void_p), ("storage", _PD), ("xn", _PD), ("yn", _PD),
    ]


class CLibraryError(RuntimeError):
    pass


def load(path: str | Path) -> ctypes.CDLL:
    """The library at ``path``, with the prototypes this module uses; CLibraryError if it is not an
    LWPR library."""
    try:
        lib = ctypes.CDLL(str(Path(path).resolve()))
        predict, update = lib.lwpr_predict, lib.lwpr_update
        init, free = lib.lwpr_init_model, lib.lwpr_free_model
        set_d, set_alpha = lib.lwpr_set_init_D_spherical, lib.lwpr_set_init_alpha
    except (OSError, AttributeError) as exc:
        raise CLibraryError(f"{path}: not a usable LWPR C library ({exc})") from None
    predict.argtypes = [ctypes.c_void_p, ctypes.c_void_p, _D, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
    predict.restype = None
    update.argtypes = [ctypes.c_void_p] * 5
    update.restype = ctypes.c_int
    init.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_int, ctypes.c_char_p]
    init.restype = ctypes.c_int
    free.argtypes = [ctypes.c_void_p]
    free.restype = None
    set_d.argtypes = [ctypes.c_void_p, _D]
    set_d.restype = ctypes.c_int
    set_alpha.argtypes = [ctypes.c_void_p, _D]
    set_alpha.restype = ctypes.c_int
    return lib


class CLwpr:
    """One C model with the parameters our LWPR takes as scalars (spherical init_D, scalar
    init_alpha); everything else at the library's defaults, which are ours too."""

    SCALARS = ("w_gen", "w_prune", "init_lambda", "final_lambda", "tau_lambda", "init_S2", "add_threshold",
               "penalty", "meta_rate")
    FLAGS = ("diag_only", "meta", "update_D")

    def __init__(self, lib: ctypes.CDLL, n_in: int, n_out: int, *, cutoff: float = 0.001,
                 norm_in: Any = 1.0, norm_out: Any = 1.0, init_D: float = 25.0, init_alpha: float = 50.0,
                 **params: Any) -> None:
        self.lib, self.n_in, self.n_out, self.cutoff = lib, n_in, n_out, float(cutoff)
        self.model = _Model()
        self.ptr = ctypes.addressof(self.model)
        if not lib.lwpr_init_model(self.ptr, n_in, n_out, b"bench"):
            raise CLibraryError("lwpr_init_model failed")
        for name, value in params.items():
            if name in self.SCALARS:
                setattr(self.model, name, float(value))
            elif name in self.FLAGS:
                setattr(self.model, name, int(bool(value)))
            elif name == "kernel":
                setattr(self.model, name, {"gaussian": 0, "bisquare": 1}[value])
            else:
                raise CLibraryError(f"parameter {name!r} is not wired to the C library here")
        if not (lib.lwpr_set_init_D_spherical(self.ptr, float(init_D))
                and lib.lwpr_set_init_alpha(self.ptr, float(init_alpha))):
            raise CLibraryError("the C library refused init_D or init_alpha")
        for field, value, n in (("norm_in", norm_in, n_in), ("norm_out", norm_out, n_out)):
            arr = np.broadcast_to(np.asarray(value, dtype=np.float64), (n,))
            dest = getattr(self.model, field)
            for i in range(n):
                dest[i] = float(arr[i])
        self._y = np.zeros(n_out)
        self._yp = np.zeros(n_out)
        self._y_ptr = self._y.ctypes.data
        self._yp_ptr = self._yp.ctypes.data

    def close(self) -> None:
        if self.ptr:
            self.lib.lwpr_free_model(self.ptr)
            self.ptr = 0

    def __del__(self) -> None:
        self.close()

    def predict(self, x: np.ndarray) -> np.ndarray:
        self.lib.lwpr_predict(self.ptr, x.ctypes.data, self.cutoff, self._y_ptr, None, None)
        return self._y.copy()

    def update(self, x: np.ndarray, y: np.ndarray) -> None:
        if not self.lib.lwpr_update(self.ptr, x.ctypes.data, y.ctypes.data, self._yp_ptr, None):
            raise CLibraryError("lwpr_update could not allocate a receptive field")

    @property
    def model_size(self) -> int:
        """Receptive fields over all outputs (each LWPR_SubModel starts with its numRFS)."""
        size = ctypes.sizeof(_SubModel)
        return sum(_SubModel.from_address(self.model.sub + d * size).numRFS for d in range(self.n_out))


class _SubModel(ctypes.Structure):
    _fields_ = [("numRFS", ctypes.c_int), ("numPointers", ctypes.c_int), ("n_pruned", ctypes.c_int),
                ("rf", ctypes.c_void_p), ("model", ctypes.c_void_p)]


def c_loop_kernels(lib: ctypes.CDLL) -> tuple[Callable[..., int], Callable[..., int]]:
    """(predict_loop, update_loop): numba functions that run the C library over rows of X (and Y)
    and return the CPU-clock nanoseconds spent, the C calls made straight from compiled code."""
    import numba

    c_predict, c_update = lib.lwpr_predict, lib.lwpr_update

    @numba.njit
    def predict_loop(model: int, X: np.ndarray, cutoff: float, out: np.ndarray) -> None:
        for i in range(X.shape[0]):
            c_predict(model, X[i].ctypes.data, cutoff, out[i].ctypes.data, 0, 0)

    @numba.njit
    def update_loop(model: int, X: np.ndarray, Y: np.ndarray, yp: np.ndarray) -> None:
        for i in range(X.shape[0]):
            c_update(model, X[i].ctypes.data, Y[i].ctypes.data, yp.ctypes.data, 0)

    return predict_loop, update_loop


def our_loop_kernels() -> tuple[Callable[..., None], Callable[..., int]]:
    """(predict_loop, update_loop) over our LWPR kernels from compiled code, the counterpart of
    :func:`c_loop_kernels`. update_loop stops after the sample that filled the RF store (returns
    the rows done), so that the caller can grow it as LWPR.update would."""
    import numba

    from ffcomp.service.learners import _lwpr_kernels as K

    k_predict, k_update = K.predict_mean, K.update

    @numba.njit
    def predict_loop(X: np.ndarray, data: np.ndarray, ist: np.ndarray, fp: np.ndarray, out: np.ndarray) -> None:
        for i in range(X.shape[0]):
            k_predict(X[i], data, ist, fp, out[i])

    @numba.njit
    def update_loop(X: np.ndarray, Y: np.ndarray, data: np.ndarray, ist: np.ndarray, fp: np.ndarray,
                    ws: np.ndarray) -> int:
        for i in range(X.shape[0]):
            if k_update(X[i], Y[i], data, ist, fp, ws) >= data.shape[1]:
                return i + 1
        return X.shape[0]

    return predict_loop, update_loop


def _block_ns(fn: Callable[[], Any]) -> int:
    t0 = time.thread_time_ns()
    fn()
    return time.thread_time_ns() - t0


def compare(lib: ctypes.CDLL, n_in: int, n_out: int, params: dict[str, Any], X: np.ndarray, Y: np.ndarray,
            X_eval: np.ndarray, block: int = 250) -> dict[str, Any]:
    """Our LWPR against the C library on one workload, in ONE process: the same training stream and
    evaluation points, blocks of ``block`` samples alternating between the two, CPU time of the
    thread per block (a preempted stretch does not count), medians over blocks, per call.

    Two levels: ``call`` (from Python: our public predict()/update() against the C functions via
    ctypes) and ``kernel`` (from a numba loop: our compiled kernels against the C functions called
    from compiled code, no Python on either side). Predictions of the two are compared too."""
    from ffcomp.service.learners import make

    X, Y, X_eval = (np.ascontiguousarray(a, dtype=np.float64) for a in (X, Y, X_eval))
    ours_call, ours_loop = make("lwpr", n_in, n_out, **params), make("lwpr", n_in, n_out, **params)
    c_call, c_loopm = CLwpr(lib, n_in, n_out, **params), CLwpr(lib, n_in, n_out, **params)
    c_pred_loop, c_upd_loop = c_loop_kernels(lib)
    o_pred_loop, o_upd_loop = our_loop_kernels()
    yp = np.zeros(n_out)
    warm = make("lwpr", n_in, n_out, **params)  # compile the loops before timing
    o_upd_loop(X[:3], Y[:3], warm._data, warm._ist, warm._fp, warm._ws)
    o_pred_loop(X[:3], warm._data, warm._ist, warm._fp, np.zeros((3, n_out)))
    c_warm = CLwpr(lib, n_in, n_out, **params)
    c_upd_loop(c_warm.ptr, X[:3], Y[:3], yp)
    c_pred_loop(c_warm.ptr, X[:3], c_call.cutoff, np.zeros((3, n_out)))
    c_warm.close()

    def ours_update_rows(rows: slice) -> None:
        Xb, Yb = X[rows], Y[rows]
        i = 0
        while i < len(Xb):
            done = o_upd_loop(Xb[i:], Yb[i:], ours_loop._data, ours_loop._ist, ours_loop._fp, ours_loop._ws)
            ours_loop._n_samples += done
            i += done
            if ours_loop._ist[:, 0].max() >= ours_loop._data.shape[1] and ours_loop._data.shape[1] < ours_loop.max_rfs:
                ours_loop._grow()

    def call_update(model: Any, rows: slice) -> None:
        for i in range(rows.start, rows.stop):
            model.update(X[i], Y[i])

    def call_predict(model: Any, rows: slice) -> None:
        for i in range(rows.start, rows.stop):
            model.predict(X_eval[i])

    times: dict[str, list[float]] = {k: [] for k in (
        "update_call_ours", "update_call_c", "update_kernel_ours", "update_kernel_c",
        "predict_call_ours", "predict_call_c", "predict_kernel_ours", "predict_kernel_c")}
    for start in range(0, len(X), block):
        rows = slice(start, min(start + block, len(X)))
        n = rows.stop - rows.start
        times["update_call_ours"].append(_block_ns(lambda: call_update(ours_call, rows)) / n)
        times["update_call_c"].append(_block_ns(lambda: call_update(c_call, rows)) / n)
        times["update_kernel_ours"].append(_block_ns(lambda: ours_update_rows(rows)) / n)
        times["update_kernel_c"].append(_block_ns(lambda: c_upd_loop(c_loopm.ptr, X[rows], Y[rows], yp)) / n)
    out_o, out_c = np.zeros((len(X_eval), n_out)), np.zeros((len(X_eval), n_out))
    for _ in range(3):  # the evaluation set is small: three passes for enough blocks
        for start in range(0, len(X_eval), block):
            rows = slice(start, min(start + block, len(X_eval)))
            n = rows.stop - rows.start
            times["predict_call_ours"].append(_block_ns(lambda: call_predict(ours_call, rows)) / n)
            times["predict_call_c"].append(_block_ns(lambda: call_predict(c_call, rows)) / n)
            times["predict_kernel_ours"].append(_block_ns(lambda: o_pred_loop(
                X_eval[rows], ours_loop._data, ours_loop._ist, ours_loop._fp, out_o[rows])) / n)
            times["predict_kernel_c"].append(_block_ns(lambda: c_pred_loop(
                c_loopm.ptr, X_eval[rows], c_call.cutoff, out_c[rows])) / n)
    res: dict[str, Any] = {f"{k}_us_median": round(float(np.median(v)) / 1e3, 3) for k, v in times.items()}
    for op in ("update", "predict"):
        for level in ("call", "kernel"):
            res[f"{op}_{level}_ratio"] = round(res[f"{op}_{level}_ours_us_median"] / res[f"{op}_{level}_c_us_median"], 3)
    res["model_size_ours"], res["model_size_c"] = ours_call.model_size, c_call.model_size
    res["max_abs_prediction_difference"] = float(np.abs(out_o - out_c).max())
    res["block"] = block
    c_call.close()
    c_loopm.close()
    return res
