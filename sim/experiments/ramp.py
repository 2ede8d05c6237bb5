"""Paper Fig. 8–9: the tracked robot turns 360° in place on an 18° ramp, with and without roll/pitch.

Each iteration starts at the same spot (heading across the slope) and commands ω = 0.3 rad/s for one
full turn. Scored by the drift (displacement at the end, and its downhill part), the yaw-rate error
and the heading error at the end. The compensator sees (v, ω, a_v, a_ω) and, with IMU inputs,
also (roll, pitch); without them it cannot tell where on the turn the robot is.

The drift is split exactly into the part travelled along the body x axis (longitudinal: the only
part a tracked robot can act on) and across it (lateral creep, out of reach of the nonholonomic
tracks). The oracle row is what exact velocity compensation would leave: the same turn with the
longitudinal creep cancelled and the yaw rate exactly as commanded (a plant without longitudinal
creep, gravity yaw moment or ICR error), so only the lateral creep remains. It is the bound for a
compensator that follows the commanded turn; one that turns slower creeps less sideways (the
lateral creep grows with |ω|) but fails the yaw rate.
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from sim.experiments.common import Options, drive, md_table, pyplot, reduction, seed_for, subsample, write_json
from sim.loop import IterationLog
from sim.metrics import true_interval_velocity, tracked_metrics
from sim.progress import Progress
from sim.setups import LEARNER_PARAMS, tracked_run
from sim.tracked import FLAT, Ramp, TrackedParams
from sim.trajectories import turn_in_place

RAMP = Ramp(slope_deg=18.0)
CASES = (("none", False), ("lwpr", False), ("lwpr", True), ("sogp", False), ("sogp", True))
# the perfect velocity compensator, as a plant: longitudinal creep and yaw errors gone, lateral creep kept
ORACLE_RAMP = replace(RAMP, kappa_long=0.0, yaw_gain=0.0)
ORACLE_PLANT = TrackedParams(icr_factor=1.0)


def drift_parts(log: IterationLog) -> dict:
    """World displacement split into its along-body-x and across-body parts. They sum to it exactly; the
    split itself uses each tick's mid heading, so ~0.1 % of one part can show up in the other."""
    v = true_interval_velocity(log)
    mid = log.pose[:-1, 2] + 0.5 * np.diff(log.pose[:, 2])
    c, s = np.cos(mid), np.sin(mid)
    lon = np.array([c @ v[:, 0], s @ v[:, 0]]) * log.dt
    lat = np.array([-s @ v[:, 1], c @ v[:, 1]]) * log.dt
    up = np.array([np.cos(RAMP.uphill), np.sin(RAMP.uphill)])
    return {"drift_longitudinal_m": float(np.linalg.norm(lon)), "drift_lateral_m": float(np.linalg.norm(lat)),
            "drift_longitudinal_downhill_m": float(-lon @ up), "drift_lateral_downhill_m": float(-lat @ up)}


def lateral_share(ramp: Ramp) -> float:
    """The model's lateral share of the downhill creep rate at full yaw rate, κ(c0 + c1) / (κ(c0 + c1) + κ_l):
    averaged over a full turn both creeps push downhill at half their peak rate."""
    lat = ramp.kappa * (ramp.c0 + ramp.c1)
    return lat / (lat + ramp.kappa_long)


def label(ctrl: str, imu: bool) -> str:
    return f"{ctrl}+imu" if imu else ctrl


def plan(opts: Options) -> dict:
    if opts.quick:
        return {"cases": [("none", False), ("lwpr", False), ("lwpr", True)], "learn": 3, "frozen": 0}
    return {"cases": list(CASES), "learn": 5, "frozen": 1}


def run(opts: Options) -> dict:
    p = plan(opts)
    tr = turn_in_place()
    learning = [True] * p["learn"] + [False] * p["frozen"]
    progress = Progress((len(p["cases"]) + (0 if opts.quick else 2)) * len(learning) + 2, "ramp")
    results, traces = {}, {}
    show_it = len(learning)

    def metrics(log):
        return {**tracked_metrics(log, RAMP.uphill), **drift_parts(log)}

    for ctrl, imu in p["cases"]:
        name = label(ctrl, imu)
        r = tracked_run(ctrl, tr, RAMP, imu, seed_for(opts.seed, "ramp", 0), backend=opts.backend,
                        robot_id=f"tracker-{name.replace('+', '-')}")
        rows, kept = drive(r, learning, metrics, progress, name, keep=[1, show_it])
        results[name] = rows
        traces[name] = {}
        for it, log in kept.items():
            v = true_interval_velocity(log)
            traces[name][str(it)] = {
                "x": subsample(log.pose[:, 0], 4), "y": subsample(log.pose[:, 1], 4),
                "heading": subsample(log.pose[:-1, 2], 4), "v": subsample(v[:, 0], 4), "lateral": subsample(v[:, 1], 4),
                "w": subsample(v[:, 2], 4), "dv": subsample(log.delta_v, 4), "dt": log.dt * 4,
            }
    # sensitivity (full runs only): the same learner when the longitudinal creep is as strong as the
    # lateral creep at full yaw rate (κ_l = κ·(c0 + c1)); the headline runs keep sim_facts' proposal
    sensitivity: dict = {}
    if not opts.quick:
        iso = replace(RAMP, kappa_long=RAMP.kappa * (RAMP.c0 + RAMP.c1))
        for imu in (False, True):
            name = label("lwpr", imu)
            r = tracked_run("lwpr", tr, iso, imu, seed_for(opts.seed, "ramp", 0), backend=opts.backend,
                            robot_id=f"tracker-iso-{name.replace('+', '-')}")
            sensitivity[name], _ = drive(r, learning, metrics, progress, f"{name} equal creep")
        sensitivity["kappa_long"] = iso.kappa_long
    # the oracle: no learner, a plant that behaves as if exactly compensated (see the module docstring)
    r = tracked_run("none", tr, ORACLE_RAMP, False, seed_for(opts.seed, "ramp", 0), backend=opts.backend,
                    plant_params=ORACLE_PLANT)
    oracle_rows, _ = drive(r, [True], metrics, progress, "oracle")
    # sanity reference: the same turn on flat ground, uncompensated (the tracks cannot slide sideways)
    r = tracked_run("none", tr, FLAT, False, seed_for(opts.seed, "ramp", 1), backend=opts.backend)
    flat_rows, _ = drive(r, [True], metrics, progress, "flat")
    progress.close()
    return {"experiment": "ramp", "quick": opts.quick, "seed": opts.seed, "backend": opts.backend.name,
            "plan": {**p, "cases": [label(c, i) for c, i in p["cases"]]}, "ramp": RAMP.__dict__, "trajectory": tr.describe(),
            "learner_params": {c: LEARNER_PARAMS["tracked"][c] for c, _ in p["cases"] if c in LEARNER_PARAMS["tracked"]},
            "results": results, "flat_none": flat_rows[0], "oracle": oracle_rows[0], "sensitivity": sensitivity,
            "traces": traces, "show_iteration": show_it, "summary": summarise(results, p, oracle_rows[0])}


def summarise(results: dict, p: dict, oracle: dict) -> dict:
    out: dict = {"none_drift_m": results["none"][-1]["drift_m"], "none_yaw_rmse": results["none"][-1]["yaw_rate_rmse"],
                 "oracle_drift_m": oracle["drift_m"], "model_lateral_share": lateral_share(RAMP)}
    last_learn = p["learn"]
    for ctrl in ("lwpr", "sogp"):
        if ctrl not in results or f"{ctrl}+imu" not in results:
            continue
        a, b = results[ctrl], results[f"{ctrl}+imu"]
        cmp = {}
        for it in range(min(3, last_learn), len(a) + 1):
            cmp[f"it{it}"] = {"drift_without_m": a[it - 1]["drift_m"], "drift_with_m": b[it - 1]["drift_m"],
                              "drift_reduction_pct": reduction(a[it - 1]["drift_m"], b[it - 1]["drift_m"]),
                              "drift_reduction_vs_none_pct": reduction(results["none"][it - 1]["drift_m"], b[it - 1]["drift_m"]),
                              "yaw_rmse_without": a[it - 1]["yaw_rate_rmse"], "yaw_rmse_with": b[it - 1]["yaw_rate_rmse"]}
        last = cmp[f"it{len(a)}"]
        cmp["target_met"] = last["drift_reduction_pct"] >= 30
        # how much of the drift without IMU any velocity compensation could remove, and where the rest is
        cmp["attainable_reduction_pct"] = reduction(a[-1]["drift_m"], oracle["drift_m"])
        cmp["residual_longitudinal_m"] = b[-1]["drift_longitudinal_m"]
        cmp["residual_lateral_m"] = b[-1]["drift_lateral_m"]
        out[ctrl] = cmp
    return out


def markdown(res: dict) -> str:
    p = res["plan"]
    n_it = p["learn"] + p["frozen"]
    text = (f"## Ramp (Fig. 8–9): 360° turn in place on an {res['ramp']['slope_deg']:.0f}° ramp\n\n"
            f"Cells: drift at the end of the turn (m) / yaw-rate RMSE (rad/s) / heading error at the end (°). "
            f"Iterations 1–{p['learn']} learn" + (f", {p['learn'] + 1}–{n_it} frozen" if p["frozen"] else "") + ".\n\n")
    header = ["case"] + [f"it{i}{'*' if i > p['learn'] else ''}" for i in range(1, n_it + 1)]
    rows = [[c] + [f"{r['drift_m']:.3f} / {r['yaw_rate_rmse']:.3f} / {r['heading_err_end_deg']:+.0f}" for r in rs]
            for c, rs in res["results"].items()]
    f, o = res["flat_none"], res["oracle"]
    rows.append(["none, flat ground", f"{f['drift_m']:.3f} / {f['yaw_rate_rmse']:.3f} / {f['heading_err_end_deg']:+.0f}"]
                + [""] * (n_it - 1))
    rows.append(["oracle (exact compensation)", f"{o['drift_m']:.3f} / {o['yaw_rate_rmse']:.3f} / {o['heading_err_end_deg']:+.0f}"]
                + [""] * (n_it - 1))
    text += md_table(header, rows) + "\n\n"
    text += ("Oracle: what exact velocity compensation would leave: the longitudinal creep cancelled and the yaw "
             "rate exactly as commanded, so only the lateral creep remains (the tracks cannot push sideways).\n\n")
    rows = [[c, rs[-1]["drift_m"], rs[-1]["drift_longitudinal_m"], rs[-1]["drift_lateral_m"]] for c, rs in res["results"].items()]
    rows.append(["oracle (exact compensation)", o["drift_m"], o["drift_longitudinal_m"], o["drift_lateral_m"]])
    text += (f"Where the drift of iteration {n_it} comes from (m): displacement along the body axis (longitudinal, "
             "what the tracks can cancel) and across it (lateral creep).\n\n")
    text += md_table(["case", "drift", "longitudinal part", "lateral part"], rows) + "\n\n"
    rows = []
    for ctrl in ("lwpr", "sogp"):
        s = res["summary"].get(ctrl)
        if not s:
            continue
        for k, v in s.items():
            if not k.startswith("it"):
                continue
            rows.append([ctrl, k, v["drift_without_m"], v["drift_with_m"], f"{v['drift_reduction_pct']:.1f} %",
                         f"{v['drift_reduction_vs_none_pct']:.0f} %", v["yaw_rmse_without"], v["yaw_rmse_with"]])
    text += md_table(["learner", "iteration", "drift w/o IMU (m)", "drift with IMU (m)", "IMU cuts drift by",
                      "vs none", "yaw RMSE w/o", "yaw RMSE with"], rows) + "\n"
    for ctrl in ("lwpr", "sogp"):
        s = res["summary"].get(ctrl)
        if s:
            text += (f"\n{ctrl}: exact compensation (oracle, {res['summary']['oracle_drift_m']:.3f} m) would drift "
                     f"{s['attainable_reduction_pct']:.1f} % less than {ctrl} without IMU; {ctrl} with IMU leaves "
                     f"{s['residual_longitudinal_m']:.3f} m of longitudinal drift.\n")
    text += f"\nLateral body speed on flat ground (uncompensated): {f['lateral_speed_rms']:.2e} m/s RMS.\n"
    return text


def plots(res: dict, out: Path) -> list[Path]:
    plt = pyplot()
    it = str(res["show_iteration"])
    cases = list(res["traces"])
    colors = {"none": "k", "lwpr": "tab:cyan", "lwpr+imu": "tab:blue", "sogp": "tab:olive", "sogp+imu": "tab:green"}
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    ax = axes[0]
    for c in cases:
        d = res["traces"][c][it]
        ax.plot(d["x"], d["y"], label=c, color=colors.get(c))
        ax.plot(d["x"][-1], d["y"][-1], "o", color=colors.get(c))
    ax.plot(0, 0, "k+", ms=12)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(f"robot centre during the turn, iteration {it} (uphill = +y)", fontsize=9)
    ax.legend(fontsize=8)
    ax = axes[1]
    for c, rows in res["results"].items():
        ax.plot([r["iteration"] for r in rows], [r["drift_m"] for r in rows], "o-", label=c, color=colors.get(c))
    if "oracle" in res:
        ax.axhline(res["oracle"]["drift_m"], color="tab:red", ls="--", lw=1, label="oracle (exact compensation)")
        ax.legend(fontsize=8)
    ax.set_title("drift at the end of the turn (m)", fontsize=9)
    ax.set_xlabel("iteration")
    ax.set_ylim(bottom=0)
    fig.tight_layout()
    files = [out / "ramp_drift.png"]
    fig.savefig(files[0], dpi=90)
    plt.close(fig)

    focus = "lwpr+imu" if "lwpr+imu" in res["traces"] else cases[-1]
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6), sharey=False)
    for ax, c in zip(axes, ("none", focus)):
        d = res["traces"][c][it]
        t = np.arange(len(d["v"])) * d["dt"]
        ax.plot(t, d["v"], label="v forward (m/s)")
        ax.plot(t, d["lateral"], label="v lateral (m/s)")
        ax.plot(t, d["w"], label="ω (rad/s)")
        dv = np.asarray(d["dv"])
        if dv.size and np.abs(dv).max() > 0:
            ax.plot(t, dv[: len(t), 0], "m--", lw=1, label="Δv (m/s)")
            ax.plot(t, dv[: len(t), 1], "m:", lw=1, label="Δω (rad/s)")
        ax.set_title(f"{c}, iteration {it}", fontsize=9)
        ax.set_xlabel("t (s)")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    files.append(out / "ramp_velocity.png")
    fig.savefig(files[-1], dpi=90)
    plt.close(fig)
    return files


def write(res: dict, out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    files = [write_json(out / "ramp.json", res)]
    (out / "ramp.md").write_text(markdown(res))
    files.append(out / "ramp.md")
    return files + plots(res, out)
