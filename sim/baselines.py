"""Baselines on the AI side: no compensation, and a PD feedback controller through the same delay.

The PD controller is the usual AI position controller, made as fair as a delay allows: it compares
the latest measured pose with the reference the robot was executing when that pose was taken
(``τ`` earlier), and the latest measured velocity with the reference velocity at its stamp − τ, and
adds ``kp·e_pos + kd·e_vel`` (world frame, then rotated into the robot frame) to the feedforward
command. What it cannot do is act before the error has been seen: its corrections arrive 100 ms late.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ffcomp.sim.trajectories import Trajectory


@dataclass(frozen=True)
class PDGains:
    kp: float = 3.0
    """position gain (1/s)"""
    kd: float = 0.3
    """velocity-error gain (dimensionless)"""


class PDFeedback:
    """xy feedback on pose and velocity errors; the heading loop is the AI's heading controller."""

    def __init__(self, traj: Trajectory, tau: float, gains: PDGains = PDGains()) -> None:
        self.traj, self.tau, self.gains = traj, tau, gains

    def _ref_index(self, t_rel: float) -> int:
        return int(min(max(round(t_rel / self.traj.dt), 0), self.traj.n - 1))

    def correction(
        self, t_rel: float, pose: tuple[float, float, float] | None, vel: tuple[float, float, float] | None,
        vel_stamp_rel: float | None,
    ) -> np.ndarray:
        """World-frame velocity correction (vx, vy) from the latest measurements (None → none yet)."""
        out = np.zeros(2)
        if pose is not None:
            i = self._ref_index(t_rel - self.tau)
            out += self.gains.kp * (self.traj.pos[i] - np.asarray(pose[:2]))
        if vel is not None and vel_stamp_rel is not None:
            i = self._ref_index(vel_stamp_rel - self.tau)
            # vel is in the robot frame; the heading is the measured one
            th = pose[2] if pose is not None else 0.0
            c, s = math.cos(th), math.sin(th)
            vw = np.array([c * vel[0] - s * vel[1], s * vel[0] + c * vel[1]])
            out += self.gains.kd * (self.traj.vel[i] - vw)
        return out
