"""Reference trajectories sampled at the control rate (heading fixed unless stated).

Paths are driven with time-optimal bang-bang speed profiles along the arc length: accelerate at
``acc``, cruise at ``v_max``, brake at ``acc``, never faster than the lateral-acceleration limit
allows on a curve (v ≤ √(a_lat·ρ)), and to a full stop at sharp corners (the star's vertices, the
ends of a straight run). Limits default to the TIGERs movement limits (v ≤ 2 m/s, a ≤ 3 m/s²).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Trajectory:
    name: str
    dt: float
    pos: np.ndarray
    """(N, 2) world position (m)"""
    heading: np.ndarray
    """(N,) world heading (rad)"""
    vel: np.ndarray
    """(N, 2) world velocity (m/s)"""
    omega: np.ndarray
    """(N,) yaw rate (rad/s)"""

    @property
    def n(self) -> int:
        return len(self.heading)

    @property
    def duration(self) -> float:
        return self.n * self.dt

    def describe(self) -> dict:
        speed = np.hypot(self.vel[:, 0], self.vel[:, 1])
        acc = np.diff(self.vel, axis=0) / self.dt
        extent = self.pos.max(axis=0) - self.pos.min(axis=0)
        return {
            "name": self.name,
            "duration_s": round(self.duration, 3),
            "extent_m": [round(float(e), 3) for e in extent],
            "v_max": round(float(speed.max()), 3),
            # p99: single samples at full stops/reversals carry sampling spikes, not real accelerations
            "a_p99": round(float(np.percentile(np.hypot(acc[:, 0], acc[:, 1]), 99)) if len(acc) else 0.0, 3),
            "omega_max": round(float(np.abs(self.omega).max()), 3),
        }


def _speed_profile(ds: float | np.ndarray, v_cap: np.ndarray, acc: float) -> np.ndarray:
    """Largest speed per path sample with |dv/dt| ≤ acc, v ≤ v_cap, starting and ending at rest.
    ``ds``: the step between samples, one number or one per step."""
    v = v_cap.copy()
    v[0] = v[-1] = 0.0
    step = np.broadcast_to(np.asarray(ds, dtype=float), (len(v) - 1,))
    for i in range(1, len(v)):  # acceleration pass: v² ≤ v_prev² + 2·a·ds
        v[i] = min(v[i], math.sqrt(v[i - 1] ** 2 + 2 * acc * step[i - 1]))
    for i in range(len(v) - 2, -1, -1):  # braking pass
        v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2 * acc * step[i]))
    return v


def _sample_path(name: str, pts: np.ndarray, v_cap: np.ndarray, acc: float, dt: float,
                 ds: float | np.ndarray) -> Trajectory:
    v = _speed_profile(ds, v_cap, acc)
    # time at each path sample: dt_i = ds / mean speed of the step (first step from rest)
    v_mid = 0.5 * (v[1:] + v[:-1])
    step_t = np.where(v_mid > 1e-9, ds / np.maximum(v_mid, 1e-9), 0.0)
    t_path = np.concatenate([[0.0], np.cumsum(step_t)])
    n = int(math.ceil(t_path[-1] / dt)) + 1
    t = np.arange(n) * dt
    x = np.interp(t, t_path, pts[:, 0])
    y = np.interp(t, t_path, pts[:, 1])
    pos = np.column_stack([x, y])
    # velocity = profile speed × unit tangent of the path segment being driven (exact at corners,
    # where differences of the sampled positions would cut the corner)
    seg = np.diff(pts, axis=0)
    tangent = seg / np.maximum(np.linalg.norm(seg, axis=1), 1e-12)[:, None]
    idx = np.clip(np.searchsorted(t_path, t, side="right") - 1, 0, len(seg) - 1)
    vel = np.interp(t, t_path, v)[:, None] * tangent[idx]
    return Trajectory(name, dt, pos, np.zeros(n), vel, np.zeros(n))


def from_path(
    points, *, name: str = "path", v_max: float = 2.0, acc: float = 3.0, a_lat: float = 2.5,
    stop_angle_deg: float = 45.0, closed: bool = False, laps: int = 1, dt: float = 0.01, ds: float = 0.002,
) -> Trajectory:
    """A trajectory along any path: the points (N, 2), in metres, resampled every ~``ds`` along the
    arc length, driven time-optimally from rest to rest under the limits (speed ``v_max``,
    acceleration ``acc``, lateral acceleration ``a_lat`` on curves: v ≤ √(a_lat·ρ)), with a full
    stop where the path turns by more than ``stop_angle_deg`` at one point (a corner). ``closed``
    joins the last point to the first; ``laps`` drives a closed path that many times. Heading fixed.
    """
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
        raise ValueError(f"points must be (N >= 2, 2), got shape {pts.shape}")
    if not np.isfinite(pts).all():
        raise ValueError("points must be finite")
    if min(v_max, acc, a_lat, dt, ds) <= 0 or laps < 1:
        raise ValueError("v_max, acc, a_lat, dt and ds must be > 0 and laps >= 1")
    if closed:
        pts = np.vstack([pts] * laps + [pts[:1]])
    elif laps != 1:
        raise ValueError("laps > 1 needs a closed path")
    keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-12])
    verts = pts[keep]
    if len(verts) < 2:
        raise ValueError("the path has no length")
    # turning angle at each interior vertex: corners are where the robot must stop
    seg = np.diff(verts, axis=0)
    heading = np.arctan2(seg[:, 1], seg[:, 0])
    turn = np.abs((np.diff(heading) + math.pi) % (2 * math.pi) - math.pi)
    corner = np.concatenate([[False], turn > math.radians(stop_angle_deg), [False]])
    # resample by arc length: a uniform grid of about ds, plus every corner exactly
    s_vert = np.concatenate([[0.0], np.cumsum(np.linalg.norm(seg, axis=1))])
    grid = np.linspace(0.0, s_vert[-1], max(2, int(math.ceil(s_vert[-1] / ds)) + 1))
    s_dense = np.union1d(grid, s_vert[corner])
    dense = np.column_stack([np.interp(s_dense, s_vert, verts[:, 0]), np.interp(s_dense, s_vert, verts[:, 1])])
    stop = np.isin(s_dense, s_vert[corner])
    # curvature from three consecutive samples (Menger): κ = 4·area / (|ab|·|bc|·|ca|)
    a, b, c = dense[:-2], dense[1:-1], dense[2:]
    cross = np.abs((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))
    denom = (np.linalg.norm(b - a, axis=1) * np.linalg.norm(c - b, axis=1) * np.linalg.norm(c - a, axis=1))
    kappa = np.concatenate([[0.0], 2.0 * cross / np.maximum(denom, 1e-15), [0.0]])
    v_cap = np.minimum(v_max, np.sqrt(a_lat / np.maximum(kappa, 1e-9)))
    v_cap[stop] = 0.0
    return _sample_path(name, dense - dense[0], v_cap, acc, dt, np.diff(s_dense))


def _densify(vertices: np.ndarray, ds: float) -> tuple[np.ndarray, np.ndarray]:
    """Points every ~ds along a polyline, and a mask of the original vertices."""
    pts, is_vertex = [vertices[0]], [True]
    for a, b in zip(vertices[:-1], vertices[1:]):
        k = max(1, int(round(np.linalg.norm(b - a) / ds)))
        for j in range(1, k + 1):
            pts.append(a + (b - a) * j / k)
            is_vertex.append(j == k)
    return np.array(pts), np.array(is_vertex)


def circle(diameter: float = 2.0, speed: float = 1.3, laps: float = 2.0, acc: float = 2.0, dt: float = 0.01) -> Trajectory:
    """Circle at constant speed (the thesis circle: 1.3 m/s, a_c = 1.69 m/s²), starting at rest."""
    r, ds = diameter / 2, 0.002
    length = 2 * math.pi * r * laps
    s = np.arange(0.0, length + ds / 2, ds)
    phi = s / r - math.pi / 2
    pts = np.column_stack([r * np.cos(phi), r * np.sin(phi) + r])
    return _sample_path("circle", pts, np.full(len(s), speed), acc, dt, ds)


def rounded_rectangle(
    width: float = 2.0, height: float = 1.5, corner: float = 0.4, v_max: float = 2.0, acc: float = 3.0,
    a_lat: float = 2.5, laps: int = 2, dt: float = 0.01,
) -> Trajectory:
    """Rectangle with quarter-circle corners ("curved rectangle"), corners at v ≤ √(a_lat·ρ)."""
    ds = 0.002
    w2, h2 = width / 2 - corner, height / 2 - corner
    segs: list[np.ndarray] = []
    caps: list[np.ndarray] = []
    v_corner = min(v_max, math.sqrt(a_lat * corner))
    centres = [(w2, -h2, -math.pi / 2), (w2, h2, 0.0), (-w2, h2, math.pi / 2), (-w2, -h2, math.pi)]
    start = np.array([-w2, -height / 2])
    cur = start
    for cx, cy, a0 in centres:
        # straight to the corner's start, then the quarter arc
        a_start = np.array([cx + corner * math.cos(a0), cy + corner * math.sin(a0)])
        L = np.linalg.norm(a_start - cur)
        k = max(1, int(L / ds))
        segs.append(cur + (a_start - cur) * (np.arange(1, k + 1) / k)[:, None])
        caps.append(np.full(k, v_max))
        n_arc = max(1, int(corner * math.pi / 2 / ds))
        ang = a0 + (math.pi / 2) * np.arange(1, n_arc + 1) / n_arc
        segs.append(np.column_stack([cx + corner * np.cos(ang), cy + corner * np.sin(ang)]))
        caps.append(np.full(n_arc, v_corner))
        cur = segs[-1][-1]
    L = np.linalg.norm(start - cur)
    k = max(1, int(L / ds))
    segs.append(cur + (start - cur) * (np.arange(1, k + 1) / k)[:, None])
    caps.append(np.full(k, v_max))
    one = np.vstack(segs)
    cap_one = np.concatenate(caps)
    pts = np.vstack([start[None, :]] + [one] * laps)
    v_cap = np.concatenate([[v_max]] + [cap_one] * laps)
    pts = pts + np.array([0.0, height / 2])  # start at the origin
    step = np.linalg.norm(np.diff(pts, axis=0), axis=1).mean()
    return _sample_path("rectangle", pts, v_cap, acc, dt, float(step))


def star(points: int = 5, outer: float = 1.0, inner: float = 0.4, v_max: float = 2.0, acc: float = 3.0,
         laps: int = 1, dt: float = 0.01) -> Trajectory:
    """Star polygon ~2·outer across: straight edges, a full stop at every vertex."""
    ds = 0.002
    k = np.arange(2 * points + 1)
    rad = np.where(k % 2 == 0, outer, inner)
    ang = math.pi / 2 + k * math.pi / points
    verts = np.column_stack([rad * np.cos(ang), rad * np.sin(ang)])
    verts = np.vstack([verts[:-1]] * laps + [verts[-1:]])
    pts, is_vertex = _densify(verts, ds)
    step = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).mean())
    v_cap = np.where(is_vertex, 0.0, v_max)
    pts = pts - pts[0]
    return _sample_path("star", pts, v_cap, acc, dt, step)


def back_and_forth(length: float = 2.0, runs: int = 2, v_max: float = 1.5, acc: float = 3.0, dt: float = 0.01) -> Trajectory:
    """Straight forward (+y) and back, ``runs`` times, stopping at each end."""
    ds = 0.002
    verts = [np.array([0.0, 0.0])]
    for _ in range(runs):
        verts += [np.array([0.0, length]), np.array([0.0, 0.0])]
    pts, is_vertex = _densify(np.array(verts), ds)
    return _sample_path("back_and_forth", pts, np.where(is_vertex, 0.0, v_max), acc, dt, ds)


def turn_in_place(angle: float = 2 * math.pi, omega_max: float = 0.3, alpha: float = 1.0, dt: float = 0.025) -> Trajectory:
    """A rotation in place (the ramp test): trapezoidal ω profile, no translation."""
    t_ramp = omega_max / alpha
    t_cruise = max(0.0, (angle - omega_max * t_ramp) / omega_max)
    total = 2 * t_ramp + t_cruise
    n = int(math.ceil(total / dt)) + 1
    t = np.arange(n) * dt
    w = np.minimum.reduce([np.full(n, omega_max), alpha * t, np.maximum(alpha * (total - t), 0.0)])
    heading = np.concatenate([[0.0], np.cumsum(0.5 * (w[1:] + w[:-1]) * dt)])
    return Trajectory("turn_in_place", dt, np.zeros((n, 2)), heading, np.zeros((n, 2)), w)


def _trapezoid(distance: float, peak: float, rate: float, dt: float) -> np.ndarray:
    """Speed samples that cover ``distance`` from rest to rest: accelerate at ``rate``, cruise at
    ``peak`` (or less, on a short leg), brake at ``rate``."""
    peak = min(peak, math.sqrt(distance * rate))
    t_ramp = peak / rate
    total = 2 * t_ramp + max(0.0, (distance - peak * t_ramp) / peak) if peak > 0 else 0.0
    t = np.arange(int(math.ceil(total / dt)) + 1) * dt
    return np.minimum.reduce([np.full(len(t), peak), rate * t, np.maximum(rate * (total - t), 0.0)])


def legs_and_turns(
    points, *, name: str = "legs_and_turns", v_max: float = 0.3, acc: float = 0.5, omega_max: float = 0.3,
    alpha: float = 1.0, closed: bool = False, laps: int = 1, dt: float = 0.025,
) -> Trajectory:
    """A skid-steer robot's path: facing the first leg, drive straight to the next point, stop, turn in
    place to face the leg after it, and so on (heading along the path). Each leg and each turn has a
    trapezoidal profile under its limits (``v_max``/``acc`` driving, ``omega_max``/``alpha`` turning).
    ``closed`` drives back to the first point and turns to the first leg's heading; ``laps`` repeats a
    closed path."""
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2 or not np.isfinite(pts).all():
        raise ValueError(f"points must be finite, shape (N >= 2, 2), got shape {pts.shape}")
    if min(v_max, acc, omega_max, alpha, dt) <= 0 or laps < 1 or (laps > 1 and not closed):
        raise ValueError("v_max, acc, omega_max, alpha and dt must be > 0, laps >= 1 (> 1 only when closed)")
    legs = np.diff(np.vstack([pts, pts[:1]]) if closed else pts, axis=0)
    legs = legs[np.linalg.norm(legs, axis=1) > 1e-12]
    if not len(legs):
        raise ValueError("the path has no length")
    headings = np.arctan2(legs[:, 1], legs[:, 0])
    speeds, rates = [], []
    for _ in range(laps):
        for i, leg in enumerate(legs):
            v = _trapezoid(float(np.linalg.norm(leg)), v_max, acc, dt)
            speeds.append(v)
            rates.append(np.zeros_like(v))
            if i + 1 < len(legs) or closed:
                turn = (headings[(i + 1) % len(legs)] - headings[i] + math.pi) % (2 * math.pi) - math.pi
                if abs(turn) > 1e-9:
                    w = math.copysign(1.0, turn) * _trapezoid(abs(turn), omega_max, alpha, dt)
                    speeds.append(np.zeros_like(w))
                    rates.append(w)
    speed, omega = np.concatenate(speeds), np.concatenate(rates)
    heading = headings[0] + np.concatenate([[0.0], np.cumsum(0.5 * (omega[1:] + omega[:-1]) * dt)])
    vel = np.stack([speed * np.cos(heading), speed * np.sin(heading)], axis=1)
    pos = pts[0] + np.concatenate([[[0.0, 0.0]], np.cumsum(0.5 * (vel[1:] + vel[:-1]) * dt, axis=0)])
    return Trajectory(name, dt, pos, heading, vel, omega)


def ssl_set() -> dict[str, Trajectory]:
    """The paper's three SSL trajectories (Fig. 4)."""
    return {"circle": circle(), "rectangle": rounded_rectangle(), "star": star()}
