"""Simulators: kinematics, disturbances, sensing and delay, trajectories, determinism."""
from __future__ import annotations

import math

import numpy as np
import pytest

from ffcomp.sim.ai import LocalCompensation, NoCompensation
from ffcomp.sim.loop import RobotSide, run_iteration
from ffcomp.sim.metrics import omni_metrics, true_interval_velocity
from ffcomp.sim.omni import (
    RIGHT_REAR_WHEEL, TRACKING_DISTURBANCE, OmniDisturbance, OmniParams, OmniRobot, body_velocity, forward_matrix,
    wheel_matrix,
)
from ffcomp.sim.sensing import Frame, VelocityEstimator, gaussian_taps
from ffcomp.sim.setups import ssl_run, tracked_run
from ffcomp.sim.tracked import FLAT, Ramp, TrackedParams, TrackedRobot
from ffcomp.sim.trajectories import back_and_forth, circle, rounded_rectangle, ssl_set, star, turn_in_place


# ----------------------------------------------------------------------------- kinematics
def test_wheel_matrix_matches_the_tigers_numbers():
    D = wheel_matrix()
    expected = [[-0.5, 0.866, 0.076], [-0.5, -0.866, 0.076], [0.7071, -0.7071, 0.076], [0.7071, 0.7071, 0.076]]
    np.testing.assert_allclose(D, expected, atol=1e-4)
    expected_pinv = [[-.4142, -.4142, .4142, .4142], [.3464, -.3464, -.2828, .2828], [3.854, 3.854, 2.725, 2.725]]
    np.testing.assert_allclose(forward_matrix(D), expected_pinv, atol=1e-3)
    np.testing.assert_allclose(forward_matrix(D) @ D, np.eye(3), atol=1e-12)  # pinv(D)·D = I (full column rank)
    r = 0.025
    np.testing.assert_allclose(D @ [1, 0, 0] / r, [-20, -20, 28.28, 28.28], atol=0.01)
    np.testing.assert_allclose(D @ [0, 1, 0] / r, [34.64, -34.64, -28.28, 28.28], atol=0.01)
    np.testing.assert_allclose(D @ [0, 0, 1] / r, [3.04] * 4, atol=0.001)


@pytest.mark.parametrize("weight, expected", [(0.2, (0.64, 0.88, -1.32)), (1.0, (0.76, 0.79, -2.37))])
def test_blocked_wheel_one_weighted_least_squares(weight, expected):
    v = body_velocity([0.5, 1.0, 0.0], OmniDisturbance(blocked_wheel=0, blocked_weight=weight))
    np.testing.assert_allclose(v, expected, atol=0.006)


def test_worked_disturbance_examples():
    M = forward_matrix(wheel_matrix())
    np.testing.assert_allclose(M @ (np.array([5.0, 0, 0, 0]) * 0.025), [-0.052, 0.043, 0.48], atol=0.003)
    v = body_velocity([0, 1, 0], OmniDisturbance(wheel_gain=(0.8, 1, 1, 1)))
    np.testing.assert_allclose(v, [0.072, 0.94, -0.67], atol=0.003)


def test_ideal_robot_follows_its_command_and_reconnection_restores_it():
    robot = OmniRobot(OmniParams(disturbance=OmniDisturbance(blocked_wheel=RIGHT_REAR_WHEEL)))
    for _ in range(50):
        robot.step([0.0, 1.0, 0.0])
    assert robot.v_local[0] < -0.1 and robot.v_local[2] < -0.5  # drives a curve
    robot.set_disturbance(robot.disturbance.healthy())
    for _ in range(50):
        robot.step([0.3, 1.0, 0.5])
    np.testing.assert_allclose(robot.v_local, [0.3, 1.0, 0.5], atol=1e-6)


def test_motor_lag_and_acceleration_limit():
    robot = OmniRobot(OmniParams(motor_tau=0.025, acc_max_xy=10.0))
    robot.step([0.0, 2.0, 0.0])  # one 10 ms tick: the command may grow by at most 0.1 m/s
    assert 0.0 < robot.v_local[1] < 0.1
    for _ in range(100):
        robot.step([0.0, 2.0, 0.0])
    assert robot.v_local[1] == pytest.approx(2.0, abs=1e-6)


def test_rotational_nonlinearity_and_slip():
    d = OmniDisturbance(slip_x=0.75, slip_y_forward=0.9, slip_y_backward=0.95, w_from_vy2=0.5)
    np.testing.assert_allclose(body_velocity([1.0, 0, 0], d), [0.75, 0, 0], atol=1e-12)
    np.testing.assert_allclose(body_velocity([0, 1.0, 0], d), [0, 0.9, 0.5 * 0.81], atol=1e-12)
    np.testing.assert_allclose(body_velocity([0, -1.0, 0], d), [0, -0.95, 0.5 * 0.95 ** 2], atol=1e-12)


# ----------------------------------------------------------------------------- tracked robot
def test_tracked_robot_cannot_move_sideways_on_flat_ground():
    robot = TrackedRobot(TrackedParams(ramp=FLAT))
    rng = np.random.default_rng(3)
    for _ in range(400):
        robot.step([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3)])
        assert robot.v_body[1] == 0.0
    # and the path is consistent with pure forward motion along the heading
    robot.reset()
    x0 = robot.pose
    for _ in range(40):
        robot.step([0.3, 0.0])
    assert abs(robot.pose[1] - x0[1]) < 1e-12 and robot.pose[0] > 0.2


def test_tracked_skid_icr_factor_slows_the_turn():
    robot = TrackedRobot(TrackedParams(icr_factor=1.3, ramp=FLAT))
    for _ in range(200):
        robot.step([0.0, 0.3])
    assert robot.v_body[2] == pytest.approx(0.3 / 1.3, rel=1e-6)


@pytest.mark.parametrize("kappa_long", [None, 0.005], ids=["isotropic", "anisotropic"])
def test_ramp_slides_downhill_and_imu_sees_the_slope(kappa_long):
    ramp = Ramp(slope_deg=18.0, kappa_long=kappa_long)
    roll, pitch = ramp.attitude(ramp.uphill)  # facing uphill: nose up, no roll
    assert pitch == pytest.approx(math.radians(18.0)) and roll == pytest.approx(0.0, abs=1e-12)
    roll, pitch = ramp.attitude(ramp.uphill - math.pi / 2)  # side-on
    assert abs(roll) == pytest.approx(math.radians(18.0)) and pitch == pytest.approx(0.0, abs=1e-12)
    robot = TrackedRobot(TrackedParams(ramp=ramp))
    for _ in range(400):
        robot.step([0.0, 0.3])
    downhill = -(robot.pose[0] * math.cos(ramp.uphill) + robot.pose[1] * math.sin(ramp.uphill))
    assert downhill > 0.05


def _world_creep(ramp: Ramp, heading: float, cmd: tuple[float, float], icr_factor: float = 1.3,
                 ticks: int = 8) -> tuple[float, float, float]:
    """(downhill, cross-slope) world speed of the creep after a few ticks of a command that moves the tracks
    in opposite directions only (no forward drive), and the rate the model should give (no yaw moment)."""
    robot = TrackedRobot(TrackedParams(ramp=ramp, icr_factor=icr_factor))
    robot.reset(heading=heading)
    for _ in range(ticks):
        robot.step(cmd)
    v, lat, w = robot.v_body
    c, s = math.cos(robot.theta), math.sin(robot.theta)
    vx, vy = c * v - s * lat, s * v + c * lat
    up = (math.cos(ramp.uphill), math.sin(ramp.uphill))
    rate = ramp.kappa * ramp.g_slope * (ramp.c0 + ramp.c1 * min(1.0, abs(w) / TrackedParams().omega_max))
    return -(vx * up[0] + vy * up[1]), -vx * up[1] + vy * up[0], rate


@pytest.mark.parametrize("cmd", [(0.0, 0.0), (0.0, 0.3), (0.0, -0.15)], ids=["still", "turning", "turning-back"])
def test_isotropic_creep_points_downhill_whatever_the_heading(cmd):
    ramp = Ramp(slope_deg=18.0, yaw_gain=0.0)  # no gravity yaw moment: ω stays the commanded one
    assert ramp.isotropic
    for heading in np.linspace(-math.pi, math.pi, 13):
        down, cross, rate = _world_creep(ramp, float(heading), cmd)
        # the creep is computed at the heading of the last substep's start: 1.5 mrad behind at 0.3 rad/s
        assert abs(cross) < 2e-3 * down
        assert down == pytest.approx(rate, rel=2e-3)
    # it grows with the yaw rate: at 0.3 rad/s (reached without ICR loss) the full c0 + c1, standing still c0
    turning = _world_creep(ramp, 0.0, (0.0, 0.3), icr_factor=1.0, ticks=40)[0]
    assert turning / _world_creep(ramp, 0.0, (0.0, 0.0))[0] == pytest.approx((ramp.c0 + ramp.c1) / ramp.c0, rel=1e-3)


def test_anisotropic_creep_keeps_the_lateral_term_and_weakens_the_longitudinal_one():
    iso = Ramp(slope_deg=18.0, yaw_gain=0.0)
    aniso = Ramp(slope_deg=18.0, yaw_gain=0.0, kappa_long=0.005)
    assert not aniso.isotropic
    # side-on (β = −90°) only the lateral term acts, and it is the same in both models, toward downhill
    a, b = TrackedRobot(TrackedParams(ramp=iso)), TrackedRobot(TrackedParams(ramp=aniso))
    for r in (a, b):
        r.reset(heading=iso.uphill - math.pi / 2)  # body y points uphill here
        r.step([0.0, 0.0])
    assert a.v_body[1] == b.v_body[1] < 0
    # facing downhill only the longitudinal term acts: the proposal's is the constant κ_l, weaker than κ·c0
    for r in (a, b):
        r.reset(heading=iso.uphill + math.pi)
        r.step([0.0, 0.0])
    assert b.v_body[0] == pytest.approx(0.005 * iso.g_slope, rel=1e-9)
    assert a.v_body[0] == pytest.approx(iso.kappa * iso.c0 * iso.g_slope, rel=1e-9)
    # diagonal to the slope while turning, the proposal's creep leaves the fall line
    down, cross, _ = _world_creep(aniso, iso.uphill + math.pi / 4, (0.0, 0.3))
    assert down > 0 and abs(cross) > 0.2 * down


# ----------------------------------------------------------------------------- sensing and delay
def test_velocity_estimator_is_exact_for_constant_motion_and_rotates_into_the_robot_frame():
    est = VelocityEstimator(0.01)
    theta = 0.7
    out = []
    for j in range(12):
        pose = (1.0 + 0.5 * j * 0.01, -0.2 * j * 0.01, theta)
        out += list(est.push(Frame(10.0 + j * 0.01, pose)))
    assert len(out) == 12 - 5
    c, s = math.cos(theta), math.sin(theta)
    for k, smp in enumerate(out):
        np.testing.assert_allclose(smp.v_local, [c * 0.5 + s * -0.2, -s * 0.5 + c * -0.2, 0.0], atol=1e-9)
        assert smp.stamp == pytest.approx(10.0 + (k + 2) * 0.01)  # the centre tap's interval start
    assert sum(gaussian_taps()) == pytest.approx(1.0)


def test_the_command_to_measurement_delay_is_100_ms():
    """A step command sent at t0 first shows in the measurement stamped t0 + 0.1 s."""
    dt = 0.01
    robot = RobotSide(OmniRobot(OmniParams(motor_tau=0.0)), dt, n_cmd=7, n_meas=3, rng=np.random.default_rng(0),
                      sigma_xy=0.0, sigma_theta=0.0)
    robot.reset((0.0, 0.0, 0.0))
    est = VelocityEstimator(dt, taps=(1.0,))
    t0 = 0.5
    first = None
    for k in range(100):
        t = k * dt
        frame = robot.capture(t)
        if frame is not None:
            for smp in est.push(frame):
                if first is None and abs(smp.v_local[1]) > 1e-9:
                    first = smp.stamp
        robot.actuate([0.0, 1.0, 0.0] if t >= t0 - 1e-9 else [0.0, 0.0, 0.0])
    assert first == pytest.approx(t0 + 0.1, abs=1e-9)


def test_in_process_pipeline_pairs_every_measurement_with_its_command():
    tr = circle(laps=0.5)
    run = ssl_run("rls", tr, TRACKING_DISTURBANCE, seed=1)
    log = run_iteration(run.robot, run.driver, run.comp, 0.0, learning=True)
    st = log.stats
    # every velocity estimate (one per frame after the 3-tick link and the 5-tap filter) is offered;
    # only those stamped before t0 + τ (first estimate: 0.03 s arrival + 2 taps) answer no command
    assert st["paired"] + st["unpaired"] == log.t.size - 3 - 5
    assert st["unpaired"] == 5
    assert isinstance(run.comp, LocalCompensation) and run.comp.compensator.learner_samples == st["paired"]


# ----------------------------------------------------------------------------- trajectories
@pytest.mark.parametrize("traj", list(ssl_set().values()), ids=lambda t: t.name)
def test_ssl_trajectories_are_paper_sized_and_inside_the_limits(traj):
    d = traj.describe()
    assert 8.0 <= d["duration_s"] <= 60.0
    assert 1.4 <= max(d["extent_m"]) <= 2.1
    assert d["v_max"] <= 2.0 + 1e-6
    speed = np.hypot(traj.vel[:, 0], traj.vel[:, 1])
    tangential = np.abs(np.diff(speed)) / traj.dt
    assert np.percentile(tangential, 99) <= 3.0 * 1.05  # bang-bang speed profile at ≤ 3 m/s²
    assert d["a_p99"] <= 3.9  # tangential plus the centripetal part on curves
    assert np.all(traj.heading == 0.0)
    np.testing.assert_allclose(traj.vel[0], 0.0) and np.testing.assert_allclose(traj.vel[-1], 0.0, atol=0.05)


def test_turn_in_place_and_back_and_forth():
    t = turn_in_place()
    assert t.heading[-1] == pytest.approx(2 * math.pi, abs=1e-3)
    assert np.abs(t.omega).max() == pytest.approx(0.3) and np.all(t.pos == 0)
    b = back_and_forth()
    assert np.all(b.pos[:, 0] == 0) and b.pos[:, 1].max() == pytest.approx(2.0, abs=1e-3)


# ----------------------------------------------------------------------------- determinism
def _run_once(seed: int, controller: str = "rls") -> np.ndarray:
    tr = star()
    run = ssl_run(controller, tr, TRACKING_DISTURBANCE, seed=seed)
    log = run_iteration(run.robot, run.driver, run.comp, 0.0, learning=True)
    return np.concatenate([log.pose.ravel(), log.v_cmd.ravel()])


def test_simulator_is_deterministic_for_a_seed():
    a, b, c = _run_once(5), _run_once(5), _run_once(6)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_tracked_run_is_deterministic_and_the_baseline_learns_nothing():
    tr = turn_in_place()

    def once(seed):
        run = tracked_run("none", tr, Ramp(), False, seed=seed)
        assert isinstance(run.comp, NoCompensation)
        log = run_iteration(run.robot, run.driver, run.comp, 0.0, learning=True)
        assert np.all(log.delta_v == 0)
        return log.pose

    np.testing.assert_array_equal(once(2), once(2))


def test_metrics_line_up_the_command_with_its_effect():
    tr = rounded_rectangle(laps=1)
    run = ssl_run("none", tr, OmniDisturbance(), seed=0)
    log = run_iteration(run.robot, run.driver, run.comp, 0.0, learning=False)
    m = omni_metrics(log)
    # an ideal robot only shows motor lag and the 10 ms hold: small errors, tiny pose error
    # (misaligned by the 100 ms delay, the pose error at 2 m/s would be ~0.2 m)
    assert m["vel_rmse_xy"] < 0.08 and m["pos_err_rms"] < 0.06
    v = true_interval_velocity(log)
    assert v.shape == (log.t.size, 3)


def test_from_path_agrees_with_itself_on_uneven_points() -> None:
    """Points of any spacing: positions and velocities agree and no limit is broken."""
    import math as _m

    from ffcomp.sim.trajectories import from_path

    pts = [[0.0, 0.0], [0.0005, 0.0], [0.001, 0.0], [2.0, 0.0], [2.0, 1.0], [1.0, 1.7]]
    tr = from_path(pts, v_max=1.0, acc=2.0, a_lat=1.5)
    speed_from_pos = np.linalg.norm(np.diff(tr.pos, axis=0), axis=1) / tr.dt
    speed = np.linalg.norm(tr.vel, axis=1)
    assert speed.max() <= 1.0 + 1e-9 and speed_from_pos.max() <= 1.0 + 0.02
    assert np.abs(speed_from_pos - 0.5 * (speed[1:] + speed[:-1])).max() < 0.05
    assert np.abs(np.diff(speed)).max() / tr.dt <= 2.0 * 1.05  # the acceleration limit
    # a full stop at the 90° corner (2, 0): the speed there is ~0
    k = int(np.argmin(np.linalg.norm(tr.pos - np.array([2.0, 0.0]), axis=1)))
    assert speed[k] < 0.05
    with pytest.raises(ValueError):
        from_path([[0.0, 0.0]])
    with pytest.raises(ValueError):
        from_path([[0.0, 0.0], [_m.nan, 1.0]])


def test_the_in_process_backend_measures_tau_when_the_class_says_auto():
    """A robot class with ``tau = "auto"`` pairs by the measured delay in-process too, as the server
    does (the backend used to drop the flag and pair at the configured τ)."""
    from ffcomp.service.config import parse_fleet
    from ffcomp.sim.setups import Backend

    fleet = parse_fleet('[classes.a]\npreset = "ssl_omni"\ntau = "auto"\n[classes.f]\npreset = "ssl_omni"\n'
                        '[robots]\ndefault = "a"\n[robots.patterns]\n"fixed*" = "f"\n')
    assert Backend().compensation("r", fleet.class_for("r")).pairer.delay.auto
    assert not Backend().compensation("fixed", fleet.class_for("fixed")).pairer.delay.auto
