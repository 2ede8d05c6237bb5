"""A robot that changes while it drives (not in the paper): slow wear, a sagging battery, a new floor.

The SSL robot carries the tracking experiment's constant disturbance, and on top of it:

* ``wear_circle`` / ``wear_star``: one wheel's gain (the right rear one) falls linearly from 1.0 to
  0.75 of its value over the whole run;
* ``sag``: every wheel's gain falls from 1.0 to 0.85 of its value over the run (rectangle);
* ``floor``: at mid-run the floor changes, sideways slip 0.75 → 0.6 and forward slip 0.9 → 0.8
  (a step; circle).

Every controller runs as shipped (the ``ssl_omni`` preset) for ``learn`` iterations with learning on
and one frozen, on several seeds; the controllers of one seed share one noise stream. The targets:
the learners are ≥ 50 % below the uncompensated robot on xy and ω by iteration 3 and keep within
1.25 × their own iteration-3 error afterwards (frozen included), and no learner is ever worse than
the uncompensated robot (no harm).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from ffcomp.sim import schedules
from ffcomp.sim.experiments.common import (Options, drive, md_table, no_harm, pyplot, seed_for, write_json)
from ffcomp.sim.loop import IterationRunner
from ffcomp.sim.metrics import omni_metrics, velocity_errors
from ffcomp.sim.omni import RIGHT_REAR_WHEEL, TRACKING_DISTURBANCE, OmniParams, OmniRobot
from ffcomp.sim.progress import Progress
from ffcomp.sim.setups import SSLLink, describe_controllers, ssl_run
from ffcomp.sim.trajectories import Trajectory, circle, rounded_rectangle, star

CONTROLLERS = ("none", "pd", "rls", "lwpr", "sogp")
KEEP_PACE = ("lwpr", "sogp")
TAIL = 0.6  # s of standstill after each pass (IterationRunner's default)


@dataclass(frozen=True)
class Scenario:
    name: str
    trajectory: Callable[[], Trajectory]
    schedule: Callable[[float], schedules.Schedule]
    """run length (s of driving) → the disturbance schedule"""
    what: str
    drifts: bool = True
    """the robot changes throughout (wear, sag), not at one instant (a step)"""


def _wear(T: float) -> schedules.Schedule:
    g = list(TRACKING_DISTURBANCE.wheel_gain)
    g[RIGHT_REAR_WHEEL] *= 0.75
    return schedules.linear(TRACKING_DISTURBANCE, 0.0, T, wheel_gain=tuple(g))


def _sag(T: float) -> schedules.Schedule:
    return schedules.linear(TRACKING_DISTURBANCE, 0.0, T, wheel_gain=tuple(0.85 * g for g in TRACKING_DISTURBANCE.wheel_gain))


def _floor(T: float) -> schedules.Schedule:
    return schedules.step(TRACKING_DISTURBANCE, T / 2, slip_x=0.6, slip_y_forward=0.8)


SCENARIOS: dict[str, Scenario] = {
    "wear_circle": Scenario("wear_circle", circle, _wear, "right rear wheel gain × 1.0 → 0.75 over the run, circle"),
    "wear_star": Scenario("wear_star", star, _wear, "right rear wheel gain × 1.0 → 0.75 over the run, star"),
    "sag": Scenario("sag", rounded_rectangle, _sag, "every wheel gain × 1.0 → 0.85 over the run, rectangle"),
    "floor": Scenario("floor", circle, _floor, "slip_x 0.75 → 0.6, forward slip 0.9 → 0.8 at mid-run, circle",
                      drifts=False),
}


def plan(opts: Options) -> dict:
    if opts.quick:
        return {"scenarios": ["wear_circle", "floor"], "controllers": ["none", "lwpr"], "learn": 3, "frozen": 1, "seeds": 1}
    return {"scenarios": list(SCENARIOS), "controllers": list(CONTROLLERS), "learn": 7, "frozen": 1, "seeds": 3}


def run(opts: Options) -> dict:
    p = plan(opts)
    learning = [True] * p["learn"] + [False] * p["frozen"]
    progress = Progress(len(p["scenarios"]) * p["seeds"] * len(p["controllers"]) * len(learning), "drift")
    results: dict = {}
    for si, name in enumerate(p["scenarios"]):
        sc = SCENARIOS[name]
        traj = sc.trajectory()
        ticks = IterationRunner.ticks_for(traj, TAIL)
        run_length = len(learning) * ticks * traj.dt
        per_seed: dict[str, list[list[dict]]] = {c: [] for c in p["controllers"]}
        held: dict[str, list[dict]] = {c: [] for c in p["controllers"] if c in KEEP_PACE}
        step_logs: dict[str, list] = {}
        t_frozen = p["learn"] * ticks * traj.dt  # driven time at the start of the frozen pass
        # the step at mid-run (floor) lands in this iteration (1-based), this many ticks into it
        step_it, step_tick = divmod(len(learning) * ticks // 2, ticks)
        step_it += 1
        for k in range(p["seeds"]):
            for ctrl in p["controllers"]:
                plant = OmniRobot(OmniParams(dt=traj.dt), schedule=sc.schedule(run_length))
                r = ssl_run(ctrl, traj, None, seed_for(opts.seed + k, "drift", si), backend=opts.backend,
                            robot_id=f"ssl-drift-{name}-{ctrl}-s{k}", plant=plant)
                keep = (step_it - 1, step_it) if not sc.drifts and ctrl == "none" else ()
                rows, logs = drive(r, learning, omni_metrics, progress, f"{name} {ctrl} seed {opts.seed + k}", keep=keep)
                per_seed[ctrl].append(rows)
                if logs:
                    step_logs.setdefault(ctrl, []).append(logs)
                if ctrl in held and sc.drifts:
                    held[ctrl].append(_held_frozen_pass(sc, traj, run_length, t_frozen, learning, ctrl, opts, si, k, name))
        results[name] = {c: _summarise(runs) for c, runs in per_seed.items()}
        for ctrl, runs in held.items():
            if runs:
                results[name][ctrl]["frozen_if_held"] = _held_summary(runs, results[name][ctrl], p)
        if step_logs.get("none"):
            for ctrl in KEEP_PACE:
                if ctrl in results[name]:
                    results[name][ctrl]["step_floor"] = _step_floor(step_logs["none"], results[name][ctrl], step_it, step_tick,
                                                                     traj.dt)
    progress.close()
    out = {
        "experiment": "drift", "quick": opts.quick, "seed": opts.seed, "backend": opts.backend.name, "plan": p,
        "scenarios": {n: {"what": SCENARIOS[n].what, "trajectory": SCENARIOS[n].trajectory().describe()}
                      for n in p["scenarios"]},
        "controllers": describe_controllers("ssl", p["controllers"]),
        "no_harm": no_harm({n: {c: r["per_seed"] for c, r in by.items()} for n, by in results.items()}),
        "drift": {**results, "targets": targets(results, p)},
    }
    return out


def _held_frozen_pass(sc: Scenario, traj: Trajectory, run_length: float, t_frozen: float, learning: list[bool],
                      ctrl: str, opts: Options, si: int, k: int, name: str) -> dict:
    """The same run (same seed, same learning), but the robot stops changing when learning is
    frozen: what the frozen pass scores when the model is not outrun by the wear during it."""
    base = sc.schedule(run_length)
    plant = OmniRobot(OmniParams(dt=traj.dt), schedule=schedules.then(base, t_frozen, lambda t, d: base(t_frozen)))
    r = ssl_run(ctrl, traj, None, seed_for(opts.seed + k, "drift", si), backend=opts.backend,
                robot_id=f"ssl-drift-{name}-{ctrl}-held-s{k}", plant=plant)
    rows, _ = drive(r, learning, omni_metrics, None, "")
    return rows[-1]


def _held_summary(last_rows: list[dict], summary: dict, p: dict) -> dict:
    it3 = min(3, p["learn"]) - 1
    xy = float(np.mean([r["vel_rmse_xy"] for r in last_rows]))
    w = float(np.mean([r["vel_rmse"][2] for r in last_rows]))
    return {"rmse_xy": xy, "rmse_w": w, "over_it3_xy": xy / summary["rmse_xy"][it3],
            "over_it3_w": w / summary["rmse_w"][it3]}


def _step_floor(none_logs: list[dict], summary: dict, step_it: int, step_tick: int, dt: float,
                link: SSLLink = SSLLink()) -> dict:
    """What the step's iteration would score at best: until the first command that can answer the
    new floor reaches the robot (the loop's delay plus one period) the robot meets the new floor with
    the old compensation, so its error grows by what the step adds to the uncompensated robot's error
    (that iteration's against the one before, tick by tick); from then on the error is taken at the
    learner's own iteration-3 level, as if it had re-learned at once. An estimate (it assumes the
    step's effect adds to the compensated error as it does to the uncompensated one), not a bound."""
    n_react = round(link.tau / dt) + 1
    it3 = 2
    floors_xy = []
    for logs in none_logs:
        before, after = (velocity_errors(logs[i], (0, 1, 2))[:, :2] for i in (step_it - 1, step_it))
        n = min(len(before), len(after))
        react = slice(step_tick, min(step_tick + n_react, n))
        added = after[react] - before[react]
        level = summary["rmse_xy"][it3] ** 2
        floors_xy.append(float(np.sqrt((((added ** 2).sum(axis=1)).sum() + n * level) / n)))
    floor_xy = float(np.mean(floors_xy))
    return {"iteration": step_it, "reaction_s": n_react * dt, "rmse_xy_at_best": floor_xy,
            "over_it3_xy_at_best": floor_xy / summary["rmse_xy"][it3]}


def _summarise(runs: list[list[dict]]) -> dict:
    """Per iteration the mean over seeds, and every seed's rows."""
    xy = np.array([[r["vel_rmse_xy"] for r in rows] for rows in runs])
    w = np.array([[r["vel_rmse"][2] for r in rows] for rows in runs])
    return {"rmse_xy": xy.mean(axis=0).tolist(), "rmse_w": w.mean(axis=0).tolist(),
            "rmse_xy_per_seed": xy.tolist(), "rmse_w_per_seed": w.tolist(),
            "stats_last": [rows[-1].get("stats") for rows in runs],
            "per_seed": runs}


def targets(results: dict, p: dict) -> dict:
    """Keeps pace: LWPR and SOGP ≥ 50 % below none on xy and ω by iteration 3 (mean over seeds),
    every later iteration ≤ 1.25 × their own iteration 3."""
    out: dict = {}
    it3 = min(3, p["learn"]) - 1
    for name, by in results.items():
        if "none" not in by:
            continue
        base = by["none"]
        for ctrl in KEEP_PACE:
            if ctrl not in by:
                continue
            r = by[ctrl]
            cut_xy = 100 * (1 - r["rmse_xy"][it3] / base["rmse_xy"][it3])
            cut_w = 100 * (1 - r["rmse_w"][it3] / base["rmse_w"][it3])
            later_xy = max(x / r["rmse_xy"][it3] for x in r["rmse_xy"][it3:])
            later_w = max(x / r["rmse_w"][it3] for x in r["rmse_w"][it3:])
            out[f"{name}.{ctrl}"] = {"cut_it3_xy_pct": cut_xy, "cut_it3_w_pct": cut_w,
                                     "worst_later_over_it3_xy": later_xy, "worst_later_over_it3_w": later_w,
                                     "met": cut_xy >= 50 and cut_w >= 50 and later_xy <= 1.25 and later_w <= 1.25}
    out["met"] = bool(out) and all(v["met"] for v in out.values() if isinstance(v, dict))
    return out


def markdown(res: dict) -> str:
    p = res["plan"]
    n_it = p["learn"] + p["frozen"]
    parts = [f"## Drift: a robot that changes while it drives\n\nIterations 1–{p['learn']} learn, "
             f"{p['learn'] + 1}–{n_it} frozen; {p['seeds']} seed(s), mean shown. Cells: translational RMSE (m/s) "
             f"/ rotational RMSE (rad/s). Every controller as shipped (preset `ssl_omni`).\n"]
    for name, by in res["drift"].items():
        if name == "targets":
            continue
        parts.append(f"\n### {name}: {res['scenarios'][name]['what']}\n")
        header = ["controller"] + [f"it{i}{'*' if i > p['learn'] else ''}" for i in range(1, n_it + 1)]
        rows = [[c] + [f"{x:.3f} / {w:.3f}" for x, w in zip(r["rmse_xy"], r["rmse_w"])] for c, r in by.items()]
        parts.append(md_table(header, rows))
    t = res["drift"]["targets"]
    rows = [[k, f"{v['cut_it3_xy_pct']:.0f} % / {v['cut_it3_w_pct']:.0f} %",
             f"{v['worst_later_over_it3_xy']:.2f} / {v['worst_later_over_it3_w']:.2f}", "met" if v["met"] else "NOT met"]
            for k, v in t.items() if isinstance(v, dict)]
    parts.append("\n\n(* = learning frozen)\n\n**Keeps pace** (≥ 50 % below none by it3; later ≤ 1.25 × it3):\n")
    parts.append(md_table(["scenario.learner", "cut at it3 xy / ω", "worst later / it3 xy / ω", "target"], rows))
    held = [[f"{name}.{c}", f"{r['rmse_xy'][-1]:.3f} / {r['rmse_w'][-1]:.3f}",
             f"{r['frozen_if_held']['rmse_xy']:.3f} / {r['frozen_if_held']['rmse_w']:.3f}",
             f"{r['frozen_if_held']['over_it3_xy']:.2f} / {r['frozen_if_held']['over_it3_w']:.2f}"]
            for name, by in res["drift"].items() if name != "targets"
            for c, r in by.items() if "frozen_if_held" in r]
    if held:
        parts.append("\n\n**The frozen pass, and the robot still changing during it.** With learning frozen the "
                     "model cannot follow the wear that goes on during the pass. The same runs with the robot "
                     "held as it was when learning froze:\n")
        parts.append(md_table(["scenario.learner", "frozen pass xy / ω", "robot held: xy / ω", "held / it3 xy / ω"], held))
    steps = [[f"{name}.{c}", f"it{r['step_floor']['iteration']}", f"{r['rmse_xy'][r['step_floor']['iteration'] - 1]:.3f}",
              f"{r['step_floor']['rmse_xy_at_best']:.3f}", f"{r['step_floor']['over_it3_xy_at_best']:.2f}"]
             for name, by in res["drift"].items() if name != "targets" for c, r in by.items() if "step_floor" in r]
    if steps:
        t_react = next(r["step_floor"]["reaction_s"] for by in res["drift"].values() if isinstance(by, dict)
                       for r in by.values() if isinstance(r, dict) and "step_floor" in r)
        parts.append(f"\n\n**What the loop's delay alone costs the step's iteration.** No compensation can answer the "
                     f"new floor before a measurement of it has come back and a new command has reached the robot "
                     f"({t_react:.2f} s). A learner that re-learned at once after that, at its iteration-3 level, "
                     f"would score (estimate from the uncompensated robot's error added by the step); the rest of "
                     f"the step iteration's error is the learners' re-learning:\n")
        parts.append(md_table(["scenario.learner", "iteration", "xy RMSE", "xy at best (estimate)", "at best / it3"], steps))
    nh = res["no_harm"]
    parts.append(f"\n\n**No harm** (every learner, seed, iteration and axis ≤ 1.05 × none): "
                 f"{'met' if nh['met'] else 'NOT met'}, worst ratio {nh['worst_ratio']:.3f} at {nh['where']}\n")
    return "\n".join(parts) + "\n"


def plots(res: dict, out: Path) -> list[Path]:
    plt = pyplot()
    names = [n for n in res["drift"] if n != "targets"]
    colors = {"none": "k", "pd": "tab:orange", "rls": "tab:red", "lwpr": "tab:blue", "sogp": "tab:green"}
    fig, axes = plt.subplots(len(names), 2, figsize=(10, 2.8 * len(names)), squeeze=False)
    p = res["plan"]
    for row, name in enumerate(names):
        for col, (key, label) in enumerate((("rmse_xy", "xy RMSE (m/s)"), ("rmse_w", "ω RMSE (rad/s)"))):
            ax = axes[row][col]
            for ctrl, r in res["drift"][name].items():
                its = range(1, len(r[key]) + 1)
                ax.plot(its, r[key], "o-", color=colors.get(ctrl), label=ctrl)
            ax.axvspan(p["learn"] + 0.5, p["learn"] + p["frozen"] + 0.5, color="0.9")
            ax.set_title(f"{name}: {label}", fontsize=9)
            ax.set_xlabel("iteration")
            ax.set_ylim(bottom=0)
    axes[0][0].legend(fontsize=8)
    fig.suptitle("Drift: velocity RMSE per iteration, mean over seeds (grey: learning frozen)")
    fig.tight_layout()
    path = out / "drift_rmse.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return [path]


def write(res: dict, out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    files = [write_json(out / "drift.json", res)]
    (out / "drift.md").write_text(markdown(res))
    files.append(out / "drift.md")
    return files + plots(res, out)
