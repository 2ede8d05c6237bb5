"""What an iteration is scored by. All errors use the simulator's true motion (not the noisy
estimate the learner sees), lined up with the command that caused it (n_cmd ticks later)."""
from __future__ import annotations

import math

import numpy as np

from ffcomp.sim.loop import IterationLog


def true_interval_velocity(log: IterationLog) -> np.ndarray:
    """(N, 3) mean velocity over each tick in the robot frame: (x, y, ω) local."""
    p = log.pose
    d = np.diff(p, axis=0) / log.dt
    mid = p[:-1, 2] + 0.5 * np.diff(p[:, 2])
    c, s = np.cos(mid), np.sin(mid)
    return np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]])


def velocity_errors(log: IterationLog, axes: tuple[int, ...]) -> np.ndarray:
    """e_k = v_true(k + n_cmd) − v_des(k) for the trajectory's ticks; columns = the chosen axes."""
    v = true_interval_velocity(log)[:, list(axes)]
    k = np.arange(min(log.n_traj, len(v) - log.n_cmd))
    return v[k + log.n_cmd] - log.v_des[k]


def rmse(e: np.ndarray) -> list[float]:
    return [float(x) for x in np.sqrt(np.mean(e * e, axis=0))]


def omni_metrics(log: IterationLog) -> dict:
    e = velocity_errors(log, (0, 1, 2))
    k = np.arange(min(log.n_traj, len(log.pose) - log.n_cmd))
    pos_err = np.linalg.norm(log.pose[k + log.n_cmd, :2] - log.ref_pos[k], axis=1)
    head_err = np.degrees(np.abs((log.pose[k + log.n_cmd, 2] - log.ref_heading[k] + math.pi) % (2 * math.pi) - math.pi))
    r = rmse(e)
    return {
        "vel_rmse": r,  # vx, vy (m/s), ω (rad/s)
        "vel_rmse_xy": float(math.hypot(r[0], r[1])),
        "pos_err_rms": float(np.sqrt(np.mean(pos_err ** 2))),
        "pos_err_max": float(pos_err.max()),
        "pos_err_end": float(np.linalg.norm(log.pose[-1, :2] - log.ref_pos[-1])),
        "heading_err_rms_deg": float(np.sqrt(np.mean(head_err ** 2))),
        "heading_err_max_deg": float(head_err.max()),
        "dv_mean_abs": [float(x) for x in np.mean(np.abs(log.delta_v[: log.n_traj]), axis=0)],
    }


def tracked_metrics(log: IterationLog, uphill: float) -> dict:
    """Drift of a turn in place: displacement, its downhill part, yaw-rate error, heading error."""
    e = velocity_errors(log, (0, 2))
    start, end = log.pose[0], log.pose[-1]
    disp = end[:2] - start[:2]
    downhill = -(disp @ np.array([math.cos(uphill), math.sin(uphill)]))
    turned = end[2] - start[2]
    target = log.ref_heading[-1] - log.ref_heading[0]
    v_true = true_interval_velocity(log)
    return {
        "drift_m": float(np.linalg.norm(disp)),
        "drift_downhill_m": float(downhill),
        "vel_rmse": rmse(e),  # v (m/s), ω (rad/s)
        "yaw_rate_rmse": rmse(e)[1],
        "lateral_speed_rms": float(np.sqrt(np.mean(v_true[: log.n_traj, 1] ** 2))),
        "heading_err_end_deg": float(math.degrees(turned - target)),
        "dv_mean_abs": [float(x) for x in np.mean(np.abs(log.delta_v[: log.n_traj]), axis=0)],
    }
