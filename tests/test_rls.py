"""RLS: OTL golden trace, the wind-up guard, the dither generator, parameters and state."""
from __future__ import annotations

import math
from pathlib import Path

import msgpack
import numpy as np
import pytest

from ffcomp.service.errors import ConfigError, InputError, StateError
from ffcomp.service.learners import from_state, make
from ffcomp.service.learners.rls import RLS

DATA = Path(__file__).parent / "data" / "otl"


def circle_stream(n_pass: int, noise: float = 0.01, seed: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Compensation workload inputs (vx, vy, ω, ax, ay, α) on the circle; 3 of 7 directions excited."""
    t = np.arange(6000 * n_pass) / 100.0
    v, w = 0.5, 0.5
    vx, vy = -v * np.sin(w * t), v * np.cos(w * t)
    ax, ay = -v * w * np.cos(w * t), -v * w * np.sin(w * t)
    X = np.stack([vx, vy, np.full_like(t, w), ax, ay, np.zeros_like(t)], axis=1)
    Y = np.stack([vx - 0.2 * vy + 0.02, 0.2 * vx + vy - 0.01, np.full_like(t, w + 0.03)], axis=1)
    return X, Y + np.random.default_rng(seed).normal(0.0, noise, size=Y.shape)


# ------------------------------------------------------------------------------ OTL golden trace
def test_golden_otl_trace_every_row() -> None:
    """OTL RLS(d=3, D=2, δ=0.1, λ=0.98, dither 0): prediction at x_t after each update."""
    rows = np.loadtxt(DATA / "golden_rls.csv", delimiter=",", skiprows=1)
    assert rows.shape == (50, 8)
    rls = make("rls", 3, 2, lam=0.98, delta=0.1, noise=0.0, forgetting="exponential")
    for row in rows:
        t, x, y, ref = int(row[0]), row[1:4], row[4:6], row[6:8]
        # The stored inputs are the documented ones.
        np.testing.assert_allclose(x, [math.sin(0.3 * t), math.cos(0.17 * t), 0.01 * t], rtol=0, atol=1e-15)
        rls.update(x, y)
        np.testing.assert_allclose(rls.predict(x), ref, rtol=1e-9, atol=1e-12, err_msg=f"step {t}")
    # The trace backstop never intervened: this is OTL's exponential forgetting, unmodified.
    assert rls.summary()["forgetting_skipped"] == 0


def test_golden_trace_is_not_reproduced_by_regularised_forgetting() -> None:
    """The faithful mode is a real switch: the default (wind-up safe) mode weighs old data differently."""
    rows = np.loadtxt(DATA / "golden_rls.csv", delimiter=",", skiprows=1)
    rls = make("rls", 3, 2, lam=0.98)
    worst = 0.0
    for row in rows:
        rls.update(row[1:4], row[4:6])
        worst = max(worst, float(np.abs(rls.predict(row[1:4]) - row[6:8]).max()))
    assert worst > 1e-3


def test_defaults_follow_otl() -> None:
    rls = RLS(4, 2)
    assert rls.params == {"lam": 0.99, "delta": 0.1, "noise": 0.0, "seed": 0,
                          "forgetting": "regularised", "trace_max_factor": 1e4}
    np.testing.assert_allclose(rls.P, np.eye(5) / 0.1, rtol=1e-15)
    np.testing.assert_array_equal(rls.weights, np.zeros((2, 5)))


def test_exact_fit_of_a_linear_map_with_bias() -> None:
    rng = np.random.default_rng(0)
    A, b = rng.normal(size=(3, 5)), rng.normal(size=3)
    rls = make("rls", 5, 3, lam=1.0, delta=1e-6)
    for _ in range(200):
        x = rng.normal(size=5)
        rls.update(x, A @ x + b)
    np.testing.assert_allclose(rls.weights, np.column_stack([A, b]), atol=1e-6)
    mean, std = rls.predict_std(np.ones(5))
    np.testing.assert_allclose(mean, A.sum(axis=1) + b, atol=1e-6)
    np.testing.assert_array_equal(std, np.zeros(3))  # RLS carries no predictive variance (OTL)


# ------------------------------------------------------------------------------ wind-up guard
@pytest.mark.parametrize("lam", [0.99, 0.999])
def test_regularised_forgetting_keeps_P_bounded_on_rank_deficient_input(lam: float) -> None:
    X, Y = circle_stream(5)
    rls = make("rls", 6, 3, lam=lam)
    P0 = rls.P
    for i, (x, y) in enumerate(zip(X, Y)):
        rls.update(x, y)
        if i % 5000 == 4999:
            # P ≤ P0 in the matrix order (the guarantee), hence trace(P) ≤ trace(P0)
            assert np.linalg.eigvalsh(P0 - rls.P).min() > -1e-9
    s = rls.summary()
    assert s["trace_P"] <= np.trace(P0) and s["min_eig_P"] > 0
    assert s["forgetting_skipped"] == 0
    pred = np.array([rls.predict(x) for x in X[:6000:25]])
    assert np.sqrt(np.mean((pred - Y[:6000:25]) ** 2)) < 0.02


def test_regularised_P_never_exceeds_the_prior_under_adversarial_input() -> None:
    """Large, tiny, collinear and repeated regressors mixed: P ≤ P0 after every kind."""
    rng = np.random.default_rng(2)
    rls = make("rls", 4, 2, lam=0.9, delta=0.01)
    P0 = rls.P
    for i in range(3000):
        kind = i % 4
        x = (rng.normal(size=4) * 1e3 if kind == 0 else rng.normal(size=4) * 1e-6 if kind == 1
             else np.array([1.0, 2.0, 0.0, 0.0]) * rng.normal() if kind == 2 else np.ones(4))
        rls.update(x, rng.normal(size=2))
        if i % 100 == 0:
            assert np.linalg.eigvalsh(P0 - rls.P).min() > -1e-9 * np.trace(P0)
    assert np.all(np.isfinite(rls.weights))
    P = rls.P
    np.testing.assert_allclose(P, P.T, rtol=1e-12, atol=0)


@pytest.mark.parametrize("lam,grows_beyond", [(0.99, 1e25), (0.999, 1e12)])
def test_plain_exponential_forgetting_winds_up(lam: float, grows_beyond: float) -> None:
    """Why the guard exists: OTL's mode on the same data, with the backstop off."""
    X, Y = circle_stream(5)
    rls = make("rls", 6, 3, lam=lam, forgetting="exponential", trace_max_factor=math.inf)
    with np.errstate(all="ignore"):
        for x, y in zip(X, Y):
            rls.update(x, y)
    tr = float(np.trace(rls.P))
    assert not (tr < grows_beyond), f"trace(P) = {tr:.3g}"


def test_trace_backstop_bounds_exponential_forgetting() -> None:
    X, Y = circle_stream(5)
    rls = make("rls", 6, 3, lam=0.99, forgetting="exponential", trace_max_factor=100.0)
    cap = 100.0 * 7 / 0.1
    for x, y in zip(X, Y):
        rls.update(x, y)
        assert np.trace(rls.P) <= cap * (1 + 1e-12)
    assert rls.summary()["forgetting_skipped"] > 0
    assert np.all(np.isfinite(rls.weights))


def test_regularised_forgetting_still_tracks_a_change() -> None:
    """Forgetting is not switched off: after a target offset step the a-priori error is back
    below 1e-3 within 1000 samples at λ = 0.99 (memory ≈ 100 samples), on the circle."""
    X, Y = circle_stream(2, noise=0.0)
    rls = make("rls", 6, 3, lam=0.99)
    for x, y in zip(X[:6000], Y[:6000]):
        rls.update(x, y)
    errors = []
    for x, y in zip(X[6000:8000], Y[6000:8000]):
        errors.append(np.abs(rls.predict(x) - (y + 0.2)).max())
        rls.update(x, y + 0.2)
    assert errors[0] > 0.19
    assert max(errors[1000:]) < 1e-3


def test_unexcited_directions_keep_their_prior() -> None:
    """Inputs confined to the first coordinate (plus bias): P is the prior on the others."""
    rls = make("rls", 3, 1, lam=0.95)
    rng = np.random.default_rng(1)
    for _ in range(5000):
        x = np.array([rng.uniform(-1, 1), 0.0, 0.0])
        rls.update(x, [2 * x[0] + 1])
    P = rls.P
    np.testing.assert_allclose(P[1:3, 1:3], np.eye(2) * 10.0, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(rls.predict([0.5, 0, 0]), [2.0], atol=1e-9)


# ------------------------------------------------------------------------------ dither
def test_dither_is_deterministic_and_seeded() -> None:
    def run(seed: int) -> np.ndarray:
        rls = make("rls", 3, 1, noise=0.1, seed=seed)
        for i in range(50):
            rls.update([math.sin(i), 0.5, 0.0], [1.0])
        return rls.weights

    assert np.array_equal(run(3), run(3))
    assert not np.array_equal(run(3), run(4))


def test_dither_only_in_training_and_replayed_from_a_snapshot() -> None:
    rls = make("rls", 3, 2, noise=0.05, seed=11, lam=0.995)
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, size=(400, 3))
    for x in X[:200]:
        rls.update(x, [x.sum(), x[0]])
    before = msgpack.packb(rls.get_state())
    for x in X[:20]:
        rls.predict(x)  # must not draw dither
    assert msgpack.packb(rls.get_state()) == before
    clone = from_state(msgpack.unpackb(before))
    for x in X[200:]:
        rls.update(x, [x.sum(), x[0]])
        clone.update(x, [x.sum(), x[0]])
    assert np.array_equal(clone.weights, rls.weights) and np.array_equal(clone.P, rls.P)


def test_dither_amplitude_is_uniform_in_range() -> None:
    """The dither generator draws U(-1, 1): bounded, centred, variance 1/3."""
    from ffcomp.service.learners.rls import _splitmix_uniform

    state = np.array([123], dtype=np.uint64)
    draws = np.array([_splitmix_uniform(state) for _ in range(20000)])
    assert draws.min() >= -1.0 and draws.max() < 1.0
    assert abs(draws.mean()) < 0.02 and abs(draws.var() - 1 / 3) < 0.01


# ------------------------------------------------------------------------------ params and state
@pytest.mark.parametrize(
    "kwargs,name",
    [({"lam": 0}, "lam"), ({"lam": 1.01}, "lam"), ({"lam": float("nan")}, "lam"), ({"delta": 0}, "delta"),
     ({"noise": -0.1}, "noise"), ({"seed": 1.5}, "seed"), ({"seed": True}, "seed"), ({"seed": 2**64}, "seed"),
     ({"forgetting": "none"}, "forgetting"), ({"trace_max_factor": "big"}, "trace_max_factor"),
     ({"trace_max_factor": float("nan")}, "trace_max_factor")],
)
def test_invalid_parameters(kwargs: dict, name: str) -> None:
    with pytest.raises(ConfigError, match=name):
        make("rls", 3, 1, **kwargs)


def test_trace_max_factor_inf_round_trips() -> None:
    rls = make("rls", 2, 1, trace_max_factor=math.inf, forgetting="exponential")
    clone = from_state(msgpack.unpackb(msgpack.packb(rls.get_state())))
    assert clone.params == rls.params


def test_corrupt_state_is_rejected() -> None:
    st = make("rls", 3, 1).get_state()
    wrong = make("rls", 4, 1).get_state()["data"]
    with pytest.raises(StateError):
        from_state({**st, "data": wrong})
    with pytest.raises(StateError):
        from_state({**st, "data": {**st["data"], "rng_state": -1}})
    bad = make("rls", 3, 1)
    bad._M[0, 0] = np.nan
    with pytest.raises(StateError):
        from_state(bad.get_state())


@pytest.mark.parametrize("forgetting", ["regularised", "exponential"])
def test_huge_finite_sample_is_rejected_without_change(forgetting: str) -> None:
    rls = make("rls", 3, 1, forgetting=forgetting, noise=0.01)
    rls.update([0.1, 0.2, 0.3], [1.0])
    before = msgpack.packb(rls.get_state())
    for x, y in (([1e200, 0.0, 0.0], [1.0]), ([0.1, 0.2, 0.3], [-1e300])):
        with pytest.raises(InputError, match="rls"):
            rls.update(x, y)
        assert msgpack.packb(rls.get_state()) == before
    rls.update([1e50, 0.0, 0.0], [1.0])
    assert np.all(np.isfinite(rls.weights)) and np.all(np.isfinite(rls.P))


def test_summary_fields() -> None:
    rls = make("rls", 6, 3)
    rls.update(np.ones(6), np.ones(3))
    s = rls.summary()
    assert s["learner"] == "rls" and s["n_samples"] == 1 and s["model_size"] == 21
    assert s["forgetting"] == "regularised" and s["trace_P"] < 70.0
