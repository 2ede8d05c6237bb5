"""Tracked (skid-steer) robot, Team Hector's taurob tracker, on flat ground or a ramp.

Body frame: x forward, y left; heading ψ in the world (the ramp plane, flattened to 2-D).

Per physics substep:

    command (v, ω) ──▶ acceleration limit ──▶ track speeds v_R,L = v ± ω·B/2 (the controller's
    nominal model) ──▶ first-order track lag ──▶ skid kinematics with an ICR factor χ
    (ω = (v_R − v_L)/(χ·B)) and longitudinal track slip ──▶ on a ramp: heading-dependent
    downhill sliding and a gravity yaw moment ──▶ pose.

The tracks themselves can never move the body sideways: on flat ground the lateral body velocity
is exactly zero. Gravity on the ramp is what pushes it sideways.

Ramp model (constants from sim_facts.md table B, which marks them as assumptions):
β = ψ − ψ_s is the heading relative to uphill; the downhill direction has the body components
(−cos β, sin β).

* creep toward downhill while the tracks skid, at the rate  r = κ·g·sin θ_s·(c0 + c1·min(1, |ω|/ω_max)):
  - isotropic (the default): r along the downhill direction, i.e. −r·cos β along body x and r·sin β
    along body y. The paper (§4.2) reports that its rubber-tracked robot slides downhill on a slope
    while moving, whichever way it faces; while the tracks skid their contact patches already slide,
    and sliding friction acts alike in every direction, so the slope's pull is resisted no more along
    the body than across it.
  - anisotropic (sim_facts' proposal, `kappa_long` set): r·sin β along body y, but along body x only
    a constant −κ_l·g·sin θ_s·cos β (sim_facts gives a rationale for the lateral term only);
* a yaw moment turning the front downhill: Δω = c_w·g·sin θ_s·sin β  [assumption: the centre of
  mass sits ahead of the turning centre];
* IMU: pitch = asin(sin θ_s·cos β), roll = asin(sin θ_s·sin β / cos pitch), plus noise.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

G = 9.81


@dataclass(frozen=True)
class Ramp:
    slope_deg: float = 18.0
    """incline θ_s (the paper's ramp: 15–20°)"""
    uphill: float = math.pi / 2
    """world direction ψ_s of the fall line, uphill (rad)"""
    kappa: float = 0.01
    """creep time constant κ (s)"""
    c0: float = 0.3
    """creep without turning (share of the full-turn creep)"""
    c1: float = 1.0
    """extra creep at full yaw rate"""
    kappa_long: float | None = None
    """None (the default, the headline model): isotropic creep, the same rate along the body as across
    it (the paper, §4.2: the robot slides downhill whichever way it faces). A float: sim_facts' table B
    proposal, a constant longitudinal creep time constant κ_l (s) independent of the yaw rate (there
    0.005 s, given without a source); 0.0 removes the longitudinal creep (the experiments' oracle)."""
    yaw_gain: float = 0.01
    """gravity yaw moment c_w (s): Δω = c_w·g·sin θ_s·sin β"""

    @property
    def isotropic(self) -> bool:
        return self.kappa_long is None

    def creep_rates(self, omega: float, omega_max: float) -> tuple[float, float]:
        """(longitudinal, lateral) creep speeds (m/s) toward downhill, before projecting on the body axes."""
        lateral = self.kappa * self.g_slope * (self.c0 + self.c1 * min(1.0, abs(omega) / omega_max))
        longitudinal = lateral if self.kappa_long is None else self.kappa_long * self.g_slope
        return longitudinal, lateral

    @property
    def g_slope(self) -> float:
        return G * math.sin(math.radians(self.slope_deg))

    def attitude(self, heading: float) -> tuple[float, float]:
        """(roll, pitch) of a robot with this heading on the ramp."""
        s = math.sin(math.radians(self.slope_deg))
        beta = heading - self.uphill
        pitch = math.asin(s * math.cos(beta))
        roll = math.asin(max(-1.0, min(1.0, s * math.sin(beta) / math.cos(pitch))))
        return roll, pitch


FLAT = Ramp(slope_deg=0.0)


@dataclass(frozen=True)
class TrackedParams:
    dt: float = 0.025
    """control tick (s): 40 Hz"""
    substeps: int = 5
    track_separation: float = 0.4875
    """B (m), taurob URDF"""
    icr_factor: float = 1.3
    """χ: effective track separation χ·B (Martínez 2005 concept; value an assumption)"""
    track_slip: float = 0.05
    """longitudinal track slip (share of track speed lost) [assumption]"""
    track_tau: float = 0.05
    """first-order track speed lag (s) [assumption]"""
    acc_max: float = 1.0
    """command acceleration limit (m/s²)"""
    alpha_max: float = 2.0
    """command yaw acceleration limit (rad/s²)"""
    omega_max: float = 0.3
    """the yaw rate the creep model is normalised to (rad/s), the joystick profile's maximum"""
    ramp: Ramp = FLAT


class TrackedRobot:
    n_axes = 2  # (v, ω)

    def __init__(self, params: TrackedParams | None = None) -> None:
        self.params = params or TrackedParams()
        p = self.params
        self._h = p.dt / p.substeps
        self._lag = 1.0 - math.exp(-self._h / p.track_tau) if p.track_tau > 0 else 1.0
        self.reset()

    def reset(self, x: float = 0.0, y: float = 0.0, heading: float = 0.0) -> None:
        self.x, self.y, self.theta = float(x), float(y), float(heading)
        self._cmd = [0.0, 0.0]
        self._tracks = [0.0, 0.0]  # right, left (m/s)
        self.v_body = (0.0, 0.0, 0.0)  # (forward, lateral, ω)

    @property
    def pose(self) -> tuple[float, float, float]:
        return (self.x, self.y, self.theta)

    def attitude(self) -> tuple[float, float]:
        return self.params.ramp.attitude(self.theta)

    def step(self, cmd: Sequence[float]) -> None:
        """Advance one control tick with the command (v, ω) held."""
        p, ramp = self.params, self.params.ramp
        h, lag = self._h, self._lag
        half_b = 0.5 * p.track_separation
        dv, dw = p.acc_max * h, p.alpha_max * h
        tv, tw = float(cmd[0]), float(cmd[1])
        c = self._cmd
        tr = self._tracks
        g_s = ramp.g_slope
        x, y, th = self.x, self.y, self.theta
        v = lat = w = 0.0
        for _ in range(p.substeps):
            c[0] += max(-dv, min(dv, tv - c[0]))
            c[1] += max(-dw, min(dw, tw - c[1]))
            tr[0] += (c[0] + c[1] * half_b - tr[0]) * lag
            tr[1] += (c[0] - c[1] * half_b - tr[1]) * lag
            v = (1.0 - p.track_slip) * 0.5 * (tr[0] + tr[1])
            w = (tr[0] - tr[1]) / (p.icr_factor * p.track_separation)
            lat = 0.0
            if g_s:
                beta = th - ramp.uphill
                sb, cb = math.sin(beta), math.cos(beta)
                lon_rate, lat_rate = ramp.creep_rates(w, p.omega_max)
                lat = lat_rate * sb
                v -= lon_rate * cb
                w += ramp.yaw_gain * g_s * sb
            th += w * h
            cs, sn = math.cos(th), math.sin(th)
            x += (cs * v - sn * lat) * h
            y += (sn * v + cs * lat) * h
        self.x, self.y, self.theta = x, y, th
        self.v_body = (v, lat, w)
