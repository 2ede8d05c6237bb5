"""Paper Fig. 3–5: the SSL robot with a constant wheel disturbance and 100 ms delay.

Per trajectory (circle, curved rectangle, star) and controller (LWPR, SOGP, RLS, PD, none):
5 learning iterations, then 2 with learning frozen. Scored per iteration by the velocity RMSE per
axis (true motion vs the command that caused it), the pose error, and, for iteration 5, the path.
All controllers on one trajectory share one noise stream (common random numbers).
"""
from __future__ import annotations

from pathlib import Path


from ffcomp.sim.experiments.common import Options, drive, md_table, no_harm, pyplot, reduction, seed_for, subsample, write_json
from ffcomp.sim.metrics import omni_metrics
from ffcomp.sim.omni import TRACKING_DISTURBANCE
from ffcomp.sim.progress import Progress
from ffcomp.sim.baselines import PDGains
from ffcomp.sim.setups import describe_controllers, ssl_run
from ffcomp.sim.trajectories import ssl_set

CONTROLLERS = ("none", "pd", "rls", "lwpr", "sogp")
TRAJ_ORDER = ("circle", "rectangle", "star")
#: PD gains tried (one iteration each: PD does not learn) so that PD is judged at its best, not at
#: one arbitrary setting; the 7-iteration runs use the default PDGains()
PD_GRID = [PDGains(kp, kd) for kp in (1.0, 2.0, 3.0, 5.0, 8.0) for kd in (0.0, 0.3, 0.6)]


def plan(opts: Options) -> dict:
    if opts.quick:
        return {"trajectories": ["circle"], "controllers": list(CONTROLLERS), "learn": 3, "frozen": 1}
    return {"trajectories": list(TRAJ_ORDER), "controllers": list(CONTROLLERS) + ["rls_otl"], "learn": 5, "frozen": 2}


def run(opts: Options, controllers: list[str] | None = None, frozen: int | None = None) -> dict:
    p = plan(opts)
    if controllers is not None:
        p["controllers"] = controllers
    if frozen is not None:
        p["frozen"] = frozen
    trajs = ssl_set()
    learning = [True] * p["learn"] + [False] * p["frozen"]
    path_it = min(5, p["learn"])
    do_sweep = not opts.quick and "pd" in p["controllers"]
    # the paper turned every feedback loop off; the brief keeps the AI's heading controller on. The
    # variant without it (full runs only) shows what that choice changes for RLS and LWPR.
    no_heading = [c for c in ("none", "rls", "lwpr") if c in p["controllers"]] if do_sweep else []
    progress = Progress(len(p["trajectories"]) * ((len(p["controllers"]) + len(no_heading)) * len(learning)
                                                  + do_sweep * len(PD_GRID)), "tracking")
    results: dict = {}
    paths: dict = {}
    for ti, name in enumerate(p["trajectories"]):
        tr = trajs[name]
        results[name], paths[name] = {}, {}
        for ctrl in p["controllers"]:
            r = ssl_run(ctrl, tr, TRACKING_DISTURBANCE, seed_for(opts.seed, "tracking", ti), backend=opts.backend,
                        robot_id=f"ssl-{name}-{ctrl}")
            rows, kept = drive(r, learning, omni_metrics, progress, f"{name} {ctrl}", keep=[path_it])
            results[name][ctrl] = rows
            log = kept[path_it]
            k = log.n_cmd
            paths[name][ctrl] = {"x": subsample(log.pose[k:, 0], 5), "y": subsample(log.pose[k:, 1], 5),
                                 "dv": subsample(log.delta_v[:, :], 5)}
        paths[name]["reference"] = {"x": subsample(tr.pos[:, 0], 5), "y": subsample(tr.pos[:, 1], 5)}
    sweep = pd_sweep(opts, p["trajectories"], progress) if do_sweep else {}
    heading_off: dict = {}
    for ti, name in enumerate(p["trajectories"] if no_heading else []):
        heading_off[name] = {}
        for ctrl in no_heading:
            r = ssl_run(ctrl, trajs[name], TRACKING_DISTURBANCE, seed_for(opts.seed, "tracking", ti), backend=opts.backend,
                        robot_id=f"ssl-{name}-{ctrl}-nohead", heading_gain=0.0)
            heading_off[name][ctrl], _ = drive(r, learning, omni_metrics, progress, f"{name} {ctrl} no heading loop")
    progress.close()
    return {
        "experiment": "tracking",
        "pd_sweep": sweep,
        "heading_off": heading_off,
        "quick": opts.quick,
        "seed": opts.seed,
        "backend": opts.backend.name,
        "plan": p,
        "path_iteration": path_it,
        "trajectories": {n: trajs[n].describe() for n in p["trajectories"]},
        "disturbance": TRACKING_DISTURBANCE.__dict__,
        "controllers": describe_controllers("ssl", p["controllers"]),
        "results": results,
        "paths": paths,
        "targets": targets(results, p),
        "no_harm": no_harm({n: {c: [rows] for c, rows in by.items()} for n, by in results.items()}),
    }


def pd_sweep(opts: Options, names: list[str], progress: Progress) -> dict:
    """Per trajectory: one iteration per PD gain pair; the best by translational RMSE."""
    trajs = ssl_set()
    out = {}
    for ti, name in enumerate(names):
        rows = []
        for g in PD_GRID:
            r = ssl_run("pd", trajs[name], TRACKING_DISTURBANCE, seed_for(opts.seed, "tracking", ti), pd_gains=g)
            (row,), _ = drive(r, [False], omni_metrics, None)
            rows.append({"kp": g.kp, "kd": g.kd, "vel_rmse": row["vel_rmse"], "vel_rmse_xy": row["vel_rmse_xy"],
                         "pos_err_rms": row["pos_err_rms"]})
            progress.step(f"{name} pd kp={g.kp} kd={g.kd}")
        best = min(rows, key=lambda r: r["vel_rmse_xy"])
        out[name] = {"grid": rows, "best": best}
    return out


def targets(results: dict, p: dict) -> dict:
    """LWPR: ≥ 50 % lower velocity RMSE than uncompensated by iteration 3, and still when frozen."""
    out = {}
    it3 = min(3, p["learn"])
    for name, by_ctrl in results.items():
        if "lwpr" not in by_ctrl or "none" not in by_ctrl:
            continue
        base = by_ctrl["none"]
        row = {}
        for it in [it3] + list(range(p["learn"] + 1, p["learn"] + p["frozen"] + 1)):
            lw, b = by_ctrl["lwpr"][it - 1], base[it - 1]
            row[f"it{it}"] = {"xy_reduction_pct": reduction(b["vel_rmse_xy"], lw["vel_rmse_xy"]),
                              "w_reduction_pct": reduction(b["vel_rmse"][2], lw["vel_rmse"][2])}
        row["met"] = all(v["xy_reduction_pct"] >= 50 and v["w_reduction_pct"] >= 50 for v in row.values())
        out[name] = row
    return out


def markdown(res: dict) -> str:
    p = res["plan"]
    n_it = p["learn"] + p["frozen"]
    parts = [f"## Tracking (Fig. 3–5): velocity RMSE per iteration\n\n"
             f"Iterations 1–{p['learn']} learn, {p['learn'] + 1}–{n_it} frozen. Cells: translational RMSE "
             f"√(RMSE_vx² + RMSE_vy²) in m/s / rotational RMSE in rad/s (true motion vs the command that caused it).\n"]
    for name, by_ctrl in res["results"].items():
        d = res["trajectories"][name]
        parts.append(f"\n### {name} ({d['duration_s']} s, {d['extent_m'][0]}×{d['extent_m'][1]} m, v ≤ {d['v_max']} m/s)\n")
        header = ["controller"] + [f"it{i}{'*' if i > p['learn'] else ''}" for i in range(1, n_it + 1)] + [f"pose RMS it{res['path_iteration']} (m)"]
        rows = []
        for ctrl, its in by_ctrl.items():
            cells = [f"{r['vel_rmse_xy']:.3f} / {r['vel_rmse'][2]:.3f}" for r in its]
            rows.append([ctrl] + cells + [its[min(5, p["learn"]) - 1]["pos_err_rms"]])
        parts.append(md_table(header, rows))
    parts.append("\n\n(* = learning frozen)\n\n**Target** (LWPR ≥ 50 % below uncompensated, translational and rotational):\n")
    rows = []
    for name, t in res["targets"].items():
        cells = [f"{k}: {v['xy_reduction_pct']:.0f} % / {v['w_reduction_pct']:.0f} %" for k, v in t.items() if k != "met"]
        rows.append([name, "; ".join(cells), "met" if t["met"] else "NOT met"])
    parts.append(md_table(["trajectory", "reduction xy / ω", "target"], rows))
    return "\n".join(parts) + "\n"


def plots(res: dict, out: Path) -> list[Path]:
    plt = pyplot()
    files = []
    p = res["plan"]
    names = list(res["results"])
    colors = {"none": "k", "pd": "tab:orange", "rls": "tab:red", "rls_otl": "tab:pink", "lwpr": "tab:blue", "sogp": "tab:green"}
    fig, axes = plt.subplots(len(names), 3, figsize=(12, 3.0 * len(names)), squeeze=False)
    for row, name in enumerate(names):
        for col, (label, get) in enumerate([("vx RMSE (m/s)", lambda r: r["vel_rmse"][0]),
                                            ("vy RMSE (m/s)", lambda r: r["vel_rmse"][1]),
                                            ("ω RMSE (rad/s)", lambda r: r["vel_rmse"][2])]):
            ax = axes[row][col]
            for ctrl, its in res["results"][name].items():
                ax.plot([r["iteration"] for r in its], [get(r) for r in its], "o-", label=ctrl, color=colors.get(ctrl))
            ax.axvspan(p["learn"] + 0.5, p["learn"] + p["frozen"] + 0.5, color="0.9")
            ax.set_title(f"{name}: {label}", fontsize=9)
            ax.set_xlabel("iteration")
            ax.set_ylim(bottom=0)
    axes[0][0].legend(fontsize=8)
    fig.suptitle("Velocity RMSE per iteration (grey: learning frozen)")
    fig.tight_layout()
    files.append(out / "tracking_rmse.png")
    fig.savefig(files[-1], dpi=90)
    plt.close(fig)

    ctrls = [c for c in p["controllers"]]
    fig, axes = plt.subplots(len(names), len(ctrls), figsize=(2.6 * len(ctrls), 2.6 * len(names)), squeeze=False)
    for row, name in enumerate(names):
        ref = res["paths"][name]["reference"]
        for col, ctrl in enumerate(ctrls):
            ax = axes[row][col]
            path = res["paths"][name][ctrl]
            ax.plot(ref["x"], ref["y"], color="tab:green", lw=1.5, label="reference")
            ax.plot(path["x"], path["y"], color="tab:blue", lw=1, label="executed")
            ax.set_aspect("equal")
            ax.set_title(f"{name} – {ctrl}", fontsize=9)
            ax.tick_params(labelsize=7)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"Iteration {res['path_iteration']}: executed path (blue) vs reference (green)")
    fig.tight_layout()
    files.append(out / "tracking_paths.png")
    fig.savefig(files[-1], dpi=90)
    plt.close(fig)

    fig, axes = plt.subplots(1, len(names), figsize=(4 * len(names), 3), squeeze=False)
    for col, name in enumerate(names):
        ax = axes[0][col]
        for ctrl, its in res["results"][name].items():
            ax.plot([r["iteration"] for r in its], [r["pos_err_rms"] for r in its], "o-", label=ctrl, color=colors.get(ctrl))
        ax.set_title(f"{name}: pose error RMS (m)", fontsize=9)
        ax.set_ylim(bottom=0)
        ax.set_xlabel("iteration")
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    files.append(out / "tracking_pose.png")
    fig.savefig(files[-1], dpi=90)
    plt.close(fig)
    return files


def write(res: dict, out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    files = [write_json(out / "tracking.json", res)]
    (out / "tracking.md").write_text(markdown(res))
    files.append(out / "tracking.md")
    files += plots(res, out)
    return files
