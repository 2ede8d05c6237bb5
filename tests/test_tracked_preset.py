"""The shipped `tracked` preset on a path that is not among the experiments: a square on the ramp.

A skid-steer robot drives the legs of a 2 m square on the 18° ramp and turns in place at each corner
(`legs_and_turns`), with the IMU inputs the preset takes. Without the do-no-harm guard LWPR's Δv on v
ran away during a turn in the first pass (v error 1.76 × the uncompensated robot's); the guard keeps
every pass, the first included, no worse than no compensation.
"""
from __future__ import annotations

import pytest

from ffcomp.sim.experiments.common import drive
from ffcomp.sim.metrics import tracked_metrics
from ffcomp.sim.setups import controller_class, tracked_run
from ffcomp.sim.tracked import Ramp
from ffcomp.sim.trajectories import legs_and_turns

RAMP = Ramp(slope_deg=18.0)
SQUARE = legs_and_turns([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]], closed=True)
PASSES = [True, True]


def _rmse(controller: str) -> list[list[float]]:
    run = tracked_run(controller, SQUARE, RAMP, True, 0)
    rows, _ = drive(run, PASSES, lambda log: tracked_metrics(log, RAMP.uphill), None)
    return [row["vel_rmse"] for row in rows]


def test_legs_and_turns_follows_the_square_and_faces_each_leg():
    assert SQUARE.pos[-1] == pytest.approx([0.0, 0.0], abs=1e-9)
    assert SQUARE.heading[-1] == pytest.approx(2 * 3.141592653589793)
    assert abs(SQUARE.vel).max() <= 0.3 + 1e-12 and abs(SQUARE.omega).max() <= 0.3 + 1e-12
    with pytest.raises(ValueError, match="laps"):
        legs_and_turns([[0.0, 0.0], [1.0, 0.0]], laps=2)


def test_the_preset_has_the_guard_on():
    assert controller_class("tracked", "lwpr").settings.guard


@pytest.mark.parametrize("learner", ["lwpr", "sogp"])
def test_no_pass_is_worse_than_no_compensation(learner):
    none, comp = _rmse("none"), _rmse(learner)
    for i, (base, got) in enumerate(zip(none, comp)):
        for axis in range(2):
            assert got[axis] <= 1.05 * base[axis], (i + 1, axis, got, base)
    assert comp[-1][1] < 0.5 * none[-1][1]  # and it does compensate: the yaw-rate error halves
