"""One conformance suite for every learner in the registry (river's check_estimator idea).

Every learner in ``service.learners.REGISTRY`` must pass every test here; a learner whose module
does not import fails loudly (no skips). Per learner, ``CASES`` holds a small but realistic
parameter set for a 3→2 problem, and ``CIRCLE_PARAMS`` the settings for the 6→3 compensation
workload (the rank-deficient one: ω constant, α ≡ 0, so 3 of the 7 directions [x; 1] are excited).
"""
from __future__ import annotations

import math
from typing import Any, Callable

import msgpack
import numpy as np
import pytest

from ffcomp.service.errors import ConfigError, InputError, StateError
from ffcomp.service.learners import REGISTRY, Learner, from_state, learner_params, make

N_IN, N_OUT = 3, 2

# Small-but-realistic settings on inputs of order 1.
CASES: dict[str, dict[str, Any]] = {
    "lwpr": {"init_D": 10.0, "w_gen": 0.2, "init_alpha": 50.0},
    # Dither on, so the generator state is exercised by the snapshot tests.
    "rls": {"lam": 0.999, "noise": 1e-3, "seed": 7},
    "sogp": {"length_scale": 0.5, "noise": 0.01, "epsilon": 1e-3, "capacity": 50},
}

# Settings for the 6→3 compensation workload (raw inputs (vx, vy, ω, ax, ay, α)).
CIRCLE_PARAMS: dict[str, dict[str, Any]] = {
    "lwpr": {"init_D": 10.0, "norm_in": (0.5, 0.5, 1.0, 0.25, 0.25, 1.0)},
    "rls": {"lam": 0.99},
    "sogp": {"length_scale": 0.5, "noise": 0.1, "epsilon": 1e-3, "capacity": 30},
}

# A value (or set of values) per learner that must be rejected at construction, by parameter name.
INVALID_PARAMS: dict[str, list[tuple[str, Any]]] = {
    "lwpr": [("init_D", -1.0), ("w_gen", 2.0), ("init_alpha", 0.0)],
    "rls": [("lam", 0.0), ("lam", 1.5), ("delta", -0.1), ("noise", -1.0), ("seed", -1),
            ("forgetting", "sometimes"), ("trace_max_factor", 0.5)],
    "sogp": [("capacity", 0), ("noise", -0.1), ("epsilon", 0.0), ("length_scale", -1.0)],
}

# Per learner: (extra params for a memory test, the bound the model size must respect).
# RLS is fixed-size by construction; SOGP is capped by capacity; LWPR by its receptive-field cap.
MEMORY_CASES: dict[str, tuple[dict[str, Any], Callable[[int, int], int]]] = {
    "lwpr": ({"max_rfs": 15}, lambda n_in, n_out: 15 * n_out),
    "rls": ({}, lambda n_in, n_out: n_out * (n_in + 1)),
    "sogp": ({"capacity": 12}, lambda n_in, n_out: 12),
}

LEARNERS = sorted(REGISTRY)


def test_every_registered_learner_has_a_case() -> None:
    for table in (CASES, CIRCLE_PARAMS, INVALID_PARAMS, MEMORY_CASES):
        assert sorted(table) == LEARNERS


# ------------------------------------------------------------------------------------- helpers
def target(x: np.ndarray) -> np.ndarray:
    """A smooth 3→2 function with a non-zero offset."""
    return np.array([math.sin(2.0 * x[0]) + 0.5 * x[1] * x[2] + 0.3, x[0] - 0.7 * x[2] ** 2 - 0.2])


def stream(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1.0, 1.0, size=(n, N_IN))
    Y = np.array([target(x) for x in X]) + rng.normal(0.0, 0.01, size=(n, N_OUT))
    return X, Y


def fresh(name: str, **extra: Any) -> Learner:
    return make(name, N_IN, N_OUT, **{**CASES[name], **extra})


def trained(name: str, n: int = 300, seed: int = 1, **extra: Any) -> Learner:
    lrn = fresh(name, **extra)
    X, Y = stream(n, seed)
    for x, y in zip(X, Y):
        lrn.update(x, y)
    return lrn


def state_bytes(lrn: Learner) -> bytes:
    """The full state, serialised: equal bytes ⇔ identical state (arrays are packed bit-exact)."""
    return msgpack.packb(lrn.get_state(), use_bin_type=True)


def float_arrays(obj: Any, path: str = "") -> dict[str, np.ndarray]:
    """Every packed array (and float scalar/list) inside a get_state()["data"] tree, by path."""
    from ffcomp.service.learners.state import unpack_array

    out: dict[str, np.ndarray] = {}
    if isinstance(obj, dict) and {"dtype", "shape", "data"} <= set(obj):
        a = unpack_array(obj, path)
        if a.dtype.kind == "f":
            out[path] = a
    elif isinstance(obj, dict):
        for k, v in obj.items():
            out.update(float_arrays(v, f"{path}/{k}"))
    elif isinstance(obj, (list, tuple)):
        if obj and all(isinstance(v, float) for v in obj):
            out[path] = np.asarray(obj)
        else:
            for i, v in enumerate(obj):
                out.update(float_arrays(v, f"{path}[{i}]"))
    elif isinstance(obj, float):
        out[path] = np.asarray([obj])
    return out


def circle(n_pass: int) -> tuple[np.ndarray, np.ndarray]:
    """The 6→3 compensation workload: circle R = 1 m at 0.5 m/s, heading fixed, 100 Hz, 60 s a pass."""
    t = np.arange(6000) / 100.0
    v, w = 0.5, 0.5
    vx, vy = -v * np.sin(w * t), v * np.cos(w * t)
    ax, ay = -v * w * np.cos(w * t), -v * w * np.sin(w * t)
    X = np.stack([vx, vy, np.full_like(t, w), ax, ay, np.zeros_like(t)], axis=1)
    c, s = math.cos(math.radians(10.0)), math.sin(math.radians(10.0))
    Y = np.stack(
        [c * vx - s * vy + 0.1 * ax + 0.02, s * vx + c * vy + 0.1 * ay - 0.01,
         w + 0.03 + 0.2 * (vx**2 - vy**2)], axis=1)
    return np.tile(X, (n_pass, 1)), np.tile(Y, (n_pass, 1))


PROBES = np.random.default_rng(99).uniform(-1.0, 1.0, size=(40, N_IN))


def predictions(lrn: Learner) -> np.ndarray:
    return np.array([lrn.predict(x) for x in PROBES])


# ------------------------------------------------------------------------------------- tests
@pytest.mark.parametrize("name", LEARNERS)
def test_zero_before_learning(name: str) -> None:
    lrn = fresh(name)
    for x in PROBES:
        assert np.array_equal(lrn.predict(x), np.zeros(N_OUT))
        mean, std = lrn.predict_std(x)
        assert np.array_equal(mean, np.zeros(N_OUT))
        assert std.shape == (N_OUT,) and np.all(np.isfinite(std)) and np.all(std >= 0)
    s = lrn.summary()
    assert s["learner"] == name and s["n_samples"] == 0 and isinstance(s["model_size"], int)


@pytest.mark.parametrize("name", LEARNERS)
def test_predict_has_no_side_effect(name: str) -> None:
    lrn = trained(name)
    before, summary_before = state_bytes(lrn), lrn.summary()
    for x in PROBES:
        lrn.predict(x)
        lrn.predict_std(x)
    assert state_bytes(lrn) == before
    assert lrn.summary() == summary_before


@pytest.mark.parametrize("name", LEARNERS)
def test_predict_std_shapes(name: str) -> None:
    lrn = trained(name)
    for x in PROBES[:10]:
        mean, std = lrn.predict_std(x)
        assert mean.shape == (N_OUT,) and std.shape == (N_OUT,)
        assert np.all(np.isfinite(mean)) and np.all(np.isfinite(std)) and np.all(std >= 0)
        assert np.array_equal(mean, lrn.predict(x))  # one mean, whichever call computes it


@pytest.mark.parametrize("name", LEARNERS)
def test_state_round_trip_is_exact(name: str) -> None:
    lrn = trained(name)
    wire = msgpack.packb(lrn.get_state(), use_bin_type=True)
    clone = from_state(msgpack.unpackb(wire, raw=False))
    assert type(clone) is type(lrn)
    assert np.array_equal(predictions(clone), predictions(lrn))
    assert state_bytes(clone) == state_bytes(lrn)
    # Identical later learning, bit for bit (includes any internal random generator).
    X, Y = stream(200, seed=2)
    for x, y in zip(X, Y):
        lrn.update(x, y)
        clone.update(x, y)
    assert np.array_equal(predictions(clone), predictions(lrn))
    assert state_bytes(clone) == state_bytes(lrn)
    assert clone.summary() == lrn.summary()


@pytest.mark.parametrize("name", LEARNERS)
def test_state_rejects_foreign_or_versioned(name: str) -> None:
    st = fresh(name).get_state()
    other = next(n for n in LEARNERS if n != name)
    with pytest.raises(StateError):
        from_state({**st, "format_version": 999})
    with pytest.raises(StateError, match="not"):
        type(fresh(name)).from_state({**st, "learner": other})
    with pytest.raises(StateError):
        from_state({k: v for k, v in st.items() if k != "data"})


@pytest.mark.parametrize("name", LEARNERS)
def test_memory_bounded(name: str) -> None:
    extra, bound_of = MEMORY_CASES[name]
    bound = bound_of(N_IN, N_OUT)
    lrn = fresh(name, **extra)
    # Novel inputs all the time: spread over a box much larger than any kernel width.
    rng = np.random.default_rng(5)
    sizes = []
    for i in range(1500):
        x = rng.uniform(-20.0, 20.0, size=N_IN)
        lrn.update(x, np.array([math.sin(x[0]), math.cos(x[1])]))
        if i % 50 == 0:
            sizes.append(lrn.summary()["model_size"])
            assert lrn.model_size == sizes[-1]  # the cheap property agrees with the summary
    size = lrn.summary()["model_size"]
    assert lrn.model_size == size
    assert size <= bound, f"{name}: model_size {size} exceeds its bound {bound}"
    assert max(sizes) <= bound
    assert size == bound, f"{name}: the stream never reached the cap ({size} < {bound}): test too weak"
    assert len(state_bytes(lrn)) < 200_000


BAD_X: list[Any] = [
    [0.1, float("nan"), 0.2],
    [0.1, float("inf"), 0.2],
    [-float("inf"), 0.0, 0.0],
    [0.1, 0.2],                       # too short
    [0.1, 0.2, 0.3, 0.4],             # too long
    [[0.1, 0.2, 0.3]],                # wrong rank
    np.zeros((3, 1)),
    ["0.1", "0.2", "0.3"],            # strings are not numbers
    [True, False, True],              # nor are booleans
    None,
    "abc",
    [0.1, None, 0.3],
    [1j, 0.0, 0.0],
    {"a": 1},
    # float64 arrays take the learners' fast paths (checks inside the compiled kernels)
    np.array([0.1, np.nan, 0.2]),
    np.array([np.inf, 0.0, 0.0]),
    np.array([0.1, 0.2]),
    np.array([0.1, 0.2, 0.3, 0.4]),
    np.array([0.1, 9.0, np.nan, 9.0, 0.2])[::2],  # strided, with a NaN
    np.array([0.1, 0.2, 0.3], dtype=np.float32)[:2],
]
BAD_Y: list[Any] = [[float("nan"), 0.0], [0.0, float("inf")], [0.0], [0.0, 0.0, 0.0], None, ["1", "2"],
                    np.array([np.nan, 0.0]), np.array([0.0, -np.inf]), np.array([0.0]),
                    np.array([0.0, 0.0, 0.0])]


@pytest.mark.parametrize("name", LEARNERS)
def test_bad_input_raises_and_changes_nothing(name: str) -> None:
    lrn = trained(name, n=100)
    before = state_bytes(lrn)
    good_x, good_y = np.array([0.1, 0.2, 0.3]), np.array([0.5, -0.5])
    for bad in BAD_X:
        with pytest.raises(InputError):
            lrn.predict(bad)
        with pytest.raises(InputError):
            lrn.predict_std(bad)
        with pytest.raises(InputError):
            lrn.update(bad, good_y)
        assert state_bytes(lrn) == before, f"state changed after bad x {bad!r}"
    for bad in BAD_Y:
        with pytest.raises(InputError):
            lrn.update(good_x, bad)
        assert state_bytes(lrn) == before, f"state changed after bad y {bad!r}"
    # InputError is also a ValueError (callers may catch either).
    with pytest.raises(ValueError):
        lrn.update(good_x, [float("nan"), 0.0])


@pytest.mark.parametrize("name", LEARNERS)
def test_constant_target_is_learned(name: str) -> None:
    const = np.array([0.7, -0.3])
    lrn = fresh(name)
    rng = np.random.default_rng(3)
    pool = rng.uniform(-1.0, 1.0, size=(200, N_IN))
    for i in range(3000):
        lrn.update(pool[i % len(pool)], const)
    pred = np.array([lrn.predict(x) for x in pool])
    err = np.abs(pred - const).max()
    assert err < 0.05, f"{name}: constant target off by {err:.3g}"


@pytest.mark.parametrize("name", LEARNERS)
def test_rank_deficient_inputs_stay_bounded(name: str) -> None:
    """30 000 updates on the circle (3 of 7 directions excited): everything stays finite and does
    not grow: each float array's magnitude after 5 passes is within 10× of that after pass 1."""
    X, Y = circle(5)
    Y = Y + np.random.default_rng(4).normal(0.0, 0.01, size=Y.shape)
    lrn = make(name, 6, 3, **CIRCLE_PARAMS[name])
    after_first: dict[str, float] = {}
    for i, (x, y) in enumerate(zip(X, Y)):
        lrn.update(x, y)
        if i + 1 == 6000:
            after_first = {k: float(np.abs(a).max(initial=0.0))
                           for k, a in float_arrays(lrn.get_state()["data"]).items()}
    arrays = float_arrays(lrn.get_state()["data"])
    assert arrays, f"{name}: no float arrays found in its state"
    for key, a in arrays.items():
        assert np.all(np.isfinite(a)), f"{name}: {key} is not finite"
        top = float(np.abs(a).max(initial=0.0))
        first = after_first.get(key, top)
        assert top <= 10.0 * first + 1.0, f"{name}: {key} grew from {first:.3g} to {top:.3g}"
    pred = np.array([lrn.predict(x) for x in X[:6000:50]])
    assert np.all(np.isfinite(pred))
    # Fitting quality on the linear outputs proves the model is still useful, not just finite.
    assert np.sqrt(np.mean((pred[:, :2] - Y[:6000:50, :2]) ** 2)) < 0.05
    assert all(math.isfinite(v) for v in _numbers(lrn.summary()))


def _numbers(obj: Any) -> list[float]:
    if isinstance(obj, bool):
        return []
    if isinstance(obj, (int, float)):
        return [float(obj)]
    if isinstance(obj, dict):
        return [v for x in obj.values() for v in _numbers(x)]
    if isinstance(obj, (list, tuple)):
        return [v for x in obj for v in _numbers(x)]
    return []


@pytest.mark.parametrize("name", LEARNERS)
def test_reset_forgets_everything(name: str) -> None:
    lrn = trained(name)
    assert np.abs(predictions(lrn)).max() > 0
    params = lrn.params
    lrn.reset()
    assert np.array_equal(predictions(lrn), np.zeros((len(PROBES), N_OUT)))
    assert lrn.summary()["n_samples"] == 0
    assert lrn.params == params
    assert state_bytes(lrn) == state_bytes(fresh(name))


@pytest.mark.parametrize("name", LEARNERS)
def test_copy_is_independent(name: str) -> None:
    lrn = trained(name)
    before = state_bytes(lrn)
    twin = lrn.copy()
    assert state_bytes(twin) == before
    X, Y = stream(100, seed=8)
    for x, y in zip(X, Y):
        twin.update(x, y + 1.0)
    assert state_bytes(lrn) == before
    assert not np.array_equal(predictions(twin), predictions(lrn))
    # And the other way round.
    twin_state = state_bytes(twin)
    for x, y in zip(X, Y):
        lrn.update(x, y)
    assert state_bytes(twin) == twin_state


@pytest.mark.parametrize("name", LEARNERS)
def test_params_are_documented_keywords(name: str) -> None:
    known = learner_params(name)
    lrn = fresh(name)
    assert set(lrn.params) == set(known), f"{name}: params {sorted(lrn.params)} != keywords {sorted(known)}"
    for key in CASES[name]:
        assert key in known
    # params rebuild an identical learner
    assert state_bytes(make(name, N_IN, N_OUT, **lrn.params)) == state_bytes(lrn)


@pytest.mark.parametrize("name", LEARNERS)
def test_unknown_parameter_is_named(name: str) -> None:
    with pytest.raises(ConfigError, match="bogus_knob"):
        make(name, N_IN, N_OUT, bogus_knob=1)
    for n_in, n_out in ((0, 1), (1, 0), (2.5, 1), (True, 1)):
        with pytest.raises(ConfigError):
            make(name, n_in, n_out)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "name,param,value",
    [(n, p, v) for n in LEARNERS for p, v in INVALID_PARAMS[n]],
)
def test_invalid_parameter_is_named(name: str, param: str, value: Any) -> None:
    with pytest.raises(ConfigError, match=param):
        make(name, N_IN, N_OUT, **{**CASES[name], param: value})
