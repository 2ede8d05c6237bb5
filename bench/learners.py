"""`ffcomp bench learners [--quick] [--json FILE]`: speed and accuracy of every learner.

Workloads (issues 2 and 3):

* ``cross`` — y = max(e^{−10x₁²}, e^{−50x₂²}, 1.25e^{−5(x₁²+x₂²)}), x ~ U[−1, 1]².
  LWPR and RLS: 20 epochs × 1000 fresh samples, noise U(−0.05, 0.05) (LWPR's reference example,
  init_D = 50·I, init_alpha = 250, w_gen = 0.2). SOGP: 10 000 samples with noise N(0, 0.1²) — the
  distribution of OTL's own run (its training file has residual sd 0.1007, Gaussian-shaped),
  l = 0.2, amplitude 1, σ² = 0.01, ε = 1e-3, capacity 200 (``cross``) and 100 (``cross_cap100``).
  nMSE on the noiseless 41×41 grid x_i = −1 + 0.05 i, divided by the grid targets' variance.
* ``compensation`` — 6→3 velocity compensation on a circle, R = 1 m at 0.5 m/s, heading fixed,
  100 Hz, 60 s a pass, 5 passes. Inputs (vx, vy, ω, ax, ay, α) with vx = −v sin ωt,
  vy = v cos ωt, ω = v/R = 0.5 (constant, as in the reference run), ax, ay their derivatives,
  α = 0. Targets y₁ = cos10°·vx − sin10°·vy + 0.1ax + 0.02, y₂ = sin10°·vx + cos10°·vy + 0.1ay − 0.01,
  y₃ = ω + 0.05α + 0.03 + 0.2(vx² − vy²); training noise N(0, 0.01²). nMSE per output on the
  6000 noiseless trajectory points, divided by each target's variance along the trajectory.
  LWPR: norm_in = (0.5, 0.5, 1, 0.25, 0.25, 1), init_D = 10·I. SOGP: inputs divided by that
  norm_in, l = 0.5, σ² = 0.1, ε = 1e-3, capacity 100 (the original ROS settings). RLS: raw inputs.

Timing: ``time.perf_counter_ns`` around each public ``update()`` / ``predict()`` /
``predict_std()`` call (input checks and Python overhead included: what a caller pays). Updates
are timed over the whole training stream, predicts over the evaluation points with the final
model. ``predict_us_*`` is the mean only (what the compensator calls); ``predict_std_us_*`` adds
the learner's confidence (SOGP: the predictive variance, which OTL's predict always computes, so
compare OTL's predict figure and the ≤ 15 µs target with it). Compiled kernels are
warmed up on a throw-away learner first. The machine is shared: read p50 before mean.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from ffcomp.service.learners import REGISTRY, Learner, learner_class, make

NORM_IN = (0.5, 0.5, 1.0, 0.25, 0.25, 1.0)

# Reference figures from the issues (measured on this kind of machine; see the reference pages).
REFERENCE: dict[str, dict[str, dict[str, Any]]] = {
    "lwpr": {
        "cross": {"source": "LWPR reference C library", "nmse": 0.0215, "nmse_sd": 0.0015,
                  "model_size": 57, "model_size_sd": 2, "update_us_mean": 1.4, "predict_us_mean": 0.85},
        "compensation": {"source": "LWPR reference C library", "model_size": 36, "rfs_per_output": 12,
                         "nmse_y3": 7.3e-4, "update_us_mean": "2.5-2.9", "predict_us_mean": 1.6,
                         "target_predict_us_max": 15, "target_update_us_max": 40},
    },
    "rls": {
        "cross": {"source": "none (a linear model on a nonlinear target; for scale only)"},
        "compensation": {"source": "OTL RLS, one 3-output model, lambda 0.99, no dither",
                         "update_us_mean": 0.291, "predict_us_mean": 0.028,
                         "outcome": "NaN by pass 5 (covariance wind-up)", "target_update_us_max": 10},
    },
    "sogp": {
        "cross": {"source": "OTL SOGP C++ -O3", "capacity": 200, "nmse": 0.0087, "nmse_sd": 0.0012,
                  "model_size": 200, "update_us_mean": 59.1, "update_us_p50": 40.8, "update_us_p99": 223,
                  "predict_us_mean": 9.07, "target_update_us_max": 60,
                  "target_predict_std_us_max": 15, "note": "OTL's predict computes mean and variance: "
                  "compare its predict figures with our predict_std_us_*"},
        "cross_cap100": {"source": "OTL SOGP C++ -O3", "capacity": 100, "nmse": 0.169, "nmse_sd": 0.044,
                         "model_size": 100, "update_us_mean": 51.0, "update_us_p50": 51.2,
                         "update_us_p99": 113, "predict_us_mean": 3.05},
        "compensation": {"source": "OTL SOGP C++ -O3, affw settings, capacity 100, on RAW inputs (ours "
                                   "divides by norm_in, which lengthens the path in kernel units: 41 BVs; "
                                   "on raw inputs ours also saturates at 18); noise-free linear targets, "
                                   "so accuracy is not comparable",
                         "model_size": 18, "update_us_mean": 1.19, "predict_us_mean": 0.70},
    },
}


@dataclass(frozen=True)
class Scale:
    cross_epochs: int
    cross_per_epoch: int
    sogp_cross_samples: int
    circle_steps: int  # per pass
    circle_passes: int


FULL = Scale(cross_epochs=20, cross_per_epoch=1000, sogp_cross_samples=10_000, circle_steps=6000, circle_passes=5)
QUICK = Scale(cross_epochs=2, cross_per_epoch=500, sogp_cross_samples=1500, circle_steps=1500, circle_passes=1)


# ------------------------------------------------------------------------------------- data
def cross_f(x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    return np.maximum(np.maximum(np.exp(-10 * x1**2), np.exp(-50 * x2**2)), 1.25 * np.exp(-5 * (x1**2 + x2**2)))


def cross_grid() -> tuple[np.ndarray, np.ndarray]:
    g = -1.0 + 0.05 * np.arange(41)
    x1, x2 = np.meshgrid(g, g, indexing="ij")
    X = np.column_stack([x1.ravel(), x2.ravel()])
    return X, cross_f(X[:, 0], X[:, 1])[:, None]


def cross_train_lwpr(scale: Scale, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    n = scale.cross_epochs * scale.cross_per_epoch
    X = rng.uniform(-1.0, 1.0, size=(n, 2))
    Y = cross_f(X[:, 0], X[:, 1]) + rng.uniform(-0.05, 0.05, size=n)
    return X, Y[:, None]


def cross_train_sogp(scale: Scale, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1.0, 1.0, size=(scale.sogp_cross_samples, 2))
    Y = cross_f(X[:, 0], X[:, 1]) + rng.normal(0.0, 0.1, size=len(X))
    return X, Y[:, None]


def circle_pass(steps: int) -> tuple[np.ndarray, np.ndarray]:
    """One pass of the compensation workload, noiseless: inputs (steps, 6), targets (steps, 3)."""
    t = np.arange(steps) / 100.0
    v, r = 0.5, 1.0
    w = v / r
    vx, vy = -v * np.sin(w * t), v * np.cos(w * t)
    ax, ay = -v * w * np.cos(w * t), -v * w * np.sin(w * t)
    om, al = np.full_like(t, w), np.zeros_like(t)
    X = np.column_stack([vx, vy, om, ax, ay, al])
    c, s = math.cos(math.radians(10.0)), math.sin(math.radians(10.0))
    Y = np.column_stack([
        c * vx - s * vy + 0.1 * ax + 0.02,
        s * vx + c * vy + 0.1 * ay - 0.01,
        om + 0.05 * al + 0.03 + 0.2 * (vx**2 - vy**2),
    ])
    return X, Y


# ------------------------------------------------------------------------------------- runs
@dataclass(frozen=True)
class Case:
    learner: str
    workload: str
    params: dict[str, Any]
    n_in: int
    n_out: int
    data: Callable[[Scale], tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]
    """scale → (X_train, Y_train, X_eval, Y_eval) in the learner's input units"""


def _cross_lwpr_data(scale: Scale) -> tuple[np.ndarray, ...]:
    X, Y = cross_train_lwpr(scale, seed=1)
    return (X, Y, *cross_grid())


def _cross_sogp_data(scale: Scale) -> tuple[np.ndarray, ...]:
    X, Y = cross_train_sogp(scale, seed=1)
    return (X, Y, *cross_grid())


def _circle_data(scale: Scale, divide_by: tuple[float, ...] | None = None) -> tuple[np.ndarray, ...]:
    X, Y = circle_pass(scale.circle_steps)
    Xtr = np.tile(X, (scale.circle_passes, 1))
    Ytr = np.tile(Y, (scale.circle_passes, 1)) + np.random.default_rng(2).normal(0.0, 0.01, size=(len(Xtr), 3))
    if divide_by is not None:
        d = np.asarray(divide_by)
        return Xtr / d, Ytr, X / d, Y
    return Xtr, Ytr, X, Y


CASES: list[Case] = [
    Case("lwpr", "cross", {"init_D": 50.0, "init_alpha": 250.0, "w_gen": 0.2}, 2, 1, _cross_lwpr_data),
    Case("lwpr", "compensation", {"norm_in": NORM_IN, "init_D": 10.0}, 6, 3, _circle_data),
    Case("rls", "cross", {"lam": 0.999}, 2, 1, _cross_lwpr_data),
    Case("rls", "compensation", {"lam": 0.999}, 6, 3, _circle_data),
    Case("sogp", "cross", {"length_scale": 0.2, "amplitude": 1.0, "noise": 0.01, "epsilon": 1e-3, "capacity": 200},
         2, 1, _cross_sogp_data),
    Case("sogp", "cross_cap100",
         {"length_scale": 0.2, "amplitude": 1.0, "noise": 0.01, "epsilon": 1e-3, "capacity": 100},
         2, 1, _cross_sogp_data),
    Case("sogp", "compensation", {"length_scale": 0.5, "noise": 0.1, "epsilon": 1e-3, "capacity": 100}, 6, 3,
         lambda scale: _circle_data(scale, NORM_IN)),
]


def _stats(ns: np.ndarray) -> dict[str, float]:
    us = ns / 1e3
    return {"mean": float(us.mean()), "p50": float(np.percentile(us, 50)), "p99": float(np.percentile(us, 99))}


def _warm_up(case: Case) -> None:
    """Compile/load every kernel the timed run will use, on a throw-away learner."""
    lrn = make(case.learner, case.n_in, case.n_out, **case.params)
    rng = np.random.default_rng(0)
    for _ in range(50):
        x = rng.uniform(-1.0, 1.0, size=case.n_in)
        lrn.update(x, rng.uniform(-1.0, 1.0, size=case.n_out))
        lrn.predict(x)
        lrn.predict_std(x)


def run_case(case: Case, scale: Scale) -> dict[str, Any]:
    Xtr, Ytr, Xev, Yev = case.data(scale)
    _warm_up(case)
    lrn: Learner = make(case.learner, case.n_in, case.n_out, **case.params)
    clock = time.perf_counter_ns
    upd = np.empty(len(Xtr), dtype=np.int64)
    for i in range(len(Xtr)):
        x, y = Xtr[i], Ytr[i]
        t0 = clock()
        lrn.update(x, y)
        upd[i] = clock() - t0
    pred = np.empty((len(Xev), case.n_out))
    prd = np.empty(len(Xev), dtype=np.int64)
    for i in range(len(Xev)):
        x = Xev[i]
        t0 = clock()
        p = lrn.predict(x)
        prd[i] = clock() - t0
        pred[i] = p
    # predict_std: the learner's mean *and* confidence (SOGP's OTL figure and its 15 us target
    # are for mean and variance; LWPR's for its confidence bound)
    prs = np.empty(len(Xev), dtype=np.int64)
    for i in range(len(Xev)):
        x = Xev[i]
        t0 = clock()
        lrn.predict_std(x)
        prs[i] = clock() - t0
    var = Yev.var(axis=0)
    nmse = (np.mean((pred - Yev) ** 2, axis=0) / var).tolist()
    u, p, ps = _stats(upd), _stats(prd), _stats(prs)
    summary = lrn.summary()
    return {
        "predict_us_mean": p["mean"], "predict_us_p50": p["p50"], "predict_us_p99": p["p99"],
        "predict_std_us_mean": ps["mean"], "predict_std_us_p50": ps["p50"], "predict_std_us_p99": ps["p99"],
        "update_us_mean": u["mean"], "update_us_p50": u["p50"], "update_us_p99": u["p99"],
        "nmse": nmse,
        "model_size": int(summary["model_size"]),
        "n_updates": int(len(Xtr)),
        "n_predicts": int(len(Xev)),
        "params": {k: list(v) if isinstance(v, tuple) else v for k, v in case.params.items()},
        "reference": REFERENCE[case.learner][case.workload],
    }


# ------------------------------------------------------------------------------------- report
def machine_note() -> dict[str, Any]:
    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        load = list(os.getloadavg())
    except OSError:
        load = []
    import numba

    return {
        "cpu_model": cpu,
        "cpus": os.cpu_count(),
        "load_average_1_5_15": load,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "numba": numba.__version__,
        "note": "shared machine: timings are noisy, p50 is the most robust figure",
    }


def format_table(results: dict[str, dict[str, dict[str, Any]]]) -> str:
    head = (f"{'learner':<6} {'workload':<13} {'upd mean':>9} {'p50':>7} {'p99':>8} "
            f"{'pred mean':>9} {'p50':>7} {'p99':>7} {'+std mean':>9} {'p50':>7} {'size':>5}  "
            f"nMSE per output        reference")
    lines = [head, "-" * len(head)]
    for name, per in results.items():
        for workload, r in per.items():
            ref = r["reference"]
            ref_txt = ", ".join(f"{k} {v}" for k, v in ref.items()
                                if k in ("nmse", "nmse_y3", "model_size", "update_us_mean", "predict_us_mean"))
            nm = " ".join(f"{v:.3g}" for v in r["nmse"])
            lines.append(
                f"{name:<6} {workload:<13} {r['update_us_mean']:9.2f} {r['update_us_p50']:7.2f} "
                f"{r['update_us_p99']:8.2f} {r['predict_us_mean']:9.2f} {r['predict_us_p50']:7.2f} "
                f"{r['predict_us_p99']:7.2f} {r['predict_std_us_mean']:9.2f} {r['predict_std_us_p50']:7.2f} "
                f"{r['model_size']:5d}  {nm:<22} {ref_txt}"
            )
    lines.append("times in µs per call (perf_counter_ns around the public call); pred = predict() (mean), "
                 "+std = predict_std() (mean and confidence/variance); nMSE = MSE / Var(target)")
    return "\n".join(lines)


def compare_with_c(lib: Any, scale: Scale) -> dict[str, dict[str, Any]]:
    """Our LWPR against the C library on the LWPR workloads (bench/lwpr_c.py: same streams,
    alternating blocks, CPU time, medians)."""
    from ffcomp.bench import lwpr_c

    out = {}
    for case in CASES:
        if case.learner == "lwpr":
            Xtr, Ytr, Xev, _ = case.data(scale)
            out[case.workload] = lwpr_c.compare(lib, case.n_in, case.n_out, case.params, Xtr, Ytr, Xev)
    return out


def format_c_table(per: dict[str, dict[str, Any]]) -> str:
    head = (f"{'LWPR vs C':<13} {'level':<7} {'upd ours':>9} {'C':>7} {'ratio':>6} "
            f"{'pred ours':>9} {'C':>7} {'ratio':>6}  RFs ours/C  max |Δpred|")
    lines = [head, "-" * len(head)]
    for workload, r in per.items():
        for level in ("call", "kernel"):
            lines.append(
                f"{workload:<13} {level:<7} {r[f'update_{level}_ours_us_median']:9.2f} "
                f"{r[f'update_{level}_c_us_median']:7.2f} {r[f'update_{level}_ratio']:6.2f} "
                f"{r[f'predict_{level}_ours_us_median']:9.2f} {r[f'predict_{level}_c_us_median']:7.2f} "
                f"{r[f'predict_{level}_ratio']:6.2f}  {r['model_size_ours']:>4}/{r['model_size_c']:<5} "
                f"{r['max_abs_prediction_difference']:.3g}")
    lines.append("µs per call, medians over blocks of thread CPU time; call = from Python (ours: the public "
                 "method, C: ctypes), kernel = from a numba loop (no Python on either side)")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="ffcomp bench learners", description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="small workloads (a few seconds), for smoke tests")
    ap.add_argument("--json", metavar="FILE", help="also write the results as JSON to FILE")
    ap.add_argument("--lwpr-c", metavar="LIB", help="the reference LWPR C library, built by you (a liblwpr.so): "
                    "compare our LWPR with it on both LWPR workloads in this run (see bench/lwpr_c.py)")
    ap.add_argument("--only", metavar="LEARNER", action="append", choices=sorted(REGISTRY),
                    help="run only this learner (repeatable); default: every registered learner")
    args = ap.parse_args(argv)
    names = args.only or sorted(REGISTRY)
    # Every requested learner must import: a missing one is an error, never a silent skip.
    for name in names:
        try:
            learner_class(name)
        except ImportError as exc:
            print(f"ffcomp bench learners: learner {name!r} cannot be imported: {exc}", file=sys.stderr)
            return 1
    uncovered = sorted(set(names) - {c.learner for c in CASES})
    if uncovered:
        print(f"ffcomp bench learners: no workload defined for learner(s) {', '.join(uncovered)}", file=sys.stderr)
        return 1
    c_lib = None
    if args.lwpr_c:
        from ffcomp.bench import lwpr_c

        try:
            c_lib = lwpr_c.load(args.lwpr_c)
        except lwpr_c.CLibraryError as exc:
            print(f"ffcomp bench learners: --lwpr-c: {exc}", file=sys.stderr)
            return 1
    scale = QUICK if args.quick else FULL
    machine = machine_note()
    results: dict[str, dict[str, dict[str, Any]]] = {}
    for case in CASES:
        if case.learner in names:
            results.setdefault(case.learner, {})[case.workload] = run_case(case, scale)
    machine["load_average_after"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else []
    print(f"ffcomp bench learners ({'quick' if args.quick else 'full'}) on {machine['cpu_model']}, "
          f"{machine['cpus']} CPUs, load {machine['load_average_1_5_15']}")
    print(format_table(results))
    vs_c: dict[str, Any] = {"library": None, "note": "not measured: no --lwpr-c LIB given"}
    if c_lib is not None and "lwpr" in names:
        vs_c = {"library": str(args.lwpr_c), "workloads": compare_with_c(c_lib, scale)}
        print(format_c_table(vs_c["workloads"]))
    else:
        print(f"reference LWPR C library: {vs_c['note'] if c_lib is None else 'not measured (lwpr not run)'}")
    if args.json:
        doc = {"learners": results, "lwpr_vs_c": vs_c, "machine": machine,
               "scale": {"quick": bool(args.quick), **scale.__dict__}}
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(doc, fh, indent=2)
        print(f"wrote {args.json}")
    bad = [f"{n}/{w}" for n, per in results.items() for w, r in per.items()
           if not all(math.isfinite(v) for v in r["nmse"])]
    if bad:
        print(f"ffcomp bench learners: non-finite nMSE in {', '.join(bad)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
