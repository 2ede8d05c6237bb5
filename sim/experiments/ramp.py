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

Two creep models (sim/tracked.py), each with its own oracle: the headline isotropic creep (the
paper's tracks slide downhill whatever the orientation, so along the body as fast as across it:
half of a full turn's drift is longitudinal and can be cancelled), and sim_facts' anisotropic
proposal (a weaker, constant longitudinal creep: only ~28 % of the drift can be cancelled).
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from ffcomp.sim.experiments.common import Options, drive, md_table, no_harm, pyplot, reduction, seed_for, subsample, write_json
from ffcomp.sim.loop import IterationLog
from ffcomp.sim.metrics import true_interval_velocity, tracked_metrics
from ffcomp.sim.progress import Progress
from ffcomp.sim.setups import describe_controllers, tracked_run
from ffcomp.sim.tracked import FLAT, Ramp, TrackedParams
from ffcomp.sim.trajectories import turn_in_place

# headline: isotropic creep (the paper, §4.2: the tracks slide downhill whatever the orientation)
RAMP = Ramp(slope_deg=18.0)
# sim_facts.md table B's proposal: the longitudinal creep a constant κ_l = 0.005 s, only the lateral one
# growing with the yaw rate; run beside the headline so both models are on the page
SIM_FACTS_RAMP = replace(RAMP, kappa_long=0.005)
MODELS = {"isotropic": RAMP, "anisotropic": SIM_FACTS_RAMP}
CASES = (("none", False), ("lwpr", False), ("lwpr", True), ("sogp", False), ("sogp", True))
# the perfect velocity compensator, as a plant: no ICR error, so the yaw rate is as commanded
ORACLE_PLANT = TrackedParams(icr_factor=1.0)
FULL_YAW_RATE = TrackedParams().omega_max  # the turn's commanded rate, where the creep is at c0 + c1


def oracle_ramp(ramp: Ramp) -> Ramp:
    """The oracle's ramp: the longitudinal creep and the gravity yaw moment gone, the lateral creep kept
    unchanged (κ, c0, c1 set the lateral rate in both models; κ_l = 0 switches the longitudinal one off)."""
    return replace(ramp, kappa_long=0.0, yaw_gain=0.0)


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


def lateral_share(ramp: Ramp, omega: float = FULL_YAW_RATE, omega_max: float = FULL_YAW_RATE) -> float:
    """The model's lateral share of the downhill creep while turning at omega: over a full turn each creep
    pushes downhill at half its peak rate (sin²β and cos²β both average to ½), so the share is
    lateral / (lateral + longitudinal) rate; exactly ½ for isotropic creep."""
    lon, lat = ramp.creep_rates(omega, omega_max)
    return lat / (lat + lon) if lat + lon > 0 else float("nan")


def label(ctrl: str, imu: bool) -> str:
    return f"{ctrl}+imu" if imu else ctrl


def plan(opts: Options) -> dict:
    """Both creep models in every run (the page compares them); quick runs fewer cases and iterations."""
    if opts.quick:
        return {"cases": [("none", False), ("lwpr", False), ("lwpr", True)], "learn": 5, "frozen": 0, "models": list(MODELS)}
    return {"cases": list(CASES), "learn": 5, "frozen": 1, "models": list(MODELS)}


def _trace(log: IterationLog) -> dict:
    v = true_interval_velocity(log)
    return {"x": subsample(log.pose[:, 0], 4), "y": subsample(log.pose[:, 1], 4),
            "heading": subsample(log.pose[:-1, 2], 4), "v": subsample(v[:, 0], 4), "lateral": subsample(v[:, 1], 4),
            "w": subsample(v[:, 2], 4), "dv": subsample(log.delta_v, 4), "dt": log.dt * 4}


def run_model(model: str, p: dict, opts: Options, progress: Progress) -> dict:
    """Every case, then the oracle, on one creep model; the headline model also keeps its traces."""
    ramp = MODELS[model]
    tr = turn_in_place()
    learning = [True] * p["learn"] + [False] * p["frozen"]
    show_it = len(learning)
    headline = model == "isotropic"
    tag = "" if headline else f"{model}-"

    def metrics(log):
        return {**tracked_metrics(log, ramp.uphill), **drift_parts(log)}

    results, traces = {}, {}
    for ctrl, imu in p["cases"]:
        name = label(ctrl, imu)
        r = tracked_run(ctrl, tr, ramp, imu, seed_for(opts.seed, "ramp", 0), backend=opts.backend,
                        robot_id=f"tracker-{tag}{name.replace('+', '-')}")
        results[name], kept = drive(r, learning, metrics, progress, f"{tag}{name}", keep=[1, show_it] if headline else [])
        if headline:
            traces[name] = {str(it): _trace(log) for it, log in kept.items()}
    # the oracle: no learner, a plant that behaves as if exactly compensated (see the module docstring)
    r = tracked_run("none", tr, oracle_ramp(ramp), False, seed_for(opts.seed, "ramp", 0), backend=opts.backend,
                    plant_params=ORACLE_PLANT)
    oracle_rows, _ = drive(r, [True], metrics, progress, f"{tag}oracle")
    # yaw-exact: the turn at exactly the commanded yaw rate and no other compensation (both creeps kept),
    # what following the commanded turn alone does to v's error (the creep grows with |ω|)
    r = tracked_run("none", tr, replace(ramp, yaw_gain=0.0), False, seed_for(opts.seed, "ramp", 0),
                    backend=opts.backend, plant_params=ORACLE_PLANT)
    yaw_exact_rows, _ = drive(r, [True], metrics, progress, f"{tag}yaw-exact")
    out = {"model": model, "ramp": ramp.__dict__, "results": results, "oracle": oracle_rows[0],
           "yaw_exact": yaw_exact_rows[0],
           "summary": summarise(results, p, oracle_rows[0], ramp)}
    if headline:
        out["traces"], out["show_iteration"] = traces, show_it
    return out


def run(opts: Options) -> dict:
    p = plan(opts)
    n_it = p["learn"] + p["frozen"]
    progress = Progress(len(p["models"]) * (len(p["cases"]) * n_it + 2) + 1, "ramp")
    models = {m: run_model(m, p, opts, progress) for m in p["models"]}
    # sanity reference: the same turn on flat ground, uncompensated (the tracks cannot slide sideways)
    r = tracked_run("none", turn_in_place(), FLAT, False, seed_for(opts.seed, "ramp", 1), backend=opts.backend)
    flat_rows, _ = drive(r, [True], lambda log: {**tracked_metrics(log, RAMP.uphill), **drift_parts(log)},
                         progress, "flat")
    progress.close()
    head = models["isotropic"]
    return {"experiment": "ramp", "quick": opts.quick, "seed": opts.seed, "backend": opts.backend.name,
            "plan": {**p, "cases": [label(c, i) for c, i in p["cases"]]}, "trajectory": turn_in_place().describe(),
            "controllers": describe_controllers("tracked", sorted({c for c, _ in p["cases"]})),
            **head, "flat_none": flat_rows[0],
            "no_harm": no_harm({"ramp": {c: [rows] for c, rows in head["results"].items()}}),
            "anisotropic": models.get("anisotropic")}


def summarise(results: dict, p: dict, oracle: dict, ramp: Ramp) -> dict:
    out: dict = {"none_drift_m": results["none"][-1]["drift_m"], "none_yaw_rmse": results["none"][-1]["yaw_rate_rmse"],
                 "oracle_drift_m": oracle["drift_m"], "model_lateral_share": lateral_share(ramp)}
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


MODEL_TITLES = {"isotropic": "isotropic creep (headline)",
                "anisotropic": "sim_facts' anisotropic proposal (κ_l = {kappa_long:.3f} s constant)"}


def model_title(block: dict) -> str:
    return MODEL_TITLES[block["model"]].format(**block["ramp"])


def _cell(r: dict) -> str:
    return f"{r['drift_m']:.3f} / {r['yaw_rate_rmse']:.3f} / {r['heading_err_end_deg']:+.0f}"


def _model_markdown(block: dict, p: dict, flat: dict | None) -> str:
    """The per-iteration table, the drift decomposition and the IMU comparison of one creep model."""
    n_it = p["learn"] + p["frozen"]
    header = ["case"] + [f"it{i}{'*' if i > p['learn'] else ''}" for i in range(1, n_it + 1)]
    rows = [[c] + [_cell(r) for r in rs] for c, rs in block["results"].items()]
    if flat is not None:
        rows.append(["none, flat ground", _cell(flat)] + [""] * (n_it - 1))
    o = block["oracle"]
    rows.append(["oracle (exact compensation)", _cell(o)] + [""] * (n_it - 1))
    text = md_table(header, rows) + "\n\n"
    rows = [[c, rs[-1]["drift_m"], rs[-1]["drift_longitudinal_m"], rs[-1]["drift_lateral_m"]]
            for c, rs in block["results"].items()]
    rows.append(["oracle (exact compensation)", o["drift_m"], o["drift_longitudinal_m"], o["drift_lateral_m"]])
    text += (f"Where the drift of iteration {n_it} comes from (m): displacement along the body axis (longitudinal, "
             "what the tracks can cancel) and across it (lateral creep).\n\n")
    text += md_table(["case", "drift", "longitudinal part", "lateral part"], rows) + "\n\n"
    rows = []
    for ctrl in ("lwpr", "sogp"):
        for k, v in (block["summary"].get(ctrl) or {}).items():
            if k.startswith("it"):
                rows.append([ctrl, k, v["drift_without_m"], v["drift_with_m"], f"{v['drift_reduction_pct']:.1f} %",
                             f"{v['drift_reduction_vs_none_pct']:.0f} %", v["yaw_rmse_without"], v["yaw_rmse_with"]])
    text += md_table(["learner", "iteration", "drift w/o IMU (m)", "drift with IMU (m)", "IMU cuts drift by",
                      "vs none", "yaw RMSE w/o", "yaw RMSE with"], rows) + "\n"
    for ctrl in ("lwpr", "sogp"):
        s = block["summary"].get(ctrl)
        if s:
            text += (f"\n{ctrl}: exact compensation (oracle, {block['summary']['oracle_drift_m']:.3f} m) would drift "
                     f"{s['attainable_reduction_pct']:.1f} % less than {ctrl} without IMU; {ctrl} with IMU leaves "
                     f"{s['residual_longitudinal_m']:.3f} m of longitudinal drift.\n")
    return text


def imu_cut(block: dict, ctrl: str) -> float:
    """How much less the learner drifts with roll/pitch inputs than without, in its last iteration (%)."""
    return block["summary"][ctrl][f"it{len(block['results'][ctrl])}"]["drift_reduction_pct"]


def side_by_side(res: dict) -> str:
    """Both creep models in one table: last-iteration drift per case, and the IMU's cut against the bound."""
    blocks = [b for b in (res, res.get("anisotropic")) if b]
    cases = list(res["results"])
    header = ["case"] + [f"{b['model']}: drift (m) / cut vs none" for b in blocks]
    rows = []
    for c in [*cases, "oracle"]:
        cells = []
        for b in blocks:
            d = b["oracle"]["drift_m"] if c == "oracle" else b["results"][c][-1]["drift_m"]
            cut = reduction(b["results"]["none"][-1]["drift_m"], d)
            cells.append(f"{d:.3f}" if c == "none" else f"{d:.3f} / {cut:+.0f} %")
        rows.append(["oracle (exact compensation)" if c == "oracle" else c] + cells)
    for ctrl in ("lwpr", "sogp"):
        if all(ctrl in b["summary"] for b in blocks):
            rows.append([f"{ctrl}+imu vs {ctrl} (bound)"] + [
                f"{imu_cut(b, ctrl):.1f} % ({b['summary'][ctrl]['attainable_reduction_pct']:.1f} %)" for b in blocks])
    rows.append(["lateral share of the creep"] + [f"{100 * b['summary']['model_lateral_share']:.0f} %" for b in blocks])
    return md_table(header, rows)


def markdown(res: dict) -> str:
    p = res["plan"]
    n_it = p["learn"] + p["frozen"]
    text = (f"## Ramp (Fig. 8–9): 360° turn in place on an {res['ramp']['slope_deg']:.0f}° ramp\n\n"
            f"Cells: drift at the end of the turn (m) / yaw-rate RMSE (rad/s) / heading error at the end (°). "
            f"Iterations 1–{p['learn']} learn" + (f", {p['learn'] + 1}–{n_it} frozen" if p["frozen"] else "") + ". "
            "Oracle: what exact velocity compensation would leave: the longitudinal creep cancelled and the yaw "
            "rate exactly as commanded, so only the lateral creep remains (the tracks cannot push sideways).\n\n")
    text += f"### {model_title(res)}\n\n" + _model_markdown(res, p, res["flat_none"])
    text += f"\nLateral body speed on flat ground (uncompensated): {res['flat_none']['lateral_speed_rms']:.2e} m/s RMS.\n"
    if res.get("anisotropic"):
        text += f"\n### {model_title(res['anisotropic'])}\n\n" + _model_markdown(res["anisotropic"], p, None)
        text += (f"\n### Both creep models, iteration {n_it}\n\nDrift (m) and its change against the uncompensated "
                 "robot on the same model (negative: more drift); the rows 'X+imu vs X' give the IMU's cut of the "
                 "learner's drift and, in brackets, the most any velocity compensation could cut that learner's drift "
                 "without IMU (the oracle's).\n\n" + side_by_side(res) + "\n")
    return text


def plots(res: dict, out: Path) -> list[Path]:
    plt = pyplot()
    it = str(res["show_iteration"])
    cases = list(res["traces"])
    colors = {"none": "k", "lwpr": "tab:cyan", "lwpr+imu": "tab:blue", "sogp": "tab:olive", "sogp+imu": "tab:green"}
    blocks = [b for b in (res, res.get("anisotropic")) if b]
    fig, axes = plt.subplots(1, 1 + len(blocks), figsize=(5.5 * (1 + len(blocks)), 4))
    ax = axes[0]
    for c in cases:
        d = res["traces"][c][it]
        ax.plot(d["x"], d["y"], label=c, color=colors.get(c))
        ax.plot(d["x"][-1], d["y"][-1], "o", color=colors.get(c))
    ax.plot(0, 0, "k+", ms=12)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(f"{res['model']} creep: robot centre, iteration {it} (uphill = +y)", fontsize=9)
    ax.legend(fontsize=8)
    top = 1.1 * max(max(r["drift_m"] for rows in b["results"].values() for r in rows) for b in blocks)
    short = {"isotropic": "isotropic creep (headline)", "anisotropic": "sim_facts' κ_l = {kappa_long:.3f} s"}
    for ax, b in zip(axes[1:], blocks):
        for c, rows in b["results"].items():
            ax.plot([r["iteration"] for r in rows], [r["drift_m"] for r in rows], "o-", label=c, color=colors.get(c))
        ax.axhline(b["oracle"]["drift_m"], color="tab:red", ls="--", lw=1, label="oracle (exact compensation)")
        ax.set_title(f"drift at the end of the turn (m), {short[b['model']].format(**b['ramp'])}", fontsize=9)
        ax.set_xlabel("iteration")
        ax.set_ylim(0, top)
    axes[1].legend(fontsize=7, loc="lower left", ncol=2)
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
    for ax in axes:
        ax.legend(fontsize=7)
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
