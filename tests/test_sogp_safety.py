"""SOGP opt-in improvements over OTL: numerical safety (§4.1 of the reference) and forgetting."""
from __future__ import annotations

import numpy as np
import pytest

from ffcomp.service.learners.sogp import SOGP

INPUT_SCALE = np.array([0.5, 0.5, 1.0, 0.25, 0.25, 1.0])  # (vx, vy, ω, ax, ay, α) bounds


def circle_workload(n_passes: int, noise_sd: float = 0.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The 6→3 compensation workload: circle r = 1 m at 0.5 m/s, 100 Hz, 60 s (6000 samples) per
    pass, repeated; normalised inputs; targets y = R(10°)v + 0.1 a + offsets, y3 = ω + …"""
    v, radius, hz = 0.5, 1.0, 100.0
    w = v / radius
    t = np.arange(6000) / hz
    vx, vy = -v * np.sin(w * t), v * np.cos(w * t)
    ax, ay = -v * w * np.cos(w * t), -v * w * np.sin(w * t)
    om, al = np.full_like(t, w), np.zeros_like(t)
    x = np.stack([vx, vy, om, ax, ay, al], axis=1) / INPUT_SCALE
    c, s = np.cos(np.radians(10)), np.sin(np.radians(10))
    y = np.stack([
        c * vx - s * vy + 0.1 * ax + 0.02,
        s * vx + c * vy + 0.1 * ay - 0.01,
        om + 0.05 * al + 0.03 + 0.2 * (vx ** 2 - vy ** 2),
    ], axis=1)
    x, y = np.tile(x, (n_passes, 1)), np.tile(y, (n_passes, 1))
    if noise_sd:
        y = y + np.random.default_rng(seed).normal(0.0, noise_sd, y.shape)
    return x, y


def _drive(model: SOGP, x: np.ndarray, y: np.ndarray) -> tuple[int | None, float]:
    """Update on every sample and predict at it; (first update after which the prediction was
    non-finite, max |mean|). Stops at the end of the first 1000-sample chunk that went bad."""
    means = np.empty_like(y)
    stds = np.empty_like(y)
    for start in range(0, len(x), 1000):
        for i in range(start, min(start + 1000, len(x))):
            model.update(x[i], y[i])
            means[i], stds[i] = model.predict_std(x[i])
        chunk = slice(start, i + 1)
        finite = np.isfinite(means[chunk]).all(axis=1) & np.isfinite(stds[chunk]).all(axis=1)
        if not finite.all():
            return start + int(np.argmin(finite)) + 1, float(np.abs(means[:start]).max())
    return None, float(np.abs(means).max())


SMALL_NOISE = dict(length_scale=0.5, amplitude=1.0, noise=0.001, epsilon=1e-3, capacity=50)


def test_faithful_mode_goes_non_finite_on_repeated_data() -> None:
    """OTL's failure (§4.1): small noise + the circle over and over → NaN well before 60 000."""
    x, y = circle_workload(10, noise_sd=0.01)
    first_bad, _ = _drive(SOGP(6, 3, **SMALL_NOISE), x, y)
    assert first_bad is not None and 6000 < first_bad < 60000, first_bad


def test_safe_mode_stays_finite_and_accurate_for_60000_updates() -> None:
    x, y = circle_workload(10, noise_sd=0.01)
    model = SOGP(6, 3, safe=True, **SMALL_NOISE)
    first_bad, max_abs = _drive(model, x, y)
    assert first_bad is None
    assert max_abs < 1.0  # targets are within ±0.6
    clean_x, clean_y = circle_workload(1)
    pred = np.array([model.predict(xi) for xi in clean_x])
    assert np.sqrt(np.mean((pred - clean_y) ** 2)) < 2e-3
    std = np.array([model.predict_std(xi)[1][0] for xi in clean_x[::50]])
    assert np.all(std >= np.sqrt(0.001)) and np.all(std < 0.1)
    s = model.summary()
    assert s["n_samples"] == 60000 and s["skipped"] == 0 and s["geometric_deletions"] > 0


def _whitened_posterior_min_eig(model: SOGP) -> float:
    """min eig of S = I + LᵀCL (K = LLᵀ): must be > 0 for a valid posterior."""
    b = model.basis()
    d = (b["bv"][:, None, :] - b["bv"][None, :, :]) / 0.5
    k = np.exp(-0.5 * np.sum(d * d, axis=-1))
    chol = np.linalg.cholesky(k + 1e-12 * np.eye(len(k)))
    s = np.eye(len(k)) + chol.T @ b["C"] @ chol
    return float(np.linalg.eigvalsh(0.5 * (s + s.T))[0])


def test_safe_mode_repairs_an_indefinite_posterior() -> None:
    x, y = circle_workload(1, noise_sd=0.01)
    model = SOGP(6, 3, safe=True, **SMALL_NOISE)
    for i in range(3000):
        model.update(x[i], y[i])
    assert _whitened_posterior_min_eig(model) > 0
    # Make the posterior grossly indefinite (C "more negative" than −K⁻¹), as round-off does.
    m = model.n_bv
    model._c[:m, :m] -= 10.0 * model._q[:m, :m]
    assert _whitened_posterior_min_eig(model) < -1.0
    mean, std = model.predict_std(x[3000])
    assert np.isfinite(mean).all() and np.isfinite(std).all()
    before = model.summary()["repairs"]
    for i in range(3000, 3100):
        model.update(x[i], y[i])
    assert model.summary()["repairs"] > before
    # valid again up to the round-off of evaluating S with cond(K) ≈ 1e6
    assert _whitened_posterior_min_eig(model) > -1e-6
    pred = np.array([model.predict(x[i]) for i in range(3000, 3100)])
    assert np.abs(pred - y[3000:3100]).max() < 0.1


def test_safe_mode_recovers_from_non_finite_covariance() -> None:
    x, y = circle_workload(1)
    model = SOGP(6, 3, safe=True, **SMALL_NOISE)
    for i in range(500):
        model.update(x[i], y[i])
    model._c[0, 0] = np.nan
    mean, std = model.predict_std(x[500])
    assert np.isfinite(mean).all() and np.isfinite(std).all()
    model.update(x[500], y[500])
    assert np.isfinite(model.basis()["C"]).all()
    assert model.summary()["repairs"] >= 1


def _readaptation_error(model: SOGP, pretrain_passes: int, n_after: int) -> tuple[float, float]:
    """Pre-train, then the target jumps by +0.2; mean |error| at the last 100 inputs seen."""
    x, y = circle_workload(pretrain_passes + 1)
    noisy = y + np.random.default_rng(5).normal(0.0, 0.01, y.shape)
    n0 = 6000 * pretrain_passes
    for i in range(n0):
        model.update(x[i], noisy[i])
    before = np.mean([np.abs(model.predict(x[i]) - y[i]).mean() for i in range(n0 - 100, n0)])
    for i in range(n0, n0 + n_after):
        model.update(x[i], noisy[i] + 0.2)
    end = n0 + n_after
    after = np.mean([np.abs(model.predict(x[i]) - y[i] - 0.2).mean() for i in range(end - 100, end)])
    return float(before), float(after)


COMPENSATION = dict(length_scale=0.5, amplitude=1.0, noise=0.1, epsilon=1e-3, capacity=100)


@pytest.mark.parametrize("safe", [False, True])
def test_forgetting_readapts_after_a_step_while_faithful_does_not(safe: bool) -> None:
    _, faithful_err = _readaptation_error(SOGP(6, 3, safe=safe, **COMPENSATION), 1, 1000)
    before, forget_err = _readaptation_error(
        SOGP(6, 3, safe=safe, forgetting=1e-3, **COMPENSATION), 1, 1000)
    assert before < 0.01  # it had learned the original target
    assert forget_err < 0.2 * 0.2  # < 20 % of the step after 1000 updates
    assert faithful_err > 0.5 * 0.2  # OTL keeps most of the old mean (§1.6)
