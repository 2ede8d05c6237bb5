"""The closed loop: team AI ⇄ (delay) ⇄ robot, one control tick at a time.

Per tick k at AI time t_k:

1. the robot side captures a (noisy) frame; the frame captured ``n_meas`` ticks ago arrives and is
   stamped with t_k; the AI's velocity estimator turns frames into velocity samples, which go to
   ``Compensation.observe`` with their own stamps;
2. the AI's motion layer (a *driver*) computes v_des for this tick (reference, heading controller,
   optional feedback), a_des (the *planned* acceleration of the trajectory in the same frame — not a
   finite difference of v_des, which would turn vision noise on the heading into acceleration
   noise of ~2 m/s² and flood the learner's input space), and extras (IMU);
   ``Compensation.predict`` → v_cmd;
3. v_cmd enters the radio FIFO; the robot executes the command sent ``n_cmd`` ticks ago for one tick.

So a command sent at t is answered by the velocity stamped t + τ with τ = (n_cmd + n_meas)·dt.
The clock runs on across iterations (stamps stay monotonic, so no stale command can pair).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from ffcomp.sim.ai import Compensation
from ffcomp.sim.baselines import PDFeedback
from ffcomp.sim.sensing import DelayLine, Frame, PoseNoise, VelocityEstimator, VelocitySample, wrap
from ffcomp.sim.trajectories import Trajectory


class Plant(Protocol):
    n_axes: int
    pose: tuple[float, float, float]

    def reset(self, x: float, y: float, heading: float) -> None: ...
    def step(self, cmd) -> None: ...


class RobotSide:
    """Robot, radio and camera/SLAM: everything on the far side of the delay."""

    def __init__(
        self, plant, dt: float, n_cmd: int, n_meas: int, rng: np.random.Generator,
        sigma_xy: float, sigma_theta: float, sigma_imu: float = 0.0, imu: bool = False,
    ) -> None:
        self.plant, self.dt = plant, dt
        self.n_cmd, self.n_meas = n_cmd, n_meas
        self.rng = rng
        self.noise = PoseNoise(rng, sigma_xy, sigma_theta)
        self.sigma_imu, self.imu = sigma_imu, imu
        self._cmd_line = DelayLine(n_cmd)
        self._meas_line = DelayLine(n_meas)
        self._zero = [0.0] * plant.n_axes

    def reset(self, pose: tuple[float, float, float]) -> None:
        self.plant.reset(*pose)
        self._cmd_line.clear()
        self._meas_line.clear()

    def capture(self, t_ai: float) -> Frame | None:
        """Take this tick's frame; return the one that reaches the AI now (stamped on arrival)."""
        measured = self.noise.measure(self.plant.pose)
        imu: tuple[float, ...] = ()
        if self.imu:
            roll, pitch = self.plant.attitude()
            if self.sigma_imu:
                n = self.rng.standard_normal(2)
                roll, pitch = roll + self.sigma_imu * n[0], pitch + self.sigma_imu * n[1]
            imu = (roll, pitch)
        arrived = self._meas_line.push((measured, imu))
        if arrived is None:
            return None
        return Frame(t_ai, arrived[0], arrived[1])

    def actuate(self, v_cmd) -> None:
        """Send v_cmd; the robot runs one tick on the command sent n_cmd ticks ago."""
        active = self._cmd_line.push(v_cmd)
        self.plant.step(self._zero if active is None else active)


class Driver(Protocol):
    """The team AI's motion layer for one robot type."""

    n_axes: int
    traj: Trajectory

    def reset(self) -> None: ...
    def on_frame(self, frame: Frame, t_rel: float) -> None: ...
    def on_velocity(self, sample: VelocitySample, t_rel: float) -> None: ...
    def command(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        """(v_des, a_des, feedback correction, extra inputs) in the robot frame for tick k."""


def _difference(v: np.ndarray, dt: float) -> np.ndarray:
    """Backward difference along the first axis, zero at the first sample (the plan starts at rest)."""
    out = np.zeros_like(v)
    out[1:] = np.diff(v, axis=0) / dt
    return out


def planned_acceleration(traj: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """(world acceleration (N, 2), yaw acceleration (N,)) of the noise-free plan."""
    return _difference(traj.vel, traj.dt), _difference(traj.omega, traj.dt)


class OmniDriver:
    """SSL AI: reference velocity in the robot frame at the measured heading, heading P-controller.

    The heading is held fixed, as in the paper, by ω = ω_ref + k_θ·(θ_ref − θ_meas), where θ_meas is
    the latest (delayed) measured heading; the gain is small enough to stay stable through 100 ms.
    """

    n_axes = 3

    def __init__(self, traj: Trajectory, tau: float, heading_gain: float = 3.0, feedback: PDFeedback | None = None) -> None:
        self.traj, self.tau, self.heading_gain, self.feedback = traj, tau, heading_gain, feedback
        self._n_tau = int(round(tau / traj.dt))
        self._acc_world, self._alpha = planned_acceleration(traj)
        self.reset()

    def reset(self) -> None:
        self.pose: tuple[float, float, float] | None = None
        self.vel: tuple[float, float, float] | None = None
        self.vel_stamp: float | None = None

    def on_frame(self, frame: Frame, t_rel: float) -> None:
        self.pose = frame.pose

    def on_velocity(self, sample: VelocitySample, t_rel: float) -> None:
        self.vel, self.vel_stamp = sample.v_local, t_rel

    def command(self, k: int):
        tr = self.traj
        i = min(k, tr.n - 1)
        moving = k < tr.n
        v_world = tr.vel[i] if moving else np.zeros(2)
        a_world = self._acc_world[i] if moving else np.zeros(2)
        theta = tr.heading[0] if self.pose is None else self.pose[2]
        w = (tr.omega[i] if moving else 0.0) + self.heading_gain * wrap(tr.heading[max(i - self._n_tau, 0)] - theta)
        fb_world = np.zeros(2)
        if self.feedback is not None:
            fb_world = self.feedback.correction(k * tr.dt, self.pose, self.vel, self.vel_stamp)
        c, s = math.cos(theta), math.sin(theta)

        def local(v: np.ndarray) -> tuple[float, float]:
            return (c * v[0] + s * v[1], -s * v[0] + c * v[1])

        v_des = np.array([*local(v_world), w])
        a_des = np.array([*local(a_world), self._alpha[i] if moving else 0.0])
        fb = np.array([*local(fb_world), 0.0])
        return v_des, a_des, fb, None


class TrackedDriver:
    """Tracked robot's motion layer: replays (v, ω) of the trajectory; extras = IMU (roll, pitch)."""

    n_axes = 2

    def __init__(self, traj: Trajectory, use_imu: bool) -> None:
        self.traj, self.use_imu = traj, use_imu
        th = traj.heading
        forward = traj.vel[:, 0] * np.cos(th) + traj.vel[:, 1] * np.sin(th)
        self._acc = np.stack([_difference(forward, traj.dt), _difference(traj.omega, traj.dt)], axis=1)
        self.reset()

    def reset(self) -> None:
        self.imu: tuple[float, ...] = (0.0, 0.0)

    def on_frame(self, frame: Frame, t_rel: float) -> None:
        if frame.imu:
            self.imu = frame.imu

    def on_velocity(self, sample: VelocitySample, t_rel: float) -> None:
        pass

    def command(self, k: int):
        tr = self.traj
        if k < tr.n:
            th = tr.heading[k]
            v = float(tr.vel[k] @ np.array([math.cos(th), math.sin(th)]))
            v_des = np.array([v, tr.omega[k]])
            a_des = self._acc[k].copy()
        else:
            v_des = a_des = np.zeros(2)
        return v_des, a_des, np.zeros(2), (np.array(self.imu) if self.use_imu else None)


@dataclass
class IterationLog:
    """Everything one iteration produced (AI-side arrays per tick, plus the true poses)."""

    dt: float
    n_traj: int
    """ticks that follow the trajectory (the rest is the standstill tail)"""
    n_cmd: int
    t: np.ndarray
    v_des: np.ndarray
    v_cmd: np.ndarray
    fb: np.ndarray
    pose: np.ndarray
    """(N + 1, 3) true poses at the tick boundaries"""
    ref_pos: np.ndarray
    ref_heading: np.ndarray
    learning: bool
    stats: dict = field(default_factory=dict)

    @property
    def delta_v(self) -> np.ndarray:
        return self.v_cmd - self.v_des - self.fb


class IterationRunner:
    """One iteration, tick by tick (so that a fleet can be stepped in lockstep)."""

    def __init__(self, robot: RobotSide, driver: Driver, comp: Compensation, t0: float, *, learning: bool,
                 tail: float = 0.6, start_pose: tuple[float, float, float] | None = None, n_ticks: int | None = None):
        tr = driver.traj
        self.robot, self.driver, self.comp, self.t0, self.learning = robot, driver, comp, t0, learning
        self.dt = tr.dt
        self.n = max(n_ticks or 0, self.ticks_for(tr, tail))
        axes = self.axes = driver.n_axes
        if start_pose is None:
            start_pose = (float(tr.pos[0, 0]), float(tr.pos[0, 1]), float(tr.heading[0]))
        robot.reset(start_pose)
        driver.reset()
        self.estimator = VelocityEstimator(self.dt)
        comp.set_learning(learning)
        n = self.n
        self.t_log = np.empty(n)
        self.v_des_log = np.empty((n, axes))
        self.v_cmd_log = np.empty((n, axes))
        self.fb_log = np.empty((n, axes))
        self.pose_log = np.empty((n + 1, 3))
        self.k = 0

    @staticmethod
    def ticks_for(traj: Trajectory, tail: float = 0.6) -> int:
        """Ticks one pass of ``traj`` takes, the standstill ``tail`` included."""
        return traj.n + int(math.ceil(tail / traj.dt))

    @property
    def done(self) -> bool:
        return self.k >= self.n

    def _measured(self, v_local: tuple[float, float, float]) -> np.ndarray:
        # the tracked robot's axes are (forward, ω): its lateral speed is not an output
        return np.array((v_local[0], v_local[2]) if self.axes == 2 else v_local)

    def step(self) -> None:
        k, robot, driver, comp = self.k, self.robot, self.driver, self.comp
        t = self.t0 + k * self.dt
        self.pose_log[k] = robot.plant.pose
        frame = robot.capture(t)
        if frame is not None:
            driver.on_frame(frame, t - self.t0)
            for sample in self.estimator.push(frame):
                driver.on_velocity(sample, sample.stamp - self.t0)
                comp.observe(sample.stamp, self._measured(sample.v_local))
        v_des, a_des, fb, extra = driver.command(k)
        v_cmd = np.asarray(comp.predict(t, v_des, a_des, extra), dtype=float) + fb
        robot.actuate(v_cmd.tolist())
        self.t_log[k] = t
        self.v_des_log[k] = v_des
        self.v_cmd_log[k] = v_cmd
        self.fb_log[k] = fb
        self.k += 1

    def finish(self) -> IterationLog:
        tr, n = self.driver.traj, self.n
        self.pose_log[n] = self.robot.plant.pose
        ref_pos = np.vstack([tr.pos, np.repeat(tr.pos[-1:], n - tr.n, axis=0)])
        ref_heading = np.concatenate([tr.heading, np.repeat(tr.heading[-1:], n - tr.n)])
        return IterationLog(self.dt, tr.n, self.robot.n_cmd, self.t_log, self.v_des_log, self.v_cmd_log, self.fb_log,
                            self.pose_log, ref_pos, ref_heading, self.learning, self.comp.take_stats())


def run_iteration(
    robot: RobotSide, driver: Driver, comp: Compensation, t0: float, *, learning: bool,
    tail: float = 0.6, start_pose: tuple[float, float, float] | None = None,
) -> IterationLog:
    """Drive the trajectory once from its start pose; AI time starts at t0."""
    runner = IterationRunner(robot, driver, comp, t0, learning=learning, tail=tail, start_pose=start_pose)
    while not runner.done:
        runner.step()
    return runner.finish()
