"""Disturbances that change while the robot drives (ffcomp.sim.schedules) and the plant's clock."""
from __future__ import annotations

from dataclasses import replace

import pytest

from ffcomp.sim import schedules
from ffcomp.sim.omni import OmniDisturbance, OmniParams, OmniRobot

BASE = OmniDisturbance(wheel_gain=(1.0, 1.0, 1.0, 1.0), slip_x=0.75)


def test_linear_step_and_then() -> None:
    wear = schedules.linear(BASE, 10.0, 20.0, wheel_gain=(1.0, 1.0, 1.0, 0.5))
    assert wear(0.0) is BASE and wear(10.0) is BASE
    assert wear(15.0).wheel_gain == pytest.approx((1.0, 1.0, 1.0, 0.75))
    assert wear(25.0).wheel_gain == (1.0, 1.0, 1.0, 0.5) and wear(25.0).slip_x == 0.75
    floor = schedules.step(BASE, 5.0, slip_x=0.6)
    assert floor(4.999).slip_x == 0.75 and floor(5.0).slip_x == 0.6
    dead = schedules.then(wear, 18.0, lambda t, d: replace(d, blocked_wheel=3))
    assert dead(17.0).blocked_wheel is None
    assert dead(19.0).blocked_wheel == 3 and dead(19.0).wheel_gain == wear(19.0).wheel_gain


def test_bad_schedules_are_refused() -> None:
    with pytest.raises(ValueError, match="unknown"):
        schedules.step(BASE, 1.0, slipx=0.5)
    with pytest.raises(ValueError, match="cannot interpolate blocked_wheel"):
        schedules.linear(BASE, 0.0, 1.0, blocked_wheel=2)
    with pytest.raises(ValueError, match="t1 > t0"):
        schedules.linear(BASE, 2.0, 1.0, slip_x=0.5)


def test_the_plant_follows_its_schedule_on_driven_time() -> None:
    p = OmniParams(dt=0.01)
    robot = OmniRobot(p, schedule=schedules.step(BASE, 0.5, slip_x=0.5))
    for _ in range(49):
        robot.step([0.5, 0.0, 0.0])
    assert robot.disturbance.slip_x == 0.75
    robot.reset()  # a new iteration moves the robot, not the clock
    robot.step([0.5, 0.0, 0.0])
    robot.step([0.5, 0.0, 0.0])
    assert robot.disturbance.slip_x == 0.5 and robot.t_driven == pytest.approx(0.51)
