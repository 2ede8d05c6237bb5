"""SOGP: faithfulness to OTL (golden traces, 10k cross run), protocol details, validation, state."""
from __future__ import annotations

import csv
import gzip
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from ffcomp.service.errors import ConfigError, InputError, StateError
from ffcomp.service.learners import from_state, make
from ffcomp.service.learners.sogp import SOGP

DATA = Path(__file__).parent / "data" / "otl"
GOLDEN = dict(length_scale=0.4, amplitude=1.0, noise=0.01, epsilon=1e-3, capacity=8)


def cross(x1: np.ndarray | float, x2: np.ndarray | float) -> np.ndarray:
    return np.maximum.reduce([
        np.exp(-10 * np.square(x1)),
        np.exp(-50 * np.square(x2)),
        1.25 * np.exp(-5 * (np.square(x1) + np.square(x2))),
    ])


def golden_input(t: int) -> np.ndarray:
    """§3.4 recipe: every 7th input repeats an earlier one (exercises the projection branch)."""
    u = t - 3 if t % 7 == 6 else t
    return np.array([np.sin(1.3 * u + 0.1), np.cos(0.0077 * u * u + 0.7 * u)])


def rel_err(a: float, b: float) -> float:
    return abs(a - b) / max(abs(b), 1e-300)


def state_bytes(learner: SOGP) -> bytes:
    return msgpack.packb(learner.get_state())


def train(learner: SOGP, n: int, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    for x in rng.uniform(-1, 1, (n, learner.n_in)):
        learner.update(x, np.full(learner.n_out, cross(x[0], x[1])) + rng.normal(0, 0.1, learner.n_out))


# ------------------------------------------------------------------------------ golden traces
def test_golden_trace_every_step_matches_otl() -> None:
    with open(DATA / "golden_sogp.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 60
    model = SOGP(2, 2, **GOLDEN)
    worst = 0.0
    for row in rows:
        t = int(row["step"])
        x = golden_input(t)
        assert np.allclose(x, [float(row["x1"]), float(row["x2"])], rtol=0, atol=1e-15)
        y = np.array([float(row["y1"]), float(row["y2"])])
        assert y[0] == pytest.approx(cross(*x), rel=1e-14)
        model.update(x, y)
        assert model.n_bv == int(row["nbv_after"]), f"step {t}"
        mp, vp = model.predict_var(np.array([0.1, -0.2]))
        mx, vx = model.predict_var(x)
        pairs = [(mp[0], "pred1_at_probe"), (mp[1], "pred2_at_probe"), (vp, "var_at_probe"),
                 (mx[0], "pred1_at_x"), (vx, "var_at_x")]
        for got, col in pairs:
            err = rel_err(got, float(row[col]))
            assert err <= 1e-9, f"step {t} {col}: {got!r} vs {row[col]} (rel {err:.2e})"
            worst = max(worst, err)
        # predict_std is the same numbers: std = sqrt(variance incl. σ²) for every output
        mean, std = model.predict_std(x)
        assert np.array_equal(mean, mx)
        assert np.allclose(std, np.sqrt(vx), rtol=1e-15)
    s = model.summary()
    assert s["sparse_updates"] == 3 and s["full_updates"] == 57 and s["deletions"] == 49
    assert worst < 1e-9


def _read_final_state(path: Path) -> dict[str, np.ndarray]:
    with open(path) as fh:
        lines = [ln.split() for ln in fh if ln.strip() and not ln.startswith("#")]
    nbv = int(lines[0][1])
    out = {"bv": np.array([[float(v) for v in ln[2:]] for ln in lines[1:1 + nbv]])}
    i = 1 + nbv
    for key in ("alpha", "C", "Q"):
        assert lines[i] == [key]
        out[key] = np.array([[float(v) for v in ln] for ln in lines[i + 1:i + 1 + nbv]])
        i += 1 + nbv
    return out


def test_golden_final_state_in_otl_order() -> None:
    model = SOGP(2, 2, **GOLDEN)
    for t in range(60):
        x = golden_input(t)
        model.update(x, np.array([cross(*x), x[0] - 0.5 * x[1]]))
    ref = _read_final_state(DATA / "golden_sogp_final_state.txt")
    got = model.basis()
    for key in ("bv", "alpha", "C", "Q"):
        assert got[key].shape == ref[key].shape
        np.testing.assert_allclose(got[key], ref[key], rtol=1e-9, atol=1e-14, err_msg=key)


def _load_gz(name: str) -> np.ndarray:
    with gzip.open(DATA / name, "rt") as fh:
        return np.loadtxt(fh, delimiter=",", skiprows=1)


def test_cross_10k_capacity_100_matches_otl_statistically() -> None:
    train_data = _load_gz("cross_seed1_l0.2_cap100_train.csv.gz")
    grid = _load_gz("cross_seed1_l0.2_cap100_grid_pred.csv.gz")
    model = SOGP(2, 1, length_scale=0.2, amplitude=1.0, noise=0.01, epsilon=1e-3, capacity=100)
    for row in train_data:
        model.update(row[:2].copy(), row[2:].copy())
    means = np.empty(len(grid))
    var = np.empty(len(grid))
    for i, g in enumerate(grid):
        m, v = model.predict_var(g[:2].copy())
        means[i], var[i] = m[0], v
    f = grid[:, 2]
    nmse = np.mean((means - f) ** 2) / np.var(f)
    otl_nmse = np.mean((grid[:, 3] - f) ** 2) / np.var(f)
    assert otl_nmse == pytest.approx(0.0985, abs=5e-5)
    # add/delete churn could flip a deletion on other hardware: compare statistics, not bits
    assert nmse == pytest.approx(otl_nmse, rel=0.1)
    assert np.median(np.abs(means - grid[:, 3])) < 1e-3
    assert np.median(np.abs(var - grid[:, 4])) < 1e-3
    s = model.summary()
    assert s["model_size"] == 100
    assert 0.80 < s["full_updates"] / s["n_samples"] < 0.90  # OTL: 84.8 % add+delete churn


# ------------------------------------------------------------------------------ model behaviour
def test_untrained_prediction_is_prior() -> None:
    model = SOGP(3, 2, amplitude=2.0, noise=0.5)
    mean, std = model.predict_std(np.zeros(3))
    assert np.array_equal(mean, np.zeros(2))
    assert np.allclose(std, np.sqrt(2.5))
    assert model.predict([1, 2, 3]).shape == (2,)


def test_outputs_share_bvs_and_match_single_output_models() -> None:
    joint = SOGP(2, 2, length_scale=0.3, capacity=500)
    singles = [SOGP(2, 1, length_scale=0.3, capacity=500) for _ in range(2)]
    rng = np.random.default_rng(3)
    for x in rng.uniform(-1, 1, (300, 2)):
        y = np.array([cross(*x), x[0] * x[1]])
        joint.update(x, y)
        for o, s in enumerate(singles):
            s.update(x, y[o:o + 1])
    # C, Q and the BV set do not depend on y below capacity: the outputs are independent GPs
    assert joint.n_bv == singles[0].n_bv == singles[1].n_bv < 500
    for x in rng.uniform(-1, 1, (20, 2)):
        m, sd = joint.predict_std(x)
        for o, s in enumerate(singles):
            ms, sds = s.predict_std(x)
            assert m[o] == ms[0] and sd[o] == sds[0]
        assert sd[0] == sd[1]


def test_deletion_score_sums_over_outputs_at_capacity() -> None:
    model = SOGP(2, 2, length_scale=0.2, capacity=10)
    train(model, 200)
    s = model.summary()
    assert s["model_size"] == 10 and s["deletions"] > 0
    assert s["full_updates"] - s["deletions"] == 10


def test_ard_length_scales() -> None:
    iso = SOGP(2, 1, length_scale=0.3)
    ard_same = SOGP(2, 1, length_scale=[0.3, 0.3])
    ard_ignores_x2 = SOGP(2, 1, length_scale=[0.3, 1e6])
    rng = np.random.default_rng(4)
    for x in rng.uniform(-1, 1, (100, 2)):
        y = np.array([np.sin(3 * x[0])])
        iso.update(x, y)
        ard_same.update(x, y)
        ard_ignores_x2.update(x, y)
    probe = np.array([0.2, -0.4])
    assert np.array_equal(iso.predict(probe), ard_same.predict(probe))
    # a huge length-scale makes the model (numerically) blind to that input
    a = ard_ignores_x2.predict(np.array([0.2, -0.9]))
    b = ard_ignores_x2.predict(np.array([0.2, 0.9]))
    assert abs(a[0] - b[0]) < 1e-6
    assert ard_ignores_x2.params["length_scale"] == [0.3, 1e6]
    assert iso.params["length_scale"] == 0.3


@pytest.mark.parametrize("opts", [{}, {"safe": True}])
def test_mean_only_predict_and_half_matrix_variance(opts: dict[str, Any]) -> None:
    """predict() skips the variance and must give predict_std's mean bit for bit; the variance
    (read from C's lower triangle) must equal k* + kᵀCk + σ² computed densely, to round-off."""
    model = SOGP(2, 2, length_scale=0.2, noise=0.01, capacity=37, **opts)  # 37: not a multiple of 4
    train(model, 400)
    assert model.n_bv == 37
    b = model.basis()
    for x in np.random.default_rng(6).uniform(-1.2, 1.2, (25, 2)):
        mean, std = model.predict_std(x)
        assert np.array_equal(model.predict(x), mean)
        assert np.array_equal(model.predict(list(x)), mean)  # checked path, same kernel
        k = np.exp(-0.5 * np.sum(((b["bv"] - x) / 0.2) ** 2, axis=1))
        np.testing.assert_allclose(mean, b["alpha"].T @ k, rtol=1e-12, atol=1e-15)
        dense = 1.0 + k @ (b["C"] @ k) + 0.01
        # round-off scale of kᵀCk: the sum of its terms' magnitudes (C entries are large)
        scale = np.abs(k) @ np.abs(b["C"]) @ np.abs(k)
        assert abs(model.predict_var(x)[1] - dense) <= 1e-13 * scale + 1e-15
        assert std[0] == std[1] == np.sqrt(model.predict_var(x)[1])


def test_faithful_is_the_default() -> None:
    p = SOGP(6, 3).params
    assert p["safe"] is False and p["forgetting"] == 0.0


def test_summary_fields() -> None:
    model = SOGP(2, 1, length_scale=0.3, capacity=20)
    train(model, 150)
    s = model.summary()
    for key in ("learner", "n_samples", "model_size", "capacity", "full_updates", "sparse_updates",
                "deletions", "repairs"):
        assert key in s
    assert s["learner"] == "sogp" and s["n_samples"] == 150 and s["model_size"] == model.n_bv
    assert s["full_updates"] + s["sparse_updates"] == 150
    model.reset()
    assert model.summary()["n_samples"] == 0 and model.n_bv == 0
    assert np.array_equal(model.predict([0.1, 0.1]), [0.0])


# ------------------------------------------------------------------------------ validation
@pytest.mark.parametrize("name, value", [
    ("length_scale", 0.0), ("length_scale", -1.0), ("length_scale", float("nan")),
    ("length_scale", [0.5]), ("length_scale", [0.5, 0.0]), ("length_scale", "wide"),
    ("amplitude", 0.0), ("amplitude", float("inf")), ("noise", 0.0), ("noise", -0.1),
    ("epsilon", 0.0), ("epsilon", 1.5), ("capacity", 0), ("capacity", 2.5), ("capacity", True),
    ("safe", "yes"), ("forgetting", -0.1), ("forgetting", 1.0), ("refresh_every", -1),
])
def test_bad_parameter_is_a_config_error_naming_it(name: str, value: Any) -> None:
    with pytest.raises(ConfigError, match=name):
        SOGP(2, 1, **{name: value})


def test_unknown_parameter_via_registry() -> None:
    with pytest.raises(ConfigError, match="lengthscale"):
        make("sogp", 2, 1, lengthscale=0.3)
    assert isinstance(make("sogp", 2, 1, length_scale=0.3, capacity=5), SOGP)


@pytest.mark.parametrize("x, y", [
    ([0.1, float("nan")], [1.0]), ([0.1, 0.2, 0.3], [1.0]), ([0.1, 0.2], [float("inf")]),
    ([0.1, 0.2], [1.0, 2.0]), ("ab", [1.0]), (np.array([0.1, np.nan]), np.array([1.0])),
    (np.array([0.1, 0.2]), np.array([np.nan])),
])
def test_bad_sample_is_an_input_error_and_changes_nothing(x: Any, y: Any) -> None:
    model = SOGP(2, 1, length_scale=0.3, capacity=20)
    train(model, 50)
    before = state_bytes(model)
    with pytest.raises(InputError):
        model.update(x, y)
    assert state_bytes(model) == before


@pytest.mark.parametrize("x", [[0.1, float("nan")], [0.1], np.array([np.inf, 0.0]), None])
def test_bad_prediction_input_is_an_input_error(x: Any) -> None:
    model = SOGP(2, 1)
    train(model, 10)
    with pytest.raises(InputError):
        model.predict_std(x)
    with pytest.raises(InputError):
        model.predict(x)


def test_predict_has_no_side_effect() -> None:
    model = SOGP(2, 1, length_scale=0.3, capacity=20, safe=True, forgetting=1e-3)
    train(model, 80)
    before = state_bytes(model)
    for x in np.random.default_rng(9).uniform(-2, 2, (30, 2)):
        model.predict_std(x)
        model.predict(list(x))
        model.predict_var(x)
    assert state_bytes(model) == before


# ------------------------------------------------------------------------------ state
@pytest.mark.parametrize("opts", [{}, {"safe": True}, {"forgetting": 2e-3, "length_scale": [0.2, 0.4]}])
def test_state_round_trip_is_bit_exact(opts: dict[str, Any]) -> None:
    model = SOGP(2, 2, capacity=15, noise=0.01, **opts)
    train(model, 120, seed=1)
    state = msgpack.unpackb(msgpack.packb(model.get_state()))
    clone = from_state(state)
    assert isinstance(clone, SOGP) and clone.params == model.params
    assert state_bytes(clone) == state_bytes(model)
    # identical predictions and identical learning afterwards
    train(model, 60, seed=2)
    train(clone, 60, seed=2)
    assert state_bytes(clone) == state_bytes(model)
    probe = np.array([0.3, -0.1])
    assert np.array_equal(model.predict_std(probe)[1], clone.predict_std(probe)[1])
    copied = model.copy()
    train(copied, 5, seed=3)
    assert state_bytes(copied) != state_bytes(model)


def test_corrupt_state_is_a_state_error() -> None:
    model = SOGP(2, 1, capacity=5)
    train(model, 20)
    state = model.get_state()
    bad = dict(state, data=dict(state["data"], C=state["data"]["Q"] | {"shape": [2, 2]}))
    with pytest.raises(StateError):
        SOGP.from_state(bad)
    too_big = SOGP(2, 1, capacity=3).get_state()
    too_big["data"] = state["data"]
    with pytest.raises(StateError):
        SOGP.from_state(too_big)
    with pytest.raises(StateError):
        SOGP.from_state(dict(state, learner="rls"))
    model._c[0, 0] = np.nan
    with pytest.raises(StateError, match="non-finite C"):
        SOGP.from_state(model.get_state())
