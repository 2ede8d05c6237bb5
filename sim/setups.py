"""The two robots as the experiments use them: plant, link, sensing, and the compensation.

The compensation is what users get: the shipped presets (``ffcomp.service.presets``: ``ssl_omni``
for the SSL robot, ``tracked`` for the tracked one), with the learner chosen by the controller's
name. A few controllers change a setting to reproduce a claim of the paper or to show an option;
:data:`VARIANTS` lists each with its reason, and every experiment's JSON carries them.
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from ffcomp.service.config import RobotClass, preset_class
from ffcomp.sim.ai import Compensation, LocalCompensation, NoCompensation
from ffcomp.sim.baselines import PDFeedback, PDGains
from ffcomp.sim.loop import OmniDriver, RobotSide, TrackedDriver
from ffcomp.sim.omni import OmniDisturbance, OmniParams, OmniRobot
from ffcomp.sim.tracked import Ramp, TrackedParams, TrackedRobot
from ffcomp.sim.trajectories import Trajectory

LEARNERS = ("lwpr", "sogp", "rls")
BASELINES = ("none", "pd")
PRESETS = {"ssl": "ssl_omni", "tracked": "tracked"}


@dataclass(frozen=True)
class Variant:
    learner: str
    params: dict[str, Any]
    why: str


#: controllers that change a preset's learner parameters, and why
VARIANTS: dict[str, Variant] = {
    "lwpr_fast": Variant("lwpr", {"init_lambda": 0.99, "final_lambda": 0.99},
                         "the paper tuned LWPR's forgetting for the malfunction run: λ held at 0.99"),
    "sogp_forget": Variant("sogp", {"forgetting": 5e-4},
                           "SOGP's optional forgetting (not in the paper), memory ≈ 2000 updates"),
    "rls_otl": Variant("rls", {"lam": 0.99, "delta": 1.0, "forgetting": "exponential"},
                       "RLS exactly as OTL ships it: exponential forgetting, its code default λ = 0.99"),
}


def controller_class(robot: str, controller: str, use_imu: bool = True) -> RobotClass:
    """The robot class a learning controller runs with: the robot's preset, its learner, and the
    variant's parameters if it is one. The tracked robot without IMU drops the preset's two extra
    inputs (roll, pitch) and their bounds: the ramp experiment compares both."""
    preset = PRESETS[robot]
    v = VARIANTS.get(controller)
    learner = v.learner if v else controller
    base = preset_class(preset, learner)
    settings = None
    if robot == "tracked" and not use_imu:
        s = base.settings
        settings = {"n_extra": 0, "input_bounds": list(np.asarray(s.input_bounds, dtype=float)[: s.n_in - s.n_extra])}
    params = {**base.params, **v.params} if v else None
    if params is None and settings is None:
        return base
    return preset_class(preset, learner, params=params, settings=settings,
                        name=f"{robot}_{controller}{'' if use_imu or robot != 'tracked' else '_noimu'}")


def describe_controllers(robot: str, controllers, use_imu: bool = True) -> dict[str, Any]:
    """For an experiment's JSON: per learning controller its preset, learner, params and settings,
    and what it changes against the preset (with the reason)."""
    out: dict[str, Any] = {}
    for c in controllers:
        if c in BASELINES:
            continue
        cls = controller_class(robot, c, use_imu)
        out[c] = {"preset": PRESETS[robot], **cls.config_dict(),
                  "deviation": ({"params": VARIANTS[c].params, "why": VARIANTS[c].why} if c in VARIANTS else None)}
    return out


def seed_sequence(seed: int, scenario: str, *keys: int) -> np.random.SeedSequence:
    """Independent, reproducible streams per (seed, scenario name, case) for any scenario."""
    return np.random.SeedSequence([seed, zlib.crc32(scenario.encode()), *keys])


@dataclass(frozen=True)
class SSLLink:
    cmd_delay: float = 0.07
    meas_delay: float = 0.03
    """together τ = 0.1 s (paper); the split is an assumption (docs/sim_facts.md)"""
    sigma_xy: float = 0.0013
    sigma_theta: float = 0.01
    """vision noise (ER-Force 'realistic' preset)"""

    @property
    def tau(self) -> float:
        return self.cmd_delay + self.meas_delay


@dataclass(frozen=True)
class TrackedLink:
    cmd_delay: float = 0.075
    meas_delay: float = 0.025
    sigma_xy: float = 0.003
    sigma_theta: float = 0.003
    """SLAM pose noise [assumption]"""
    sigma_imu: float = 0.01
    """roll/pitch noise (rad) [assumption, docs/sim_facts.md]"""

    @property
    def tau(self) -> float:
        return self.cmd_delay + self.meas_delay


class Backend:
    """Where the compensation runs. In-process by default; sim.remote adds the server backend."""

    name = "in-process"

    def compensation(self, robot_id: str, cls: RobotClass) -> Compensation:
        """A robot's compensation as the robot class configures it (learner, settings, τ, tolerance)."""
        return LocalCompensation(cls.make_compensator(), cls.tau, cls.tolerance, history=max(cls.history, 4096),
                                 tau_auto=cls.tau_auto)

    def close(self) -> None:
        pass


@dataclass
class Run:
    """One robot under one controller: the pieces run_iteration needs."""

    robot: RobotSide
    driver: Any
    comp: Compensation
    plant: Any


def ssl_run(
    controller: str, traj: Trajectory, disturbance: OmniDisturbance | None, seed: int | np.random.SeedSequence,
    backend: Backend | None = None, robot_id: str = "ssl0", link: SSLLink = SSLLink(),
    pd_gains: PDGains = PDGains(), heading_gain: float = 3.0, plant: OmniRobot | None = None,
    robot_class: RobotClass | None = None,
) -> Run:
    """One SSL robot under ``controller``. ``plant`` replaces the robot built from ``disturbance``
    (e.g. one with a schedule: :mod:`ffcomp.sim.schedules`); its dt must be the trajectory's.
    ``robot_class`` replaces the controller's preset class (any learner configuration)."""
    rng = np.random.default_rng(seed)
    if plant is None:
        plant = OmniRobot(OmniParams(dt=traj.dt, disturbance=disturbance or OmniDisturbance()))
    elif abs(plant.params.dt - traj.dt) > 1e-12:
        raise ValueError(f"plant dt {plant.params.dt} differs from the trajectory's {traj.dt}")
    n_cmd, n_meas = round(link.cmd_delay / traj.dt), round(link.meas_delay / traj.dt)
    robot = RobotSide(plant, traj.dt, n_cmd, n_meas, rng, link.sigma_xy, link.sigma_theta)
    feedback = PDFeedback(traj, link.tau, pd_gains) if controller == "pd" else None
    driver = OmniDriver(traj, link.tau, heading_gain=heading_gain, feedback=feedback)
    if controller in BASELINES:
        comp: Compensation = NoCompensation()
    else:
        backend = backend or Backend()
        comp = backend.compensation(robot_id, robot_class or controller_class("ssl", controller))
    return Run(robot, driver, comp, plant)


def tracked_run(
    controller: str, traj: Trajectory, ramp: Ramp, use_imu: bool, seed: int | np.random.SeedSequence,
    backend: Backend | None = None, robot_id: str = "tracker0", link: TrackedLink = TrackedLink(),
    plant_params: TrackedParams | None = None,
) -> Run:
    """plant_params overrides the robot's parameters (diagnostics only, e.g. the ramp's oracle); its
    dt and ramp are replaced by the trajectory's and the given ramp so the two cannot disagree."""
    rng = np.random.default_rng(seed)
    plant = TrackedRobot(replace(plant_params or TrackedParams(), dt=traj.dt, ramp=ramp))
    n_cmd, n_meas = round(link.cmd_delay / traj.dt), round(link.meas_delay / traj.dt)
    robot = RobotSide(plant, traj.dt, n_cmd, n_meas, rng, link.sigma_xy, link.sigma_theta, link.sigma_imu, imu=True)
    driver = TrackedDriver(traj, use_imu)
    if controller in BASELINES:
        comp: Compensation = NoCompensation()
    else:
        backend = backend or Backend()
        comp = backend.compensation(robot_id, controller_class("tracked", controller, use_imu))
    return Run(robot, driver, comp, plant)
