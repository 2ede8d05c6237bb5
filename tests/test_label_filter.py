"""The label filter (``label_filter``): the label and the guard credit the robot with the Δv applied
through a first-order filter, so that learning contracts when the measurement's timing is off by up
to a period (docs/learning.md)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from ffcomp.service.compensator import Compensator, CompensatorSettings
from ffcomp.service.config import preset_class
from ffcomp.service.errors import ConfigError, InputError, StateError
from ffcomp.service.learners import make
from ffcomp.sim import schedules
from ffcomp.sim.experiments.common import drive
from ffcomp.sim.metrics import omni_metrics
from ffcomp.sim.omni import TRACKING_DISTURBANCE, OmniParams, OmniRobot
from ffcomp.sim.setups import seed_sequence, ssl_run
from ffcomp.sim.trajectories import from_path


def _rls_comp(label_filter: float) -> Compensator:
    s = CompensatorSettings(n_axes=1, use_acc=False, min_samples=0, guard=False, label_filter=label_filter)
    return Compensator(make("rls", 1, 1, lam=0.99, delta=0.1), s)


def test_the_label_credits_a_step_of_delta_v_through_the_filter() -> None:
    """A Δv that steps 0 → 0.5 on a robot with no error: the label is the filter's response to it."""
    r = 2.5
    comp = _rls_comp(r)
    credited, want = 0.0, []
    labels = []
    for i in range(8):
        dv = 0.5 if i >= 2 else 0.0
        credited = credited + (dv - credited) / r
        want.append(credited)
        labels.append(comp.learn(np.array([0.3]), np.array([dv]), np.array([0.3])).label[0])
    assert labels == want
    assert labels[2] == 0.5 / r and 0.0 < labels[-1] < 0.5
    # unfiltered (1): the label is the Δv applied itself, bit for bit
    plain = _rls_comp(1.0)
    assert [plain.learn(np.array([0.3]), np.array([d]), np.array([0.3])).label[0] for d in (0.0, 0.5, 0.1)] == [0.0, 0.5, 0.1]


def test_a_refused_sample_leaves_the_filter_as_it_was() -> None:
    comp = _rls_comp(2.0)
    comp.learn(np.array([0.3]), np.array([0.4]), np.array([0.3]))
    before = comp._dv_filtered.copy()
    with pytest.raises(InputError):  # RLS refuses magnitudes beyond its limit: nothing may change
        comp.learn(np.array([1e120]), np.array([0.9]), np.array([0.3]))
    assert comp._dv_filtered.tolist() == before.tolist() == [0.2]


def test_a_sample_the_residual_refuses_leaves_the_filter_as_it_was_on_the_compiled_path() -> None:
    """LWPR with the RLS residual learns in one compiled call; a state too large for the residual
    is refused there after LWPR took it (as on the Python path), and the filter keeps its value."""
    comp = preset_class("ssl_omni", "lwpr").make_compensator()
    assert comp._steps is not None and comp.settings.label_filter == 1.5
    for i in range(40):
        v = np.array([np.sin(0.05 * i), np.cos(0.05 * i), 0.2])
        comp.learn(np.r_[v, 0.0, 0.0, 0.0], np.array([0.1, -0.1, 0.05]), 0.9 * v)
    before = comp._dv_filtered.copy()
    assert before.any()
    with pytest.raises(InputError, match="residual"):
        comp.learn(np.array([1e150, 0.0, 0.0, 0.0, 0.0, 0.0]), np.array([0.5, 0.5, 0.5]), np.zeros(3))
    assert comp._dv_filtered.tolist() == before.tolist()


def test_the_filter_state_round_trips_and_old_states_restore_unfiltered() -> None:
    comp = _rls_comp(1.5)
    for dv in (0.2, 0.4, 0.1):
        comp.learn(np.array([0.3]), np.array([dv]), np.array([0.25]))
    state = comp.get_state()
    back = Compensator.from_state(state)
    assert back._dv_filtered.tolist() == comp._dv_filtered.tolist() != [0.0]
    assert back.learn(np.array([0.3]), np.array([0.3]), np.array([0.3])).label.tolist() == \
        comp.learn(np.array([0.3]), np.array([0.3]), np.array([0.3])).label.tolist()
    del state["dv_filtered"], state["settings"]["label_filter"]  # as a state saved before the filter
    old = Compensator.from_state(state)
    assert old.settings.label_filter == 1.0 and old._dv_filtered.tolist() == [0.0]
    state["dv_filtered"] = ["x"]
    with pytest.raises(StateError, match="dv_filtered"):
        Compensator.from_state(state)
    with pytest.raises(ConfigError, match="label_filter"):
        CompensatorSettings(label_filter=0.5)


def _figure_eight_xy_rmse(controller: str) -> list[float]:
    """Iterations of a figure-eight (Δv turns fast where the curvature reverses) while every wheel
    loses 15 % of its gain: translational RMSE per iteration."""
    t = np.linspace(0.0, 2.0 * math.pi, 200, endpoint=False)
    traj = from_path(np.c_[1.2 * np.sin(t), 0.6 * np.sin(2.0 * t)], name="eight", closed=True, laps=2,
                     v_max=1.8, acc=2.5)
    iterations = 4
    run_length = iterations * (traj.n + 60) * traj.dt
    sag = schedules.linear(TRACKING_DISTURBANCE, 0.0, run_length,
                           wheel_gain=tuple(0.85 * g for g in TRACKING_DISTURBANCE.wheel_gain))
    plant = OmniRobot(OmniParams(dt=traj.dt), schedule=sag)
    cls = preset_class("ssl_omni", controller) if controller != "none" else None
    run = ssl_run(controller, traj, None, seed_sequence(0, "figure-eight"), plant=plant, robot_class=cls)
    rows, _ = drive(run, [True] * iterations, omni_metrics, None)
    return [r["vel_rmse_xy"] for r in rows]


def test_the_shipped_preset_learns_a_figure_eight_instead_of_winding_up() -> None:
    """Unfiltered, the parts of Δv the robot cannot follow where the eight's curvature reverses
    wound up: LWPR ended no better than no compensation (xy RMSE 0.127 against 0.134 at
    iteration 3). Filtered, the error stays cut."""
    none, lwpr = _figure_eight_xy_rmse("none"), _figure_eight_xy_rmse("lwpr")
    assert all(c <= 0.5 * n for c, n in zip(lwpr[1:], none[1:])), (lwpr, none)
    assert lwpr[-1] <= 1.25 * lwpr[1], lwpr  # and it does not creep back up


def test_the_contraction_table_in_docs_learning_md_is_what_its_code_computes() -> None:
    """docs/learning.md derives label_filter = 1.5 from a table; its code must give that table, and
    the table must say what the presets rely on."""
    from pathlib import Path
    import re

    text = (Path(__file__).resolve().parents[1] / "docs" / "learning.md").read_text(encoding="utf-8")
    code = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    ns: dict = {}
    exec(code, ns)
    rows = re.findall(r"^\| ([\d.]+) \| ([\d.]+) \| ([\d.]+) \| ([\d.]+) \| ([\d.]+) \|$", text, re.M)
    assert len(rows) == 5
    for r, *cells in rows:
        got = [round(ns["worst"](float(r), d), 2) for d in (0.0, 0.5, 1.0, 1.5)]
        assert got == [float(c) for c in cells], (r, got, cells)
    assert ns["worst"](1.0, 0.5) > 1.0 > ns["worst"](1.5, 1.0)
    assert preset_class("ssl_omni", "lwpr").settings.label_filter == 1.5
    assert preset_class("tracked", "lwpr").settings.label_filter == 1.5
