"""The shipped `ssl_omni` preset under vision three times as noisy as the link's default, on the star.

ω is measured from the heading of successive vision frames, so its noise is the heading noise
differentiated: per sample 3 × 0.01 rad · √2 / 0.01 s ≈ 4 rad/s, against a model error of a few
tenths. Taking the guard's standard errors per sample, ω's gain stayed at 0 while xy was
compensated, and compensating xy alone raises ω's error (the simulator's ω disturbance grows with
vy²): ω was 1.06–1.08 × the uncompensated robot's in passes 2–4. From means of ten samples
(`guard_block`), where that noise cancels, ω's compensation is let in and the harm is gone.
"""
from __future__ import annotations

from ffcomp.sim.experiments.common import drive
from ffcomp.sim.metrics import omni_metrics
from ffcomp.sim.omni import TRACKING_DISTURBANCE
from ffcomp.sim.setups import SSLLink, seed_sequence, ssl_run
from ffcomp.sim.trajectories import star

NOISY = SSLLink(sigma_xy=0.004, sigma_theta=0.03)
PASSES = [True] * 4


def _rmse(controller: str) -> list[list[float]]:
    run = ssl_run(controller, star(), TRACKING_DISTURBANCE, seed_sequence(0, "noisy"), link=NOISY)
    rows, _ = drive(run, PASSES, omni_metrics, None)
    return [row["vel_rmse"] for row in rows]


def test_lwpr_as_shipped_does_no_harm_with_noisy_vision_and_compensates_omega():
    none, lwpr = _rmse("none"), _rmse("lwpr")
    for i, (base, got) in enumerate(zip(none, lwpr)):
        for axis in range(3):
            assert got[axis] <= 1.05 * base[axis], (i + 1, axis, got, base)
    assert lwpr[-1][2] < 0.8 * none[-1][2]  # ω compensated, not merely left alone
    assert max(lwpr[-1][:2]) < 0.4 * min(none[-1][:2])
