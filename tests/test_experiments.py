"""`ffcomp experiment ...` end to end (quick mode): files, numbers, and that learning helps."""
from __future__ import annotations

import importlib.util
import json
from dataclasses import replace

import pytest

from ffcomp.cli import main as ffcomp


def _learner() -> str:
    """LWPR if it is there, else RLS (the learners are developed in parallel)."""
    return "lwpr" if importlib.util.find_spec("ffcomp.service.learners.lwpr") else "rls"


def _is_png(path) -> bool:
    return path.stat().st_size > 1000 and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_tracking_quick_runs_and_the_learner_cuts_the_error(tmp_path, capsys):
    assert ffcomp(["experiment", "tracking", "--quick", "--out", str(tmp_path)]) == 0
    res = json.loads((tmp_path / "tracking.json").read_text())
    assert res["quick"] and res["plan"]["trajectories"] == ["circle"]
    rows = res["results"]["circle"]
    learner, none = rows[_learner()], rows["none"]
    last = res["plan"]["learn"]
    # iteration 1 is (almost) uncompensated: min_samples is reached only near its end
    assert learner[0]["vel_rmse_xy"] > 0.8 * none[0]["vel_rmse_xy"]
    for it in range(last - 1, len(learner)):  # the last learning iteration and the frozen one
        assert learner[it]["vel_rmse_xy"] < 0.5 * none[it]["vel_rmse_xy"]
        assert learner[it]["vel_rmse"][2] < 0.75 * none[it]["vel_rmse"][2]
        assert learner[it]["pos_err_rms"] < none[it]["pos_err_rms"]
    assert not learner[-1]["learning"] and learner[-1]["stats"]["n_update"] == 0  # frozen means frozen
    for name in ("tracking.md", "tracking_rmse.png", "tracking_paths.png", "tracking_pose.png"):
        assert (tmp_path / name).exists()
    assert _is_png(tmp_path / "tracking_rmse.png")
    out = capsys.readouterr()
    assert "Tracking" in out.out and "tracking [" in out.err  # table on stdout, progress bar on stderr


def test_all_quick_end_to_end(tmp_path):
    page = tmp_path / "docs" / "results.md"
    assert ffcomp(["experiment", "all", "--quick", "--out", str(tmp_path / "all"), "--page", str(page)]) == 0
    out = tmp_path / "all"
    for name in ("tracking", "timing", "malfunction", "ramp", "drift", "signal"):
        data = json.loads((out / f"{name}.json").read_text())
        assert data["experiment"] == name and data["quick"] is True
        assert (out / f"{name}.md").read_text().startswith("## ")
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs == sorted(["tracking_rmse.png", "tracking_paths.png", "tracking_pose.png", "timing.png",
                           "malfunction_error.png", "malfunction_paths.png", "ramp_drift.png", "ramp_velocity.png",
                           "drift_rmse.png"])
    assert all(_is_png(out / p) for p in pngs)
    text = page.read_text()
    for claim in ("## 1.", "## 2.", "## 3.", "## 4.", "## 5.", "## 6.", "## 7.", "## 8.", "## Do no harm",
                  "## The presets"):
        assert claim in text
    assert "reproduce" in text
    # the page's images are copied next to it and linked relatively
    assert all((page.parent / "results" / p).exists() for p in pngs)
    assert "](results/tracking_rmse.png)" in text
    ramp = json.loads((out / "ramp.json").read_text())
    assert ramp["flat_none"]["lateral_speed_rms"] == 0.0  # tracks cannot push sideways
    timing = json.loads((out / "timing.json").read_text())
    assert timing["table"]["circle"]  # per learner, per iteration
    drift = json.loads((out / "drift.json").read_text())
    lw = drift["drift"]["wear_circle"]["lwpr"]
    assert len(lw["rmse_xy"]) == len(lw["rmse_w"]) == 4 and len(lw["rmse_xy_per_seed"]) == 1
    assert "wear_circle.lwpr" in drift["drift"]["targets"] and isinstance(drift["drift"]["targets"]["met"], bool)
    # the diagnostics of the frozen pass (robot held when learning froze) and of the step's iteration
    held = lw["frozen_if_held"]
    assert held["rmse_xy"] > 0 and held["over_it3_w"] == pytest.approx(held["rmse_w"] / lw["rmse_w"][2])
    step = drift["drift"]["floor"]["lwpr"]["step_floor"]
    assert step["iteration"] == 3 and step["reaction_s"] == pytest.approx(0.11) and step["rmse_xy_at_best"] > 0
    for name in ("tracking", "malfunction", "ramp", "drift"):
        nh = json.loads((out / f"{name}.json").read_text())["no_harm"]
        assert nh["checked"] > 0 and nh["worst_ratio"] > 0 and isinstance(nh["met"], bool)
        assert max(b["worst_ratio"] for b in nh["by_learner"].values()) == nh["worst_ratio"]
    # the guard's state and the clip counters reach the experiment JSON
    assert set(lw["stats_last"][0]["guard"]) >= {"gain", "evidence"} and "error_clipped" in lw["stats_last"][0]["clips"]
    # the experiments run the shipped preset (no deviation) for the plain learners
    assert drift["controllers"]["lwpr"]["deviation"] is None and drift["controllers"]["lwpr"]["preset"] == "ssl_omni"


def test_unknown_experiment_is_a_clear_error(capsys):
    with pytest.raises(SystemExit) as exc:
        ffcomp(["experiment", "nosuch"])
    assert exc.value.code == 2
    assert "invalid choice: 'nosuch'" in capsys.readouterr().err


def test_ramp_oracle_plant_is_exact_compensation_for_both_creep_models():
    from ffcomp.sim.experiments import ramp
    from ffcomp.sim.tracked import TrackedRobot

    assert ramp.RAMP.isotropic and ramp.SIM_FACTS_RAMP.kappa_long == 0.005  # the headline and the proposal
    for model in (ramp.RAMP, ramp.SIM_FACTS_RAMP):
        o = ramp.oracle_ramp(model)
        assert not o.isotropic and o.kappa_long == 0.0 and o.yaw_gain == 0.0
        for heading in (0.3, 1.9, -2.4):  # the lateral creep is untouched, the longitudinal one gone
            no_yaw_moment = replace(model, yaw_gain=0.0)  # so that both robots keep the same heading
            real, exact = (TrackedRobot(replace(ramp.ORACLE_PLANT, ramp=r)) for r in (no_yaw_moment, o))
            for robot in (real, exact):
                robot.reset(heading=heading)
                robot.step([0.0, 0.3])
            assert exact.v_body[0] == 0.0 and real.v_body[0] != 0.0
            assert exact.v_body[1] == real.v_body[1] != 0.0
    # over a full turn the longitudinal share of the creep is what the tracks can cancel: ½ when isotropic
    assert ramp.lateral_share(ramp.RAMP) == 0.5
    assert ramp.lateral_share(ramp.SIM_FACTS_RAMP) == pytest.approx(0.013 / (0.013 + 0.005))


def test_ramp_quick_splits_the_drift_and_the_imu_learner_reaches_the_oracle():
    from ffcomp.sim.experiments import ramp
    from ffcomp.sim.experiments.common import Options

    res = ramp.run(Options(quick=True))
    assert res["model"] == "isotropic" and res["ramp"]["kappa_long"] is None
    aniso = res["anisotropic"]
    assert aniso["model"] == "anisotropic" and aniso["ramp"]["kappa_long"] == 0.005
    bounds = {}
    for block in (res, aniso):
        for rows in [*block["results"].values(), [block["oracle"]]]:
            for r in rows:  # the along-body and across-body parts add up to the displacement
                assert r["drift_longitudinal_downhill_m"] + r["drift_lateral_downhill_m"] == pytest.approx(
                    r["drift_downhill_m"], abs=1e-9)
                assert r["drift_longitudinal_m"] + r["drift_lateral_m"] >= r["drift_m"] - 1e-9
        oracle = block["oracle"]
        # no longitudinal motion at all; the split (per tick, at the mid heading) leaks ~0.1 % of the lateral part
        assert oracle["drift_longitudinal_m"] < 0.005 * oracle["drift_lateral_m"]
        assert abs(oracle["heading_err_end_deg"]) < 1.0
        assert oracle["drift_lateral_m"] > 0.2  # the lateral creep is out of reach of any compensation
        without, with_imu = block["results"]["lwpr"][-1], block["results"]["lwpr+imu"][-1]
        # roll/pitch let the learner cancel the heading-dependent longitudinal creep; what is left is lateral.
        # The anisotropic model's longitudinal creep is smaller than the isotropic one's: the preset's guard
        # confirms compensating it against the velocity noise more slowly, and leaves part of it after five
        # passes.
        share = 0.1 if block["model"] == "isotropic" else 0.25
        assert with_imu["drift_longitudinal_m"] < share * without["drift_longitudinal_m"]
        assert with_imu["drift_m"] == pytest.approx(oracle["drift_m"], rel=0.1)
        s = block["summary"]
        # the attainable cut is the oracle's, measured against the learner without IMU in its last iteration
        assert s["lwpr"]["attainable_reduction_pct"] == pytest.approx(100 * (1 - oracle["drift_m"] / without["drift_m"]))
        assert s["lwpr"]["residual_longitudinal_m"] == with_imu["drift_longitudinal_m"]
        bounds[block["model"]] = s["lwpr"]["attainable_reduction_pct"]
    # the lateral creep is the same in both models, so is the oracle; the bound follows the longitudinal share
    assert res["oracle"]["drift_m"] == pytest.approx(aniso["oracle"]["drift_m"], rel=1e-9)
    assert 40 < bounds["isotropic"] < 55 and 20 < bounds["anisotropic"] < 30
    text = ramp.markdown(res)
    assert "### isotropic creep (headline)" in text and "### Both creep models" in text


def test_no_harm_names_each_learners_own_worst_and_judges_no_baseline():
    from ffcomp.sim.experiments.common import no_harm

    def rows(*ratios):
        return [{"vel_rmse": [r, 1.0]} for r in ratios]

    cases = {"a": {"none": [rows(1.0, 1.0)], "pd": [rows(9.0, 9.0)], "lwpr": [rows(0.5, 1.04)], "rls": [rows(0.9, 1.2)]},
             "b": {"none": [rows(1.0, 1.0)], "lwpr": [rows(1.01, 0.2)], "rls": [rows(1.1, 0.3)]}}
    nh = no_harm(cases)
    assert not nh["met"] and nh["worst_ratio"] == pytest.approx(1.2) and nh["where"] == "a.rls.seed0.it2.axis0"
    assert set(nh["by_learner"]) == {"lwpr", "rls"}  # pd and none are baselines, never judged
    assert nh["by_learner"]["lwpr"] == {"met": True, "worst_ratio": pytest.approx(1.04), "where": "a.lwpr.seed0.it2.axis0"}
    assert nh["by_learner"]["rls"]["met"] is False and nh["checked"] == 16
    cases["b"]["sogp"] = [rows(float("nan"), 0.5)]  # an error that went NaN counts as harm
    nh = no_harm(cases)
    assert nh["worst_ratio"] == float("inf") and nh["by_learner"]["sogp"] == {
        "met": False, "worst_ratio": float("inf"), "where": "b.sogp.seed0.it1.axis0"}
