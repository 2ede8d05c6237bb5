"""The two robots as the experiments use them: plant, link, sensing, compensator and learner settings.

Learner settings follow the original implementation (reference affw_original.md / sim_facts.md):
the SSL runs use the README variant of the LWPR settings (init_D 50, w_gen 0.1, min 800 samples),
the tracked robot the final Hector config (init_D 100, w_gen 0.2, min 500 samples); both with
init_alpha 250, meta learning on (rate 250), penalty 1e-6, λ 0.999 → 0.9999 (τ 0.9999).
SOGP: RBF l = 0.5, amplitude 1, noise 0.1, ε = 1e-3, capacity 100. RLS: δ = 1, λ = 0.999.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from ffcomp.service.compensator import Compensator, CompensatorSettings
from ffcomp.service.learners import make
from ffcomp.sim.ai import Compensation, LocalCompensation, NoCompensation
from ffcomp.sim.baselines import PDFeedback, PDGains
from ffcomp.sim.loop import OmniDriver, RobotSide, TrackedDriver
from ffcomp.sim.omni import OmniDisturbance, OmniParams, OmniRobot
from ffcomp.sim.tracked import Ramp, TrackedParams, TrackedRobot
from ffcomp.sim.trajectories import Trajectory

LEARNERS = ("lwpr", "sogp", "rls")
BASELINES = ("none", "pd")

_LWPR_COMMON = dict(init_alpha=250.0, meta=True, meta_rate=250.0, penalty=1e-6, update_D=True,
                    init_lambda=0.999, final_lambda=0.9999, tau_lambda=0.9999)

LEARNER_PARAMS: dict[str, dict[str, dict[str, Any]]] = {
    "ssl": {
        "lwpr": dict(init_D=50.0, w_gen=0.1, **_LWPR_COMMON),
        "sogp": dict(length_scale=0.5, amplitude=1.0, noise=0.1, epsilon=1e-3, capacity=100),
        # the paper tuned LWPR's forgetting for the malfunction run: λ held at 0.99 (memory ≈ 100 updates per RF)
        "lwpr_fast": dict(init_D=50.0, w_gen=0.1, **{**_LWPR_COMMON, "init_lambda": 0.99, "final_lambda": 0.99}),
        # SOGP's optional forgetting (not in the paper): C ← (1 − ρ)·C per update, memory ≈ 2000 updates
        "sogp_forget": dict(length_scale=0.5, amplitude=1.0, noise=0.1, epsilon=1e-3, capacity=100, forgetting=5e-4),
        "rls": dict(lam=0.999, delta=1.0),
        # RLS exactly as OTL ships it: exponential forgetting with its code default λ = 0.99 (the SSL
        # configuration of the paper is not public; the Hector one used 0.999)
        "rls_otl": dict(lam=0.99, delta=1.0, forgetting="exponential"),
    },
    "tracked": {
        "lwpr": dict(init_D=100.0, w_gen=0.2, **_LWPR_COMMON),
        "sogp": dict(length_scale=0.5, amplitude=1.0, noise=0.1, epsilon=1e-3, capacity=100),
        "rls": dict(lam=0.999, delta=1.0),
    },
}


def learner_kind(controller: str) -> str:
    """Registry name behind a controller label ("sogp_forget" → "sogp", "rls_otl" → "rls")."""
    return controller.split("_")[0]


def ssl_settings() -> CompensatorSettings:
    # inputs (vx, vy, ω, ax, ay, α) bounds ≈ the TIGERs limits; outputs ±(1, 1, 5); ε clipped to
    # the output bounds (the original clipped at ±1 per axis, which would cut the ω errors here)
    return CompensatorSettings(
        n_axes=3, use_acc=True, n_extra=0, input_bounds=[2.0, 2.0, 10.0, 3.0, 3.0, 50.0],
        output_bounds=[1.0, 1.0, 5.0], error_clip=[1.0, 1.0, 5.0], k=1.0, zero_if_v_des_zero=True,
        min_samples=800,
    )


def tracked_settings(use_imu: bool) -> CompensatorSettings:
    return CompensatorSettings(
        n_axes=2, use_acc=True, n_extra=2 if use_imu else 0,
        input_bounds=[0.5, 0.5, 1.0, 1.0] + ([1.0, 1.0] if use_imu else []),
        output_bounds=[0.3, 0.5], error_clip=[0.3, 0.5], k=1.0, zero_if_v_des_zero=True, min_samples=500,
    )


@dataclass(frozen=True)
class SSLLink:
    cmd_delay: float = 0.07
    meas_delay: float = 0.03
    """together τ = 0.1 s (paper); the split is an assumption (sim_facts table A)"""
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
    """roll/pitch noise (rad) [assumption, sim_facts table B]"""

    @property
    def tau(self) -> float:
        return self.cmd_delay + self.meas_delay


class Backend:
    """Where the compensation runs. In-process by default; sim.remote adds the server backend."""

    name = "in-process"

    def compensation(self, robot_id: str, learner: str, params: dict, settings: CompensatorSettings,
                     tau: float, tolerance: float) -> Compensation:
        comp = Compensator(make(learner, settings.n_in, settings.n_axes, **params), settings)
        return LocalCompensation(comp, tau, tolerance)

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
    controller: str, traj: Trajectory, disturbance: OmniDisturbance, seed: int | np.random.SeedSequence,
    backend: Backend | None = None, robot_id: str = "ssl0", link: SSLLink = SSLLink(),
    pd_gains: PDGains = PDGains(), heading_gain: float = 3.0,
) -> Run:
    rng = np.random.default_rng(seed)
    plant = OmniRobot(OmniParams(dt=traj.dt, disturbance=disturbance))
    n_cmd, n_meas = round(link.cmd_delay / traj.dt), round(link.meas_delay / traj.dt)
    robot = RobotSide(plant, traj.dt, n_cmd, n_meas, rng, link.sigma_xy, link.sigma_theta)
    feedback = PDFeedback(traj, link.tau, pd_gains) if controller == "pd" else None
    driver = OmniDriver(traj, link.tau, heading_gain=heading_gain, feedback=feedback)
    if controller in BASELINES:
        comp: Compensation = NoCompensation()
    else:
        backend = backend or Backend()
        comp = backend.compensation(robot_id, learner_kind(controller), LEARNER_PARAMS["ssl"][controller],
                                    ssl_settings(), link.tau, 0.5 * traj.dt)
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
        comp = backend.compensation(robot_id, learner_kind(controller), LEARNER_PARAMS["tracked"][controller],
                                    tracked_settings(use_imu), link.tau, 0.5 * traj.dt)
    return Run(robot, driver, comp, plant)
