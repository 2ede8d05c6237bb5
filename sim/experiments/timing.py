"""Paper Table 1: mean predict and update time per learner and trajectory, iterations 1, 2 and 5.

Times are measured inside the control loop around ``Compensator.predict`` (only calls that reach
the learner, i.e. after min_samples) and ``Compensator.learn`` (the whole label + update), so they
include the compensator's normalisation and checks. The machine is shared; see the JSON for counts.
"""
from __future__ import annotations

from pathlib import Path

from ffcomp.sim.experiments import tracking
from ffcomp.sim.experiments.common import Options, md_table, pyplot, write_json

LEARNERS = ("lwpr", "sogp", "rls")
ITERATIONS = (1, 2, 5)

#: the paper's Table 1 (ms): trajectory → iteration → learner → (predict, update)
PAPER_TABLE1 = {
    "rectangle": {1: {"lwpr": (0.0310, 0.0278), "sogp": (0.1700, 1.1209), "rls": (0.0490, 0.2183)},
                  2: {"lwpr": (0.0488, 0.0423), "sogp": (0.2741, 1.7781), "rls": (0.0485, 0.2111)},
                  5: {"lwpr": (0.0479, 0.0432), "sogp": (0.2704, 1.6948), "rls": (0.0479, 0.2184)}},
    "circle": {1: {"lwpr": (0.0271, 0.0237), "sogp": (0.1477, 0.9327), "rls": (0.0524, 0.2132)},
               2: {"lwpr": (0.0349, 0.0317), "sogp": (0.1804, 1.1189), "rls": (0.0528, 0.2198)},
               5: {"lwpr": (0.0360, 0.0355), "sogp": (0.1899, 1.2149), "rls": (0.0519, 0.2156)}},
    "star": {1: {"lwpr": (0.0948, 0.0845), "sogp": (0.8102, 3.9831), "rls": (0.0496, 0.2293)},
             2: {"lwpr": (0.1317, 0.1221), "sogp": (0.8146, 4.1630), "rls": (0.0490, 0.2191)},
             5: {"lwpr": (0.1395, 0.1315), "sogp": (0.8191, 4.1901), "rls": (0.0474, 0.2202)}},
}


def run(opts: Options, tracking_result: dict | None = None) -> dict:
    """From the tracking runs if given (the same runs the paper timed), else fresh learning runs."""
    if tracking_result is None:
        tracking_result = tracking.run(opts, controllers=list(LEARNERS), frozen=0)
    table: dict = {}
    for traj, by_ctrl in tracking_result["results"].items():
        table[traj] = {}
        for learner in LEARNERS:
            if learner not in by_ctrl:
                continue
            its = by_ctrl[learner]
            table[traj][learner] = {
                it: {k: its[it - 1]["stats"].get(k) for k in
                     ("predict_ms", "update_ms", "predict_ms_p50", "update_ms_p50", "comp_predict_ms", "comp_update_ms",
                      "model_size")}
                for it in ITERATIONS if it <= len(its) and its[it - 1]["learning"]
            }
    return {"experiment": "timing", "quick": opts.quick, "backend": tracking_result.get("backend"),
            "table": table, "paper": PAPER_TABLE1, "comparison": compare(table)}


def compare(table: dict) -> dict:
    """Per learner: is every measured mean at most the paper's value for that cell?"""
    out: dict = {}
    for traj, by_l in table.items():
        for learner, by_it in by_l.items():
            for it, cell in by_it.items():
                paper = PAPER_TABLE1.get(traj, {}).get(it, {}).get(learner)
                if paper is None or cell["predict_ms"] is None or cell["update_ms"] is None:
                    continue
                ok = cell["predict_ms"] <= paper[0] and cell["update_ms"] <= paper[1]
                entry = out.setdefault(learner, {"cells": 0, "as_fast": 0})
                entry["cells"] += 1
                entry["as_fast"] += int(ok)
    return out


def markdown(res: dict) -> str:
    rows = []
    for traj, by_l in res["table"].items():
        for learner, by_it in by_l.items():
            for it, cell in by_it.items():
                paper = PAPER_TABLE1.get(traj, {}).get(it, {}).get(learner, (None, None))
                rows.append([traj, it, learner, cell["predict_ms"], cell["predict_ms_p50"], paper[0], cell["update_ms"],
                             cell["update_ms_p50"], paper[1], cell["model_size"]])
    text = ("## Timing (Table 1): ms per call, ours vs the paper (i7 2.6 GHz, C++)\n\n"
            "The learner's own predict and update calls, timed inside the control loop on a shared 2-core "
            "machine (mean, as the paper reports, and median, which other processes disturb less); predict "
            "counts only the calls that reach the learner (after min_samples). The whole compensator call is in "
            "the JSON (`comp_predict_ms`, `comp_update_ms`).\n\n")
    if res.get("backend") == "via-server":
        text += ("**Run via the server**: the learners run in the server process, so this table has no learner "
                 "timings (–); run in-process for Table 1, and `ffcomp bench service` for round trips.\n\n")
    text += md_table(["trajectory", "it", "learner", "predict mean", "predict p50", "predict paper", "update mean",
                      "update p50", "update paper", "model size"], rows, digits=4)
    text += "\n\nCells at least as fast as the paper (predict and update, mean): " + ", ".join(
        f"{k} {v['as_fast']}/{v['cells']}" for k, v in res["comparison"].items()) + "\n"
    return text


def plots(res: dict, out: Path) -> list[Path]:
    plt = pyplot()
    trajs = list(res["table"])
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.5))
    for ax, key, idx in ((axes[0], "predict_ms", 0), (axes[1], "update_ms", 1)):
        labels, ours, paper = [], [], []
        for traj in trajs:
            for learner, by_it in res["table"][traj].items():
                it = max(by_it)
                labels.append(f"{traj[:4]}\n{learner} it{it}")
                ours.append(by_it[it][key] or 0.0)
                paper.append(PAPER_TABLE1.get(traj, {}).get(it, {}).get(learner, (0, 0))[idx])
        x = range(len(labels))
        ax.bar([i - 0.2 for i in x], ours, 0.4, label="ours")
        ax.bar([i + 0.2 for i in x], paper, 0.4, label="paper")
        ax.set_xticks(list(x))
        ax.set_xticklabels(labels, fontsize=7)
        ax.set_yscale("log")
        ax.set_ylabel(f"{key.split('_')[0]} (ms)")
        ax.legend(fontsize=8)
    fig.tight_layout()
    path = out / "timing.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return [path]


def write(res: dict, out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    files = [write_json(out / "timing.json", res)]
    (out / "timing.md").write_text(markdown(res))
    files.append(out / "timing.md")
    return files + plots(res, out)
