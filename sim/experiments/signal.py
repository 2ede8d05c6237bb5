"""`ffcomp experiment signal`: the learning signal (issue 14) measured in the SSL simulation.

Three questions, each on the circle with the tracking experiment's wheel disturbance and LWPR:

* timeouts — 30 % of the predicts answered too late. Trained with them, then scored frozen without
  them: the client as shipped (the robot keeps the last Δv it got and the client reports it,
  docs/wire.md, "The applied Δv"), the previous client (the robot got v_des, reported), and a client
  of the old contract (v_des, nothing reported: labelled as if the answered Δv had been applied);
* delay — the true delay 130 ms (and 70 ms) with τ configured at 100 ms: fixed, ``tau = "auto"``
  and, as the reference, τ configured right; when "auto" settles and what tracking costs;
* clock — the sender's clock steps by +1 s or −1 s in the middle of a learning iteration: how many
  samples were learned across the step (a command stamped by one clock, its measurement by the
  other), how many were paired with the wrong command, and the error after the step.

The timeout, the true delay and the clock step are properties of the simulated link and client
(:class:`~ffcomp.sim.ai.LocalCompensation`, :class:`~ffcomp.sim.setups.SSLLink`, :class:`SteppingClock`);
the pairing is the server's own (:mod:`ffcomp.service.pairer`). Targets are computed from the runs.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ffcomp.service.config import RobotClass
from ffcomp.sim.ai import HOLD, LocalCompensation
from ffcomp.sim.experiments.common import Options, drive, md_table, write_json
from ffcomp.sim.metrics import omni_metrics
from ffcomp.sim.omni import TRACKING_DISTURBANCE
from ffcomp.sim.progress import Progress
from ffcomp.sim.setups import Backend, SSLLink, ssl_run
from ffcomp.sim.trajectories import circle, star

FALLBACK_P = 0.3
BURST = 10  # ticks of one timeout episode in the bursty variant
TAU_CONFIGURED = 0.1
TRUE_DELAYS = (0.13, 0.07)
MEAS_DELAY = 0.03  # the vision part of the link; the radio part makes up the rest of the true delay
STEPS = (1.0, -1.0)
SETTLE_BAND = 0.01  # s: "auto" must end up this close to the true delay
SETTLE_WITHIN = 30.0  # s of driving
TOL_TIMEOUT, TOL_DELAY, TOL_CLOCK = 0.05, 0.10, 0.10  # relative RMSE targets


#: the clients of the timeout runs: as shipped, the previous one, one of the old contract
CLIENTS: dict[str, dict[str, Any]] = {
    "reported": {},
    "reported_zero": {"hold": 0.0},
    "old_client": {"hold": 0.0, "report_fallbacks": False},
}

EXPERIMENT_ID = 14  # the seed streams of this experiment (common.EXPERIMENT_IDS holds the paper's)


def seed_for(seed: int, *keys: int) -> np.random.SeedSequence:
    return np.random.SeedSequence([seed, EXPERIMENT_ID, *keys])


def plan(opts: Options) -> dict[str, Any]:
    if opts.quick:
        return {"laps": 1.0, "learn": 3, "frozen": 1}
    return {"laps": 2.0, "learn": 6, "frozen": 2}


@dataclass
class SignalBackend(Backend):
    """In-process compensation with the link and client properties of one case."""

    tau: float = TAU_CONFIGURED
    tau_auto: bool = False
    fallback_p: float = 0.0
    report_fallbacks: bool = True
    fallback_burst: int = 1
    hold: float = HOLD
    seed: Any = 0
    made: list[LocalCompensation] = field(default_factory=list)

    name = "in-process"

    def compensation(self, robot_id: str, cls: RobotClass) -> LocalCompensation:
        """The robot class as shipped, with this case's τ (configured or auto) and link."""
        lc = LocalCompensation(cls.make_compensator(), self.tau, cls.tolerance, fallback_p=self.fallback_p,
                               report_fallbacks=self.report_fallbacks, tau_auto=self.tau_auto,
                               rng=np.random.default_rng(self.seed), fallback_burst=self.fallback_burst,
                               hold=self.hold)
        self.made.append(lc)
        return lc


class SteppingClock:
    """The AI's clock jumps by ``step`` seconds after ``at_tick`` predicts: every stamp the
    compensation sees from then on is shifted. Keeps each command's and measurement's true time,
    to judge the pairs learned afterwards."""

    def __init__(self, inner: LocalCompensation, at_tick: int, step: float) -> None:
        self.inner, self.at_tick, self.step = inner, at_tick, step
        self.t_step: float | None = None  # true AI time of the step
        self.ticks = 0
        self.cmd_true: list[float] = [math.nan]  # true time of each predict (LocalCompensation's seq, from 1)
        self.meas_true: list[float] = [math.nan]  # true time of each observe (its number, from 1)

    def _stamp(self, t: float) -> float:
        return t + self.step if self.t_step is not None and t >= self.t_step else t

    def predict(self, t, v_des, a_des, extra):
        self.ticks += 1
        if self.ticks == self.at_tick:
            self.t_step = t
        self.cmd_true.append(t)
        return self.inner.predict(self._stamp(t), v_des, a_des, extra)

    def observe(self, t, v_meas) -> None:
        self.meas_true.append(t)
        self.inner.observe(self._stamp(t), v_meas)

    def set_learning(self, on: bool) -> None:
        self.inner.set_learning(on)

    def take_stats(self) -> dict:
        return self.inner.take_stats()

    def close(self) -> None:
        self.inner.close()

    def judge(self, true_tau: float, tolerance: float) -> dict[str, int]:
        """Pairs learned across the step, and pairs whose true lag is not the true delay."""
        across = wrong = 0
        for seq, i in self.inner.learned:
            c, m = self.cmd_true[seq], self.meas_true[i]
            if self.step and self.t_step is not None and c < self.t_step <= m:
                across += 1
            if abs((m - c) - true_tau) > tolerance + 1e-9:
                wrong += 1
        return {"learned_across_step": across, "mispaired": wrong, "learned": len(self.inner.learned)}


def _xy(rows: list[dict]) -> float:
    return float(np.mean([r["vel_rmse_xy"] for r in rows]))


def _rel(x: float, ref: float) -> float:
    return (x - ref) / ref if ref > 0 else math.nan


def _case(opts: Options, p: dict, key: int, progress: Progress, note: str, *, link: SSLLink = SSLLink(),
          step: tuple[int, float] | None = None, eval_p0: bool = False, path: str = "circle",
          **backend: Any) -> dict[str, Any]:
    traj = circle(laps=p["laps"]) if path == "circle" else star(laps=max(1, int(p["laps"])))
    be = SignalBackend(seed=seed_for(opts.seed, key, 1), **backend)
    run = ssl_run("lwpr", traj, TRACKING_DISTURBANCE, seed_for(opts.seed, 0), backend=be, link=link)
    lc = be.made[0]
    clock = None
    if step is not None:
        clock = SteppingClock(lc, step[0], step[1])
        run.comp = clock
    learning = [True] * p["learn"] + [False] * p["frozen"]
    taus: list[tuple[float, float]] = []  # (seconds of driving, τ in use) after every iteration

    def before(i: int, r: Any) -> None:
        if eval_p0 and not learning[i]:
            lc.fallback_p = 0.0  # scored without timeouts: what was learned, not what was lost
    rows, _ = drive(run, learning, omni_metrics, progress, note, before=before)
    t_drive = 0.0
    for r in rows:
        t_drive += traj.n * traj.dt + 0.6
        taus.append((round(t_drive, 2), r["stats"]["tau_used"]))
    out = {
        "rmse_xy": [r["vel_rmse_xy"] for r in rows],
        "eval_rmse_xy": _xy([r for r in rows if not r["learning"]]),
        "fallbacks": sum(r["stats"].get("fallbacks", 0) for r in rows),
        "paired": sum(r["stats"]["paired"] for r in rows),
        "unpaired": sum(r["stats"]["unpaired"] for r in rows),
        "pairing": lc.pairer.counts.as_dict(),
        "tau_used": lc.pairer.tau,
        "tau_estimate": lc.pairer.delay.state.estimate,
        "tau_confidence": lc.pairer.delay.state.confidence,
        "tau_by_iteration": taus,
        "tau_changes": [(round(n * traj.dt, 2), tau) for n, tau in lc.tau_changes],  # (s of driving, τ)
    }
    if clock is not None:
        out.update(clock.judge(link.tau, lc.tolerance))
        out["step_tick"] = step[0]
    return out


def _settle(changes: list[tuple[float, float]], true_tau: float) -> float | None:
    """Seconds of driving after which τ in use stays within SETTLE_BAND of the true delay."""
    settled: float | None = 0.0 if changes and abs(changes[0][1] - true_tau) <= SETTLE_BAND + 1e-9 else None
    for t, tau in changes:
        inside = abs(tau - true_tau) <= SETTLE_BAND + 1e-9
        if inside and settled is None:
            settled = t
        elif not inside:
            settled = None
    return settled


def run(opts: Options) -> dict[str, Any]:
    p = plan(opts)
    n_it = p["learn"] + p["frozen"]
    progress = Progress((1 + 2 * len(CLIENTS) + 5 * len(TRUE_DELAYS) + 1 + len(STEPS)) * n_it, "signal")
    res: dict[str, Any] = {"experiment": "signal", "quick": opts.quick, "seed": opts.seed, "plan": p}
    # ---- timeouts
    t: dict[str, Any] = {"no_timeouts": _case(opts, p, 1, progress, "timeouts p=0")}
    # single ticks, then the same share of timeouts in episodes of BURST ticks (a stalled server)
    for suffix, burst, key in (("", 1, 2), ("_bursts", BURST, 4)):
        for name, client in CLIENTS.items():
            t[name + suffix] = _case(opts, p, key, progress, f"timeouts{suffix} {name}", fallback_p=FALLBACK_P,
                                     eval_p0=True, fallback_burst=burst, **client)
    base = t["no_timeouts"]["eval_rmse_xy"]
    res["timeouts"] = {"fallback_p": FALLBACK_P, "burst": BURST, "runs": t,
                       **{f"rel_{k}": _rel(v["eval_rmse_xy"], base) for k, v in t.items() if k != "no_timeouts"}}
    # ---- delay
    res["delay"] = {}
    for k, true in enumerate(TRUE_DELAYS):
        link = SSLLink(cmd_delay=true - MEAS_DELAY, meas_delay=MEAS_DELAY)
        d = {
            "true_tau": _case(opts, p, 10 + k, progress, f"delay {true} tau=true", link=link, tau=true),
            "misconfigured": _case(opts, p, 10 + k, progress, f"delay {true} tau=0.1", link=link),
            "auto": _case(opts, p, 10 + k, progress, f"delay {true} auto", link=link, tau_auto=True),
        }
        ref = d["true_tau"]["eval_rmse_xy"]
        settle = _settle([(0.0, TAU_CONFIGURED)] + d["auto"]["tau_changes"], true)
        res["delay"][f"{true * 1e3:.0f}ms"] = {
            "true_delay": true, "tau_configured": TAU_CONFIGURED, "runs": d, "settle_s": settle,
            "tau_final": d["auto"]["tau_used"], "rel_auto": _rel(d["auto"]["eval_rmse_xy"], ref),
            "rel_misconfigured": _rel(d["misconfigured"]["eval_rmse_xy"], ref),
        }
    # ---- the same on the star (not a target): it stops at every vertex, and a ramp looks alike one
    # period later with a shorter motor lag, so the estimate can swap between neighbouring lags
    res["delay_star"] = {}
    for k, true in enumerate(TRUE_DELAYS):
        link = SSLLink(cmd_delay=true - MEAS_DELAY, meas_delay=MEAS_DELAY)
        d = {"true_tau": _case(opts, p, 30 + k, progress, f"star delay {true} tau=true", link=link, tau=true,
                               path="star"),
             "auto": _case(opts, p, 30 + k, progress, f"star delay {true} auto", link=link, tau_auto=True,
                           path="star")}
        res["delay_star"][f"{true * 1e3:.0f}ms"] = {
            "true_delay": true, "runs": d, "tau_final": d["auto"]["tau_used"],
            "tau_changes": len(d["auto"]["tau_changes"]),
            "rel_auto": _rel(d["auto"]["eval_rmse_xy"], d["true_tau"]["eval_rmse_xy"])}
    # ---- clock steps
    ticks = circle(laps=p["laps"]).n
    at = int(ticks * 1.5)  # half-way through the second iteration (learning)
    c = {"no_step": _case(opts, p, 20, progress, "clock none", step=(at, 0.0))}
    for s in STEPS:
        c[f"{s:+.0f}s"] = _case(opts, p, 20, progress, f"clock {s:+.0f}s", step=(at, s))
    base_after = _after(c["no_step"], p)
    res["clock"] = {"step_at_tick": at, "runs": c,
                    **{f"rel_after_{k}": _rel(_after(v, p), base_after) for k, v in c.items() if k != "no_step"}}
    res["targets"] = targets(res)
    progress.close()
    return res


def _after(case: dict, p: dict) -> float:
    """Mean RMSE (xy) of the iterations after the one with the step (the second)."""
    return float(np.mean(case["rmse_xy"][2:]))


def targets(res: dict) -> dict[str, Any]:
    """Each target of issue 14, judged on the numbers above."""
    out: dict[str, Any] = {}
    tm = res["timeouts"]
    out["timeouts_within_5pct"] = {"value": tm["rel_reported"], "limit": TOL_TIMEOUT,
                                   "met": abs(tm["rel_reported"]) <= TOL_TIMEOUT}
    for name, d in res["delay"].items():
        out[f"delay_{name}_settles"] = {"value": d["settle_s"], "limit": SETTLE_WITHIN,
                                        "met": d["settle_s"] is not None and d["settle_s"] <= SETTLE_WITHIN
                                        and abs(d["tau_final"] - d["true_delay"]) <= SETTLE_BAND + 1e-9}
        out[f"delay_{name}_rmse_within_10pct"] = {"value": d["rel_auto"], "limit": TOL_DELAY,
                                                  "met": d["rel_auto"] <= TOL_DELAY}
    for k, v in res["clock"]["runs"].items():
        if k == "no_step":
            continue
        rel = res["clock"][f"rel_after_{k}"]
        out[f"clock_{k}_no_sample_across"] = {"value": v["learned_across_step"], "limit": 0,
                                              "met": v["learned_across_step"] == 0 and v["mispaired"] == 0}
        out[f"clock_{k}_error_within_10pct"] = {"value": rel, "limit": TOL_CLOCK, "met": rel <= TOL_CLOCK}
    return out


def markdown(res: dict, before: dict | None = None, before_label: str = "before") -> str:
    """The tables of one run; with ``before`` (the JSON of an earlier run, e.g. of an earlier
    commit) also the targets' values side by side."""
    tm = res["timeouts"]["runs"]
    lines = [f"## Learning signal (issue 14){' — quick' if res['quick'] else ''}", "",
             f"Circle, LWPR, {res['plan']['learn']} learning + {res['plan']['frozen']} frozen iterations; "
             "RMSE = true velocity error (x, y) of the frozen iterations.", "",
             "### Timeouts (30 % of predicts answered too late; scored frozen without timeouts)", ""]
    names = {"no_timeouts": "no timeouts"}
    for suffix, what in (("", "single ticks"), ("_bursts", f"bursts of {BURST} ticks")):
        names[f"reported{suffix}"] = f"{what}, last Δv held and reported (as shipped)"
        names[f"reported_zero{suffix}"] = f"{what}, v_des sent, reported (the previous client)"
        names[f"old_client{suffix}"] = f"{what}, v_des sent, not reported (old contract)"
    lines.append(md_table(["run", "fallbacks", "RMSE xy (m/s)", "vs no timeouts"], [
        [names[k], v["fallbacks"], v["eval_rmse_xy"],
         "–" if k == "no_timeouts" else f"{100 * res['timeouts'][f'rel_{k}']:+.1f} %"] for k, v in tm.items()
    ], digits=4))
    lines += ["", "### Delay (τ configured 100 ms)", ""]
    rows = []
    for name, d in res["delay"].items():
        r = d["runs"]
        rows.append([name, r["true_tau"]["eval_rmse_xy"], r["misconfigured"]["eval_rmse_xy"],
                     f"{100 * d['rel_misconfigured']:+.1f} %", r["auto"]["eval_rmse_xy"], f"{100 * d['rel_auto']:+.1f} %",
                     None if r["auto"]["tau_estimate"] is None else round(1e3 * r["auto"]["tau_estimate"], 1),
                     round(1e3 * d["tau_final"], 1), d["settle_s"]])
    lines.append(md_table(["true delay", "RMSE τ=true", "RMSE τ=100 ms", "vs true", "RMSE auto", "vs true",
                           "estimate (ms)", "τ used at end (ms)", "settled after (s driving)"], rows, digits=4))
    if "delay_star" in res:
        lines += ["", "### Delay on the star (not a target)", "",
                  "The star stops at every vertex. On a ramp, one more period of delay looks like a shorter motor "
                  "lag, so the estimate can swap between neighbouring lags, and there one period off costs a "
                  "lot. τ configured 100 ms:", ""]
        header = ["true delay", "RMSE τ=true", "RMSE auto", "vs true", "τ changes", "τ used at end (ms)"]
        lines.append(md_table(header, [
            [name, d["runs"]["true_tau"]["eval_rmse_xy"], d["runs"]["auto"]["eval_rmse_xy"],
             f"{100 * d['rel_auto']:+.1f} %", d["tau_changes"], round(1e3 * d["tau_final"], 1)]
            for name, d in res["delay_star"].items()], digits=4))
    lines += ["", "### Clock steps (mid-run, learning; gaps include the 1 s pauses between iterations)", ""]
    rows = []
    for k, v in res["clock"]["runs"].items():
        rel = res["clock"].get(f"rel_after_{k}")
        rows.append([k, v["learned"], v["learned_across_step"], v["mispaired"], v["pairing"]["clock_steps"],
                     v["pairing"]["clock_gaps"], v["pairing"]["clock_skipped"], float(np.mean(v["rmse_xy"][2:])),
                     "–" if rel is None else f"{100 * rel:+.1f} %"])
    lines.append(md_table(["step", "learned", "across the step", "mispaired", "steps back", "gaps", "skipped",
                           "RMSE xy after", "vs no step"], rows, digits=4))
    lines += ["", "### Targets", ""]
    lines.append(md_table(["target", "value", "limit", "met"],
                          [[k, v["value"], v["limit"], "yes" if v["met"] else "NO"] for k, v in res["targets"].items()],
                          digits=4))
    if before is not None:
        lines += ["", f"### Against {before_label}", ""]
        old = before.get("targets", {})
        lines.append(md_table(["target", before_label, "met", "now", "met"], [
            [k, old[k]["value"] if k in old else None, ("yes" if old[k]["met"] else "NO") if k in old else "–",
             v["value"], "yes" if v["met"] else "NO"] for k, v in res["targets"].items()], digits=4))
    return "\n".join(lines) + "\n"


def write(res: dict, out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    md = out / "signal.md"
    md.write_text(markdown(res))
    return [write_json(out / "signal.json", res), md]
