"""SSL omni-wheel robot (TIGERs v2016 geometry) with wheel-level disturbances.

Frames: the robot's local frame is Sumatra's bot frame (x = right, y = forward) rotated by the
heading θ into the world; local velocity (vx, vy, ω). Wheel i sits at angle θ_i from local x.

Plant pipeline per 1 ms physics substep (the command is held over one 10 ms control tick):

    command ──▶ firmware acceleration limit ──▶ wheel targets D·v/r ──▶ per-wheel gain/offset error
      ──▶ first-order motor lag ──▶ forward kinematics (pinv(D), or weighted least squares when a
      wheel is blocked/dragging) ──▶ direction-dependent slip η ──▶ rotational non-linearity
      ──▶ pose integration.

Numbers and their sources: docs/sim_facts.md.
The per-substep loop uses plain floats: on 3- and 4-vectors numpy's per-call overhead would cost
more than the arithmetic.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Callable, Sequence

import numpy as np

WHEEL_ANGLES_DEG: tuple[float, ...] = (30.0, 150.0, 225.0, 315.0)
CONTACT_RADIUS = 0.076  # R: centre to wheel contact (m)
WHEEL_RADIUS = 0.025  # r (m)
RIGHT_REAR_WHEEL = 3  # the wheel at 315°: x > 0 (right), y < 0 (rear)


def wheel_matrix(angles_deg: Sequence[float] = WHEEL_ANGLES_DEG, contact_radius: float = CONTACT_RADIUS) -> np.ndarray:
    """D (4×3): wheel rim speed r·ω_i = −sin θ_i·vx + cos θ_i·vy + R·ω."""
    th = np.radians(np.asarray(angles_deg, dtype=float))
    return np.column_stack([-np.sin(th), np.cos(th), np.full(th.shape, contact_radius)])


def forward_matrix(D: np.ndarray, weights: Sequence[float] | None = None) -> np.ndarray:
    """M (3×4) with (vx, vy, ω) = M·(r·ω_wheels): least squares, optionally weighted.

    Unweighted this is pinv(D). With a blocked or dragging wheel its (zero) speed still pulls on the
    body with weight w < 1: M = (DᵀWD)⁻¹DᵀW.
    """
    if weights is None:
        return np.linalg.pinv(D)
    W = np.diag(np.asarray(weights, dtype=float))
    return np.linalg.solve(D.T @ W @ D, D.T @ W)


@dataclass(frozen=True)
class OmniDisturbance:
    """What makes the real robot differ from its kinematic model (all in the robot's local frame)."""

    wheel_gain: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    """achieved / commanded wheel speed (calibration error)"""
    wheel_offset: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    """rad/s lost or gained by a *turning* wheel (Coulomb-like: offset·tanh(ω/1 rad/s))"""
    slip_x: float = 1.0
    """ground-speed efficiency sideways (the real robot: about 0.75)"""
    slip_y_forward: float = 1.0
    """efficiency for vy > 0 (the real robot: about 0.9)"""
    slip_y_backward: float = 1.0
    """efficiency for vy < 0"""
    slip_w: float = 1.0
    """efficiency in rotation (the real robot: about 1.0)"""
    w_from_vy2: float = 0.0
    """rotational non-linearity: ω += w_from_vy2·vy² (rad/s per (m/s)²; Sumatra's hook used 0.5)"""
    w_from_vxvy: float = 0.0
    """ω += w_from_vxvy·vx·vy"""
    blocked_wheel: int | None = None
    """index of a wheel whose motor is dead (its speed is held at 0)"""
    blocked_weight: float = 0.2
    """how hard the dead wheel drags the body: 0 = free rolling (no effect), 1 = as a driven wheel"""
    slip_per_speed: float = 0.0
    """speed-dependent slip: the translational efficiency falls by this fraction per m/s of ground
    speed, η_xy ·= max(0, 1 − slip_per_speed·|v_xy|) (the faster, the more the wheels slip)"""

    def healthy(self) -> "OmniDisturbance":
        """The same robot with the failed wheel reconnected."""
        return replace(self, blocked_wheel=None)


#: the constant wheel disturbance used by the tracking experiment (sizes after docs/sim_facts.md:
#: sideways/forward slip of the real robot, a few % of per-wheel spread, Sumatra's ω += 0.5·vy²)
TRACKING_DISTURBANCE = OmniDisturbance(
    wheel_gain=(0.92, 1.06, 0.95, 1.04),
    wheel_offset=(1.5, -1.0, 0.0, 0.5),
    slip_x=0.75,
    slip_y_forward=0.9,
    slip_y_backward=0.95,
    slip_w=1.0,
    w_from_vy2=0.5,
)


@dataclass(frozen=True)
class OmniParams:
    dt: float = 0.01
    """control tick (s): 100 Hz"""
    substeps: int = 10
    """physics substeps per tick (1 ms)"""
    motor_tau: float = 0.025
    """first-order wheel speed lag (s) [assumption, docs/sim_facts.md: 0.02–0.03]"""
    acc_max_xy: float = 10.0
    """firmware cap on the change of the xy command (m/s²)"""
    acc_max_w: float = 100.0
    """firmware cap on the change of the ω command (rad/s²)"""
    angles_deg: tuple[float, ...] = WHEEL_ANGLES_DEG
    contact_radius: float = CONTACT_RADIUS
    wheel_radius: float = WHEEL_RADIUS
    disturbance: OmniDisturbance = field(default_factory=OmniDisturbance)


class OmniRobot:
    """The physical robot: holds the true pose and wheel speeds; no delays, no sensing.

    ``schedule`` (optional, see :mod:`ffcomp.sim.schedules`) changes the disturbance while the robot
    drives: before every tick the plant asks it for the disturbance at its driven time ``t_driven``
    (seconds of ticks stepped since construction; ``reset`` moves the robot, not the clock).
    """

    n_axes = 3

    def __init__(self, params: OmniParams | None = None, schedule: Callable[[float], OmniDisturbance] | None = None) -> None:
        self.params = params or OmniParams()
        p = self.params
        self._D = wheel_matrix(p.angles_deg, p.contact_radius)
        self._Dl = self._D.tolist()
        self._h = p.dt / p.substeps
        self._lag = 1.0 - math.exp(-self._h / p.motor_tau) if p.motor_tau > 0 else 1.0
        self._M_key: tuple | None = None
        self.schedule = schedule
        self.t_driven = 0.0
        self.set_disturbance(schedule(0.0) if schedule is not None else p.disturbance)
        self.reset()

    # ----------------------------------------------------------------------- configuration
    def set_disturbance(self, dist: OmniDisturbance) -> None:
        """Change the robot (e.g. a wheel fails or is repaired) without moving it."""
        self.disturbance = dist
        key = (dist.blocked_wheel, dist.blocked_weight)
        if key == self._M_key:  # a schedule changes gains every tick: keep the solve for wheel changes
            return
        weights = None
        if dist.blocked_wheel is not None:
            weights = [1.0] * len(self._Dl)
            weights[dist.blocked_wheel] = dist.blocked_weight
        self._M = forward_matrix(self._D, weights).tolist()
        self._M_key = key

    def reset(self, x: float = 0.0, y: float = 0.0, theta: float = 0.0) -> None:
        self.x, self.y, self.theta = float(x), float(y), float(theta)
        self._cmd_lim = [0.0, 0.0, 0.0]
        self._wheels = [0.0] * len(self._Dl)  # rim speeds r·ω_i (m/s)
        self.v_local = (0.0, 0.0, 0.0)

    @property
    def pose(self) -> tuple[float, float, float]:
        return (self.x, self.y, self.theta)

    # ----------------------------------------------------------------------- physics
    def step(self, cmd: Sequence[float]) -> None:
        """Advance one control tick with the local velocity command (vx, vy, ω) held."""
        if self.schedule is not None:
            self.set_disturbance(self.schedule(self.t_driven))
        self.t_driven += self.params.dt
        p, d = self.params, self.disturbance
        h, lag = self._h, self._lag
        r = p.wheel_radius
        dxy, dw = p.acc_max_xy * h, p.acc_max_w * h
        tx, ty, tw = float(cmd[0]), float(cmd[1]), float(cmd[2])
        Dl, M, wheels = self._Dl, self._M, self._wheels
        gain, offset, blocked = d.wheel_gain, d.wheel_offset, d.blocked_wheel
        cl = self._cmd_lim
        x, y, th = self.x, self.y, self.theta
        vx = vy = w = 0.0
        for _ in range(p.substeps):
            # firmware acceleration limit on the command (xy as a vector, ω separately)
            ex, ey = tx - cl[0], ty - cl[1]
            n = math.hypot(ex, ey)
            if n > dxy:
                ex, ey = ex * dxy / n, ey * dxy / n
            cl[0] += ex
            cl[1] += ey
            cl[2] += max(-dw, min(dw, tw - cl[2]))
            # wheels: target from the ideal model, disturbed, then the motor lag
            for i, row in enumerate(Dl):
                target_w = (row[0] * cl[0] + row[1] * cl[1] + row[2] * cl[2]) / r  # rad/s
                target_w = gain[i] * target_w + offset[i] * math.tanh(target_w)
                if i == blocked:
                    target_w = 0.0
                wheels[i] += (target_w * r - wheels[i]) * lag
            # body velocity from the wheels (least squares), slip and the rotational non-linearity
            vx = sum(M[0][i] * wheels[i] for i in range(4))
            vy = sum(M[1][i] * wheels[i] for i in range(4))
            w = sum(M[2][i] * wheels[i] for i in range(4))
            vx *= d.slip_x
            vy *= d.slip_y_forward if vy > 0 else d.slip_y_backward
            if d.slip_per_speed:
                eta = max(0.0, 1.0 - d.slip_per_speed * math.hypot(vx, vy))
                vx, vy = vx * eta, vy * eta
            w = w * d.slip_w + d.w_from_vy2 * vy * vy + d.w_from_vxvy * vx * vy
            # pose (semi-implicit: heading first, then translate in the new heading)
            th += w * h
            c, s = math.cos(th), math.sin(th)
            x += (c * vx - s * vy) * h
            y += (s * vx + c * vy) * h
        self.x, self.y, self.theta = x, y, th
        self.v_local = (vx, vy, w)


def body_velocity(cmd: Sequence[float], dist: OmniDisturbance, params: OmniParams | None = None) -> np.ndarray:
    """Steady-state local velocity the plant reaches for a constant command (no lag, no limits)."""
    p = params or OmniParams()
    D = wheel_matrix(p.angles_deg, p.contact_radius)
    weights = None
    if dist.blocked_wheel is not None:
        weights = np.ones(len(D))
        weights[dist.blocked_wheel] = dist.blocked_weight
    M = forward_matrix(D, weights)
    target = D @ np.asarray(cmd, dtype=float) / p.wheel_radius
    target = np.asarray(dist.wheel_gain) * target + np.asarray(dist.wheel_offset) * np.tanh(target)
    if dist.blocked_wheel is not None:
        target[dist.blocked_wheel] = 0.0
    vx, vy, w = M @ (target * p.wheel_radius)
    vx *= dist.slip_x
    vy *= dist.slip_y_forward if vy > 0 else dist.slip_y_backward
    if dist.slip_per_speed:
        eta = max(0.0, 1.0 - dist.slip_per_speed * math.hypot(vx, vy))
        vx, vy = vx * eta, vy * eta
    w = w * dist.slip_w + dist.w_from_vy2 * vy * vy + dist.w_from_vxvy * vx * vy
    return np.array([vx, vy, w])
