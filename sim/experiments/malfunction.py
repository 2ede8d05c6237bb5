"""Paper Fig. 6–7: a wheel fails, then is repaired with the learned model kept.

The SSL robot drives straight forward and back (heading fixed). Phase A starts from an empty model
with the right rear wheel (315°) dead and dragging (weighted least squares, weight 0.2): a forward
command turns into a curve. Phase B reconnects the wheel and keeps learning with the model from A;
a healthy robot needs no compensation, so everything the model still adds is overcompensation.
Learners: LWPR with the default settings and with the forgetting held at λ = 0.99 (the paper says it
tuned LWPR's forgetting factor for this run), SOGP as in the paper (no forgetting), and SOGP with
its optional forgetting (not in the paper).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ffcomp.sim.experiments.common import Options, drive, md_table, no_harm, pyplot, seed_for, subsample, write_json
from ffcomp.sim.metrics import omni_metrics
from ffcomp.sim.omni import RIGHT_REAR_WHEEL, OmniDisturbance
from ffcomp.sim.progress import Progress
from ffcomp.sim.setups import describe_controllers, ssl_run
from ffcomp.sim.trajectories import back_and_forth

HEALTHY = OmniDisturbance()
FAILED = OmniDisturbance(blocked_wheel=RIGHT_REAR_WHEEL, blocked_weight=0.2)
CONTROLLERS = ("none", "lwpr", "lwpr_fast", "sogp", "sogp_forget")


def plan(opts: Options) -> dict:
    if opts.quick:
        return {"failed": 3, "repaired": 2, "controllers": ["none", "lwpr", "sogp"]}
    return {"failed": 6, "repaired": 5, "controllers": list(CONTROLLERS)}


def run(opts: Options) -> dict:
    p = plan(opts)
    tr = back_and_forth()
    n_it = p["failed"] + p["repaired"]
    progress = Progress(len(p["controllers"]) * n_it, "malfunction")
    results, paths = {}, {}
    keep = [1, p["failed"], p["failed"] + 1, p["failed"] + 2]

    def switch(i: int, r) -> None:
        r.plant.set_disturbance(FAILED if i < p["failed"] else HEALTHY)

    for ctrl in p["controllers"]:
        r = ssl_run(ctrl, tr, FAILED, seed_for(opts.seed, "malfunction", 0), backend=opts.backend,
                    robot_id=f"ssl-malfunction-{ctrl}")
        rows, kept = drive(r, [True] * n_it, omni_metrics, progress, ctrl, keep=keep, before=switch)
        for row in rows:
            row["phase"] = "failed" if row["iteration"] <= p["failed"] else "repaired"
        results[ctrl] = rows
        paths[ctrl] = {it: {"x": subsample(log.pose[log.n_cmd:, 0], 5), "y": subsample(log.pose[log.n_cmd:, 1], 5)}
                       for it, log in kept.items()}
    progress.close()
    return {"experiment": "malfunction", "quick": opts.quick, "seed": opts.seed, "backend": opts.backend.name,
            "plan": p, "trajectory": tr.describe(), "failed_wheel": RIGHT_REAR_WHEEL, "blocked_weight": FAILED.blocked_weight,
            "controllers": describe_controllers("ssl", p["controllers"]),
            "results": results, "paths": {c: {str(k): v for k, v in d.items()} for c, d in paths.items()},
            "summary": summarise(results, p),
            # exempt: the first iteration after each abrupt change, the failure (the run starts
            # failed) and the repair (a model of the failed robot meets a healthy one)
            "no_harm": no_harm({"malfunction": {c: [rows] for c, rows in results.items()}},
                               exempt=lambda case, ctrl, it: it in (1, p["failed"] + 1))}


def _err(row: dict) -> float:
    """One number per iteration: translational RMSE plus the rotational one scaled by R (m/s)."""
    return float(np.hypot(row["vel_rmse_xy"], 0.076 * row["vel_rmse"][2]))


def summarise(results: dict, p: dict) -> dict:
    out = {}
    nf = p["failed"]
    base = results.get("none")
    for ctrl, rows in results.items():
        if ctrl == "none":
            continue
        failed, repaired = rows[:nf], rows[nf:]
        e0 = _err(base[0]) if base else _err(failed[0])
        # iterations until the error is within 2x of its final failed-phase level
        settle = next((r["iteration"] for r in failed if _err(r) <= 2 * _err(failed[-1])), None)
        dv_fail = float(np.abs(failed[-1]["dv_mean_abs"]).sum()) or float("nan")
        out[ctrl] = {
            "failed_err_by_iteration": [_err(r) for r in failed],
            "failed_reduction_pct": [100 * (1 - _err(r) / e0) for r in failed],
            "iterations_to_settle": settle,
            "repaired_err_by_iteration": [_err(r) for r in repaired],
            "repaired_dv_share": [float(np.abs(r["dv_mean_abs"]).sum()) / dv_fail for r in repaired],
        }
    return out


def markdown(res: dict) -> str:
    p = res["plan"]
    text = (f"## Malfunction (Fig. 6–7): wheel {res['failed_wheel'] + 1} (315°) dead for iterations 1–{p['failed']}, "
            f"repaired for {p['failed'] + 1}–{p['failed'] + p['repaired']}\n\n"
            "Error per iteration = √(RMSE_xy² + (R·RMSE_ω)²) in m/s (R = 0.076 m); |Δv| share = mean |Δv| relative "
            "to the last failed iteration (a repaired robot needs none).\n\n")
    n_it = p["failed"] + p["repaired"]
    header = ["controller"] + [f"it{i}{'ʳ' if i > p['failed'] else ''}" for i in range(1, n_it + 1)]
    rows = [[c] + [_err(r) for r in rs] for c, rs in res["results"].items()]
    text += md_table(header, rows) + "\n\n(ʳ = repaired)\n\n"
    rows = []
    for c, s in res["summary"].items():
        rows.append([c, s["iterations_to_settle"], " ".join(f"{v:.0f}" for v in s["failed_reduction_pct"]),
                     " ".join(f"{v:.2f}" for v in s["repaired_dv_share"])])
    text += md_table(["learner", "failed: iterations to within 2× of final", "failed: reduction vs none per it (%)",
                      "repaired: mean-abs-Δv share per it"], rows) + "\n"
    return text


def plots(res: dict, out: Path) -> list[Path]:
    plt = pyplot()
    p = res["plan"]
    colors = {"none": "k", "lwpr": "tab:blue", "lwpr_fast": "tab:purple", "sogp": "tab:green", "sogp_forget": "tab:olive"}
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.5))
    for c, rows in res["results"].items():
        its = [r["iteration"] for r in rows]
        axes[0].plot(its, [_err(r) for r in rows], "o-", label=c, color=colors.get(c))
        axes[1].plot(its, [float(np.sum(r["dv_mean_abs"][:2])) for r in rows], "o-", label=c, color=colors.get(c))
    for ax, title in ((axes[0], "velocity error per iteration (m/s)"), (axes[1], "mean |Δv_x| + |Δv_y| (m/s)")):
        ax.axvline(p["failed"] + 0.5, color="0.5", ls="--")
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("iteration (dashed: wheel repaired)")
        ax.set_ylim(bottom=0)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    files = [out / "malfunction_error.png"]
    fig.savefig(files[0], dpi=90)
    plt.close(fig)

    ctrls = list(res["paths"])
    its = sorted({int(k) for d in res["paths"].values() for k in d})
    fig, axes = plt.subplots(1, len(its), figsize=(3 * len(its), 3.6), squeeze=False)
    for ax, it in zip(axes[0], its):
        ax.plot([0, 0], [0, 2], color="tab:green", lw=2, label="reference")
        for c in ctrls:
            d = res["paths"][c].get(str(it))
            if d:
                ax.plot(d["x"], d["y"], lw=1, label=c, color=colors.get(c))
        ax.set_title(f"iteration {it} ({'failed' if it <= p['failed'] else 'repaired'})", fontsize=9)
        ax.set_aspect("equal", adjustable="datalim")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    files.append(out / "malfunction_paths.png")
    fig.savefig(files[-1], dpi=90)
    plt.close(fig)
    return files


def write(res: dict, out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    files = [write_json(out / "malfunction.json", res)]
    (out / "malfunction.md").write_text(markdown(res))
    files.append(out / "malfunction.md")
    return files + plots(res, out)
