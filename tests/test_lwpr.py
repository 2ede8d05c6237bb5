"""LWPR: golden replay against the reference C library, parameters, code paths, state, RF cap."""
from __future__ import annotations

import gzip
import math
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from ffcomp.service.errors import ConfigError, InputError
from ffcomp.service.learners import from_state, make
from ffcomp.service.learners.lwpr import LWPR
from ffcomp.service.learners.state import pack_array, unpack_array

DATA = Path(__file__).parent / "data" / "lwpr"

# Settings of the two golden traces (tests/data/lwpr); everything else default.
GOLDEN: dict[str, dict[str, Any]] = {
    "cross_A_brief_fixed": {"init_D": 50.0},
    "cross_B_example_c": {"init_D": 50.0, "init_alpha": 250.0, "w_gen": 0.2},
}


def _csv(path: Path) -> np.ndarray:
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt") as fh:
        return np.loadtxt(fh, delimiter=",", skiprows=1, ndmin=2)


def cross(X: np.ndarray) -> np.ndarray:
    return np.maximum.reduce([np.exp(-10 * X[:, 0] ** 2), np.exp(-50 * X[:, 1] ** 2),
                              1.25 * np.exp(-5 * (X[:, 0] ** 2 + X[:, 1] ** 2))])


# the reference test grid, x1 varying fastest
GRID = np.array([[-1 + 0.05 * i, -1 + 0.05 * j] for j in range(41) for i in range(41)])
GRID_Y = cross(GRID)


def grid_nmse(lw: LWPR) -> float:
    pred = np.array([lw.predict(x)[0] for x in GRID])
    return float(np.mean((pred - GRID_Y) ** 2) / np.var(GRID_Y))


def state_bytes(lw: LWPR) -> bytes:
    return msgpack.packb(lw.get_state(), use_bin_type=True)


def train_cross(lw: LWPR, n: int, epochs: int, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, (n, 2))
    Y = cross(X) + rng.normal(0, 0.1, n)
    for _ in range(epochs):
        for i in rng.permutation(n):
            lw.update(X[i], Y[i:i + 1])


# ------------------------------------------------------------------------------------- golden
@pytest.mark.parametrize("tag", sorted(GOLDEN))
def test_golden_replay_matches_reference(tag: str) -> None:
    train = _csv(DATA / f"{tag}_train.csv.gz")
    grid = _csv(DATA / f"{tag}_grid.csv.gz")
    epochs = _csv(DATA / f"{tag}_epochs.csv")
    lw = LWPR(2, 1, **GOLDEN[tag])
    ends = {int(n): row for n, row in zip(epochs[:, 1], epochs)}
    yp = np.empty(len(train))
    for i, row in enumerate(train):
        yp[i] = lw.update_return(row[1:3], row[3:4])[0]
        if i + 1 in ends:  # after every epoch: same RF count and the same mean trace(D)/N
            s = lw.summary()
            assert s["model_size"] == int(ends[i + 1][2]), f"epoch ending at sample {i + 1}"
            assert s["mean_nreg"] == ends[i + 1][3]
            assert abs(s["mean_trD_over_N"] - ends[i + 1][5]) < 1e-5
    # what lwpr_update returned, sample by sample
    assert np.max(np.abs(yp - train[:, 4])) <= 1e-9
    # the 41x41 grid: prediction, confidence and max activation
    out = np.array([np.concatenate(lw.predict_full(x)) for x in grid[:, :2]])
    assert np.array_equal(grid[:, :2], GRID)
    assert np.max(np.abs(out[:, 0] - grid[:, 3])) <= 1e-6
    assert np.max(np.abs(out[:, 1] - grid[:, 4])) <= 1e-6
    assert np.max(np.abs(out[:, 2] - grid[:, 5])) <= 1e-9
    assert lw.summary()["model_size"] == int(epochs[-1, 2])
    # predict / predict_std agree with predict_full
    for x in grid[::97, :2]:
        y, conf, _ = lw.predict_full(x)
        assert np.array_equal(lw.predict(x), y)
        m, s = lw.predict_std(x)
        assert np.array_equal(m, y) and np.array_equal(s, conf)


# ------------------------------------------------------------------------------------- parameters
def test_defaults_are_the_reference_ones() -> None:
    p = LWPR(3, 2).params
    expected = {
        "norm_in": [1.0] * 3, "norm_out": [1.0] * 2, "kernel": "gaussian", "diag_only": True,
        "update_D": True, "init_D": 25.0, "init_alpha": 50.0, "meta": False, "meta_rate": 250.0,
        "penalty": 1e-6, "w_gen": 0.1, "w_prune": 1.0, "init_lambda": 0.999,
        "final_lambda": 0.99999, "tau_lambda": 0.9999, "init_S2": 1e-10, "add_threshold": 0.5,
        "cutoff": 0.001, "prune_rule": "wider",
    }
    assert {k: p[k] for k in expected} == expected
    assert p["max_rfs"] >= 100 and p["rf_cap_policy"] in ("recycle", "stop")


INVALID: list[tuple[str, Any]] = [
    ("norm_in", 0.0), ("norm_in", [1.0, 2.0]), ("norm_in", [1.0, -1.0, 1.0]), ("norm_in", "x"),
    ("norm_out", [1.0, float("nan")]), ("kernel", "triangle"), ("kernel", 1),
    ("diag_only", 2), ("diag_only", "yes"), ("update_D", None), ("meta", 0.5),
    ("init_D", -1.0), ("init_D", 0.0), ("init_D", [1.0, 2.0]), ("init_D", [[1.0, 2.0], [2.0, 1.0]]),
    ("init_D", np.eye(3).tolist()[:2]), ("init_D", "big"), ("init_D", float("inf")),
    ("init_D", [[4.0, 1.0, 0.0], [0.0, 4.0, 0.0], [0.0, 0.0, 4.0]]),  # not symmetric
    ("init_D", [[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]]),  # not positive definite
    ("init_alpha", 0.0), ("init_alpha", [[1.0, 1.0], [1.0, 1.0]]), ("meta_rate", 0.0),
    ("penalty", -1e-6), ("w_gen", 0.0), ("w_gen", 2.0), ("w_prune", 0.0), ("init_lambda", 0.0),
    ("init_lambda", 1.5), ("final_lambda", 1.01), ("tau_lambda", -0.1), ("init_S2", 0.0),
    ("add_threshold", -1.0), ("cutoff", -0.1), ("cutoff", 1.0), ("prune_rule", "random"),
    ("max_rfs", 0), ("max_rfs", 2.5), ("max_rfs", True), ("rf_cap_policy", "grow"),
    ("model_name", 3), ("w_gen", True), ("penalty", float("nan")),
]


@pytest.mark.parametrize(("param", "value"), INVALID)
def test_invalid_parameter_is_a_config_error_naming_it(param: str, value: Any) -> None:
    with pytest.raises(ConfigError, match=param):
        LWPR(3, 2, **{param: value})
    with pytest.raises(ConfigError, match=param):
        make("lwpr", 3, 2, **{param: value})


def test_unknown_parameter_is_a_config_error_naming_it() -> None:
    with pytest.raises(ConfigError, match="init_d"):
        LWPR(3, 2, init_d=10.0)
    with pytest.raises(ConfigError, match="bogus"):
        make("lwpr", 3, 2, bogus=1)


def test_init_D_forms() -> None:
    # scalar -> spherical, vector -> diagonal, matrix -> full with its Cholesky factor as M
    lw = LWPR(3, 1, init_D=4.0)
    lw.update(np.zeros(3), np.zeros(1))
    rf = lw.rfs(0)
    assert np.array_equal(rf["D"][0], 4.0 * np.eye(3))
    assert np.array_equal(rf["M"][0], 2.0 * np.eye(3))
    lw = LWPR(3, 1, init_D=[4.0, 9.0, 16.0])
    lw.update(np.zeros(3), np.zeros(1))
    assert np.array_equal(lw.rfs(0)["M"][0], np.diag([2.0, 3.0, 4.0]))
    A = np.array([[4.0, 2.0, 0.4], [2.0, 5.0, 1.0], [0.4, 1.0, 3.0]])
    lw = LWPR(3, 1, init_D=A.tolist(), diag_only=False)
    lw.update(np.zeros(3), np.zeros(1))
    M = lw.rfs(0)["M"][0]
    assert np.allclose(np.triu(M), M) and np.allclose(M.T @ M, A, atol=1e-14)
    assert lw.params["init_D"] == A.tolist()
    # 1 input: a length-1 vector and a 1x1 matrix are accepted too
    assert LWPR(1, 1, init_D=[9.0]).params["init_D"] == [9.0]
    assert LWPR(1, 1, init_D=[[9.0]]).params["init_D"] == [[9.0]]


# ------------------------------------------------------------------------------------- code paths
def _off_diagonal(a: np.ndarray) -> np.ndarray:
    return a[:, 0, 1], a[:, 1, 0]


def _learned_diagonal_only(rf: dict[str, np.ndarray], init_off: float) -> bool:
    """D's diagonal moved in some RF, its off-diagonal stayed exactly as initialised."""
    return (bool(np.any(rf["D"][:, 0, 0] != rf["D"][0, 0, 0]) or np.any(rf["D"][:, 1, 1] != rf["D"][0, 1, 1]))
            and all(np.all(v == init_off) for v in _off_diagonal(rf["D"])))


# Evidence, per setting, that the path really ran (not just that the model fits).
PATH_EVIDENCE: dict[str, Any] = {
    "default": lambda lw, rf: _learned_diagonal_only(rf, 0.0) and np.all(rf["alpha"] <= 50.0),
    # BiSquare has compact support (q < 4): far from every centre the activation is exactly 0,
    # where a Gaussian's is merely tiny
    "bisquare": lambda lw, rf: lw.predict_full([1.6, 1.6])[2][0] == 0.0,
    "full": lambda lw, rf: bool(np.any(rf["D"][:, 0, 1] != 0.0)) and np.array_equal(rf["D"],
                                                                                np.swapaxes(rf["D"], 1, 2)),
    # IDBD moves the learning rates both ways (without meta they can only be halved)
    "meta_diag": lambda lw, rf: bool(np.any(rf["alpha"][:, 0, 0] > 50.0)) and np.all(rf["alpha"][:, 0, 1] == 50.0),
    "meta_full": lambda lw, rf: bool(np.any(rf["alpha"][:, 0, 1] != 250.0)) and bool(np.any(rf["D"][:, 0, 1] != 0)),
    "diag_only_full_init": lambda lw, rf: _learned_diagonal_only(rf, 10.0),
    "fixed_D": lambda lw, rf: bool(np.all(rf["D"] == 50.0 * np.eye(2))),
}


@pytest.mark.parametrize(("path", "settings", "max_nmse"), [
    ("default", {"init_D": 50.0}, 0.12),
    ("bisquare", {"init_D": 50.0, "kernel": "bisquare"}, 0.12),
    ("full", {"init_D": 50.0, "diag_only": False}, 0.12),
    ("meta_diag", {"init_D": 50.0, "meta": True}, 0.12),
    ("meta_full", {"init_D": 25.0, "init_alpha": 250.0, "w_gen": 0.2, "diag_only": False, "meta": True}, 0.12),
    ("diag_only_full_init", {"init_D": [[50.0, 10.0], [10.0, 40.0]]}, 0.15),
    ("fixed_D", {"init_D": 50.0, "update_D": False}, 0.15),
])
def test_every_path_learns_the_cross_and_stays_finite(path: str, settings: dict[str, Any],
                                                      max_nmse: float) -> None:
    lw = LWPR(2, 1, **settings)
    train_cross(lw, n=500, epochs=8)
    rf = lw.rfs(0)
    for name, v in rf.items():
        assert np.all(np.isfinite(v)), name
    nmse = grid_nmse(lw)
    assert nmse < max_nmse, f"{settings}: nMSE {nmse}"
    assert 10 <= lw.summary()["model_size"] <= 80
    assert PATH_EVIDENCE[path](lw, rf), f"{path}: no sign that this code path ran"


def test_full_metric_with_meta_matches_the_reference_statistics() -> None:
    """The reference's Matlab-test settings (init_D = 25·I, init_alpha = 250, w_gen = 0.2, full D,
    meta) on a fixed 500-sample set × 20 epochs, N(0, 0.1²): the C library gives test nMSE
    0.040 ± 0.005 and 40.8 ± 2.7 RFs over 10 seeds (the reference C library). Our mean over 3 seeds
    must lie within the spread of a 3-seed mean (with margin), and meta must beat plain."""
    def run(meta: bool, seed: int) -> tuple[float, int]:
        lw = LWPR(2, 1, init_D=25.0, init_alpha=250.0, w_gen=0.2, diag_only=False, meta=meta)
        rng = np.random.default_rng(seed)
        X = rng.uniform(-1, 1, (500, 2))
        Y = cross(X) + rng.normal(0, 0.1, 500)
        for _ in range(20):
            for i in rng.permutation(500):
                lw.update(X[i], Y[i:i + 1])
        return grid_nmse(lw), lw.summary()["model_size"]

    meta = [run(True, seed) for seed in range(3)]
    nmse, rfs = np.mean([m[0] for m in meta]), np.mean([m[1] for m in meta])
    assert 0.025 < nmse < 0.055, meta
    assert 35 <= rfs <= 46, meta
    assert np.mean([run(False, seed)[0] for seed in range(3)]) > nmse


def test_one_input_and_projection_growth() -> None:
    # N = 1 (a single projection), and N = 4 where PLS directions are added
    lw = LWPR(1, 1, init_D=50.0)
    rng = np.random.default_rng(3)
    for x in rng.uniform(-1, 1, 3000):
        lw.update([x], [math.sin(3 * x)])
    xs = np.linspace(-0.9, 0.9, 37)
    err = [lw.predict([x])[0] - math.sin(3 * x) for x in xs]
    assert np.sqrt(np.mean(np.square(err))) < 0.04
    assert lw.summary()["max_nreg"] == 1
    lw = LWPR(4, 1, init_D=2.0)
    w = np.array([0.5, -1.0, 2.0, 0.3])
    for x in rng.uniform(-1, 1, (3000, 4)):
        lw.update(x, [w @ x + 0.1])
    assert lw.summary()["max_nreg"] > 2
    X = rng.uniform(-0.8, 0.8, (50, 4))
    assert np.max(np.abs([lw.predict(x)[0] - (w @ x + 0.1) for x in X])) < 0.05


def test_outputs_are_independent_and_normalised() -> None:
    # two outputs learned together equal two models learned separately; norm_out scales back
    rng = np.random.default_rng(4)
    X = rng.uniform(-1, 1, (800, 2))
    Y = np.stack([cross(X), 3.0 * X[:, 0] - X[:, 1]], axis=1)
    both = LWPR(2, 2, init_D=30.0, norm_in=[1.0, 2.0], norm_out=[1.0, 4.0])
    one = LWPR(2, 1, init_D=30.0, norm_in=[1.0, 2.0], norm_out=4.0)
    for x, y in zip(X, Y):
        both.update(x, y)
        one.update(x, y[1:])
    for x in X[:50]:
        assert both.predict(x)[1] == one.predict(x)[0]
        assert both.predict_std(x)[1][1] == one.predict_std(x)[1][0]
    assert both.summary()["rfs_per_output"][1] == one.summary()["model_size"]


def test_prediction_cutoff_and_empty_confidence() -> None:
    lw = LWPR(2, 1, init_D=50.0)
    y, conf, w = lw.predict_full([0.0, 0.0])
    assert y[0] == 0.0 and conf[0] == 1e20 and w[0] == 0.0
    train_cross(lw, n=300, epochs=3)
    far = np.array([5.0, 5.0])
    assert lw.predict(far)[0] == 0.0 and lw.predict_std(far)[1][0] == 1e20
    x = np.array([0.3, -0.2])
    assert lw.predict_full(x, cutoff=0.001)[0][0] == lw.predict(x)[0]
    y_all = lw.predict_full(x, cutoff=0.0)[0][0]
    y_half = lw.predict_full(x, cutoff=0.5)[0][0]
    assert y_all != y_half
    st = lw.get_state()
    st["params"]["cutoff"] = 0.5
    assert LWPR.from_state(st).predict(x)[0] == y_half


@pytest.mark.parametrize(("rule", "survivor"), [("wider", 0.5), ("narrower", 0.0)])
def test_pruning_rule(rule: str, survivor: float) -> None:
    """Two overlapping RFs: the C library prunes the wider (smaller trace), Matlab the narrower."""
    lw = LWPR(1, 1, init_D=25.0, w_prune=0.5, update_D=False, prune_rule=rule)
    lw.update([0.0], [1.0])
    lw.update([0.5], [1.0])  # activation of the first RF there is exp(-3.125) < w_gen: new RF
    assert lw.summary()["model_size"] == 2
    st = lw.get_state()
    D = unpack_array(st["data"]["rf"]["D"])
    D[0, 0, 0, 0], D[0, 1, 0, 0] = 4.0, 9.0  # RF at 0 wide, RF at 0.5 narrow
    st["data"]["rf"]["D"] = pack_array(D)
    lw = LWPR.from_state(st)
    lw.update([0.25], [1.0])  # activations 0.88 and 0.75: both above w_prune
    s = lw.summary()
    assert s["model_size"] == 1 and s["n_pruned"] == [1]
    assert lw.rfs(0)["c"][0, 0] == survivor


# ------------------------------------------------------------------------------------- state
@pytest.mark.parametrize("settings", [
    {"init_D": 50.0, "init_alpha": 250.0, "w_gen": 0.2},
    {"init_D": 25.0, "diag_only": False, "meta": True, "kernel": "bisquare", "norm_out": 2.0},
])
def test_state_round_trip_mid_training_is_exact(settings: dict[str, Any]) -> None:
    rng = np.random.default_rng(8)
    X = rng.uniform(-1, 1, (1500, 2))
    Y = cross(X) + rng.uniform(-0.05, 0.05, 1500)
    lw = LWPR(2, 1, **settings)
    for x, y in zip(X[:700], Y[:700]):
        lw.update(x, y[None])
    clone = from_state(msgpack.unpackb(state_bytes(lw), raw=False))
    copy = lw.copy()
    assert state_bytes(clone) == state_bytes(lw) == state_bytes(copy)
    for x, y in zip(X[700:], Y[700:]):
        a = lw.update_return(x, y[None])
        assert np.array_equal(a, clone.update_return(x, y[None]))
        assert np.array_equal(a, copy.update_return(x, y[None]))
    for x in GRID[::13]:
        assert np.array_equal(np.concatenate(lw.predict_full(x)),
                              np.concatenate(clone.predict_full(x)))
    assert state_bytes(clone) == state_bytes(lw) == state_bytes(copy)
    assert clone.summary() == lw.summary()


def test_reset_and_copy_independence() -> None:
    lw = LWPR(2, 1, init_D=50.0)
    train_cross(lw, n=200, epochs=2)
    twin = lw.copy()
    lw.update([0.1, 0.1], [5.0])
    assert state_bytes(twin) != state_bytes(lw)
    lw.reset()
    s = lw.summary()
    assert s["n_samples"] == 0 and s["model_size"] == 0
    assert lw.predict([0.0, 0.0])[0] == 0.0
    assert state_bytes(lw) == state_bytes(LWPR(2, 1, init_D=50.0))


def test_bad_sample_changes_nothing() -> None:
    lw = LWPR(2, 2, init_D=20.0)
    for x in np.random.default_rng(1).uniform(-1, 1, (100, 2)):
        lw.update(x, [x[0], x[1]])
    before = state_bytes(lw)
    for x, y in [([0.1, float("nan")], [0.0, 0.0]), ([0.1, 0.2], [float("inf"), 0.0]),
                 (np.array([np.nan, 0.0, 0.2])[::2], [0.0, 0.0]), ([0.1], [0.0, 0.0])]:
        with pytest.raises(InputError):
            lw.update(x, y)
        assert state_bytes(lw) == before
    with pytest.raises(InputError, match="finite"):
        lw.predict(np.array([np.inf, 0.0]))
    # non-contiguous but valid input takes the checked path and gives the same answer
    strided = np.array([0.3, 9.0, -0.2])[::2]
    assert np.array_equal(lw.predict(strided), lw.predict(np.ascontiguousarray(strided)))
    read_only = np.array([0.3, -0.2])
    read_only.flags.writeable = False
    assert np.array_equal(lw.predict(read_only), lw.predict(np.array([0.3, -0.2])))
    assert lw.predict([0.3, -0.2]).tolist() == lw.predict((0.3, -0.2)).tolist()


# ------------------------------------------------------------------------------------- memory cap
@pytest.mark.parametrize("policy", ["recycle", "stop"])
def test_rf_cap_bounds_memory(policy: str) -> None:
    cap = 12
    lw = LWPR(2, 2, init_D=50.0, max_rfs=cap, rf_cap_policy=policy)
    rng = np.random.default_rng(2)
    for i in range(3000):
        x = rng.uniform(-3, 3, 2)
        lw.update(x, [math.sin(x[0]), math.cos(x[1])])
        if i % 100 == 0:
            assert max(lw.summary()["rfs_per_output"]) <= cap
    s = lw.summary()
    assert s["rfs_per_output"] == [cap, cap] and lw._data.shape[1] <= cap
    key = "n_recycled" if policy == "recycle" else "n_refused"
    assert min(s[key]) > 0 and max(s["n_recycled" if policy == "stop" else "n_refused"]) == 0
    assert len(state_bytes(lw)) < 100_000
    assert all(np.all(np.isfinite(v)) for v in lw.rfs(0).values())
    if policy == "recycle":  # the newest region is covered by a fresh RF
        lw.update([2.9, 2.9], [math.sin(2.9), math.cos(2.9)])
        assert lw.predict_full([2.9, 2.9])[2][0] > 0.2


def test_summary_fields() -> None:
    lw = LWPR(6, 3, init_D=10.0, norm_in=(0.5, 0.5, 1.0, 0.25, 0.25, 1.0))
    t = np.arange(3000) / 100.0
    vx, vy = -0.5 * np.sin(0.5 * t), 0.5 * np.cos(0.5 * t)
    X = np.stack([vx, vy, np.full_like(t, 0.5), -0.25 * np.cos(0.5 * t), -0.25 * np.sin(0.5 * t),
                  np.zeros_like(t)], axis=1)
    for x in X:
        lw.update(x, [x[0] + 0.1 * x[3], x[1] + 0.1 * x[4], 0.5 + 0.2 * (x[0] ** 2 - x[1] ** 2)])
    s = lw.summary()
    assert s["learner"] == "lwpr" and s["n_samples"] == 3000
    assert s["model_size"] == sum(s["rfs_per_output"]) and len(s["rfs_per_output"]) == 3
    assert 1 <= s["mean_nreg"] <= 6 and isinstance(s["mean_trD_over_N"], float)
    msgpack.packb(s)  # plain values only
