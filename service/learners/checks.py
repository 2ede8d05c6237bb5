"""Conformance checks for learners (in the spirit of river's ``check_estimator``).

A learner that passes every check here keeps the promises the compensator and the server rely on:
zero output before learning, predict without side effects, an exact state round trip (later
learning included), bounded memory, bad input refused with nothing changed, a constant learned,
bounded on rank-deficient inputs, reset and copy that do what they say, documented parameters,
and bad parameters named. Any learner in :data:`~ffcomp.service.learners.REGISTRY` can be checked:

    >>> from ffcomp.service.learners.checks import check_learner
    >>> check_learner("rls")                       # raises AssertionError naming what failed

A learner not shipped here needs its own :class:`LearnerCase` (its parameters for the checks'
problems). :data:`CHECKS` lists the checks, each ``check(name, case)``, so that a test suite can
run them one by one (``tests/test_conformance.py`` does, for every shipped learner).
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any, Callable

import msgpack
import numpy as np

from ffcomp.service.errors import ConfigError, InputError, StateError
from ffcomp.service.learners import REGISTRY, Learner, from_state, learner_params, make
from ffcomp.service.learners.state import unpack_array

N_IN, N_OUT = 3, 2  # the checks' regression problem: a smooth 3 -> 2 function


@dataclass(frozen=True)
class LearnerCase:
    """What the checks need to know of one learner.

    ``params``: small but realistic settings for the 3 -> 2 problem on inputs of order 1;
    ``circle_params``: settings for the 6 -> 3 compensation workload (rank-deficient: ω constant,
    α ≡ 0, so 3 of the 7 directions [x; 1] are excited); ``invalid_params``: (name, value) pairs
    construction must refuse, naming the parameter; ``memory_params`` and ``memory_bound(n_in,
    n_out)``: extra settings under which the model size must reach and never pass the bound."""

    params: dict[str, Any]
    circle_params: dict[str, Any]
    invalid_params: tuple[tuple[str, Any], ...]
    memory_params: dict[str, Any]
    memory_bound: Callable[[int, int], int]


CASES: dict[str, LearnerCase] = {
    "lwpr": LearnerCase(
        params={"init_D": 10.0, "w_gen": 0.2, "init_alpha": 50.0},
        circle_params={"init_D": 10.0, "norm_in": (0.5, 0.5, 1.0, 0.25, 0.25, 1.0)},
        invalid_params=(("init_D", -1.0), ("w_gen", 2.0), ("init_alpha", 0.0)),
        memory_params={"max_rfs": 15}, memory_bound=lambda n_in, n_out: 15 * n_out),  # its receptive-field cap
    "rls": LearnerCase(
        params={"lam": 0.999, "noise": 1e-3, "seed": 7},  # dither on: the generator's state is checked too
        circle_params={"lam": 0.99},
        invalid_params=(("lam", 0.0), ("lam", 1.5), ("delta", -0.1), ("noise", -1.0), ("seed", -1),
                        ("forgetting", "sometimes"), ("trace_max_factor", 0.5)),
        memory_params={}, memory_bound=lambda n_in, n_out: n_out * (n_in + 1)),  # fixed size
    "sogp": LearnerCase(
        params={"length_scale": 0.5, "noise": 0.01, "epsilon": 1e-3, "capacity": 50},
        circle_params={"length_scale": 0.5, "noise": 0.1, "epsilon": 1e-3, "capacity": 30},
        invalid_params=(("capacity", 0), ("noise", -0.1), ("epsilon", 0.0), ("length_scale", -1.0)),
        memory_params={"capacity": 12}, memory_bound=lambda n_in, n_out: 12),  # its capacity
}
"""The shipped learners' cases."""


# ------------------------------------------------------------------------------------- helpers
def _target(x: np.ndarray) -> np.ndarray:
    """A smooth 3 -> 2 function with a non-zero offset."""
    return np.array([math.sin(2.0 * x[0]) + 0.5 * x[1] * x[2] + 0.3, x[0] - 0.7 * x[2] ** 2 - 0.2])


def _stream(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1.0, 1.0, size=(n, N_IN))
    Y = np.array([_target(x) for x in X]) + rng.normal(0.0, 0.01, size=(n, N_OUT))
    return X, Y


def _fresh(name: str, case: LearnerCase, **extra: Any) -> Learner:
    return make(name, N_IN, N_OUT, **{**case.params, **extra})


def _trained(name: str, case: LearnerCase, n: int = 300, seed: int = 1, **extra: Any) -> Learner:
    lrn = _fresh(name, case, **extra)
    X, Y = _stream(n, seed)
    for x, y in zip(X, Y):
        lrn.update(x, y)
    return lrn


def state_bytes(lrn: Learner) -> bytes:
    """The full state, serialised: equal bytes ⇔ identical state (arrays are packed bit-exact)."""
    return msgpack.packb(lrn.get_state(), use_bin_type=True)


def _float_arrays(obj: Any, path: str = "") -> dict[str, np.ndarray]:
    """Every packed array (and float scalar/list) inside a get_state()["data"] tree, by path."""
    out: dict[str, np.ndarray] = {}
    if isinstance(obj, dict) and {"dtype", "shape", "data"} <= set(obj):
        a = unpack_array(obj, path)
        if a.dtype.kind == "f":
            out[path] = a
    elif isinstance(obj, dict):
        for k, v in obj.items():
            out.update(_float_arrays(v, f"{path}/{k}"))
    elif isinstance(obj, (list, tuple)):
        if obj and all(isinstance(v, float) for v in obj):
            out[path] = np.asarray(obj)
        else:
            for i, v in enumerate(obj):
                out.update(_float_arrays(v, f"{path}[{i}]"))
    elif isinstance(obj, float):
        out[path] = np.asarray([obj])
    return out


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


def _circle(n_pass: int) -> tuple[np.ndarray, np.ndarray]:
    """The 6 -> 3 compensation workload: circle R = 1 m at 0.5 m/s, heading fixed, 100 Hz, 60 s a pass."""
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


def _predictions(lrn: Learner) -> np.ndarray:
    return np.array([lrn.predict(x) for x in PROBES])


def _raises(exc: type[BaseException], fn: Callable[[], Any], what: str, match: str | None = None) -> None:
    """``fn()`` must raise ``exc`` (with ``match`` in its message, a regular expression)."""
    try:
        fn()
    except exc as e:
        if match is not None and not re.search(match, str(e)):
            raise AssertionError(f"{what}: {type(e).__name__} does not name {match!r}: {e}") from None
        return
    except Exception as e:
        raise AssertionError(f"{what}: raised {type(e).__name__} ({e}), not {exc.__name__}") from None
    raise AssertionError(f"{what}: no {exc.__name__} raised")


# ------------------------------------------------------------------------------------- checks
def check_zero_before_learning(name: str, case: LearnerCase) -> None:
    lrn = _fresh(name, case)
    for x in PROBES:
        assert np.array_equal(lrn.predict(x), np.zeros(N_OUT)), f"{name}: predicts non-zero before learning"
        mean, std = lrn.predict_std(x)
        assert np.array_equal(mean, np.zeros(N_OUT)), f"{name}: predict_std mean non-zero before learning"
        assert std.shape == (N_OUT,) and np.all(np.isfinite(std)) and np.all(std >= 0), f"{name}: bad std {std}"
    s = lrn.summary()
    assert s["learner"] == name and s["n_samples"] == 0 and isinstance(s["model_size"], int), f"{name}: summary {s}"


def check_predict_has_no_side_effect(name: str, case: LearnerCase) -> None:
    lrn = _trained(name, case)
    before, summary_before = state_bytes(lrn), lrn.summary()
    for x in PROBES:
        lrn.predict(x)
        lrn.predict_std(x)
    assert state_bytes(lrn) == before, f"{name}: predict changed the state"
    assert lrn.summary() == summary_before, f"{name}: predict changed the summary"


def check_predict_std_shapes(name: str, case: LearnerCase) -> None:
    lrn = _trained(name, case)
    for x in PROBES[:10]:
        mean, std = lrn.predict_std(x)
        assert mean.shape == (N_OUT,) and std.shape == (N_OUT,), f"{name}: shapes {mean.shape}, {std.shape}"
        assert np.all(np.isfinite(mean)) and np.all(np.isfinite(std)) and np.all(std >= 0), f"{name}: {mean}, {std}"
        assert np.array_equal(mean, lrn.predict(x)), f"{name}: predict_std's mean differs from predict"


def check_state_round_trip_is_exact(name: str, case: LearnerCase) -> None:
    lrn = _trained(name, case)
    wire = msgpack.packb(lrn.get_state(), use_bin_type=True)
    clone = from_state(msgpack.unpackb(wire, raw=False))
    assert type(clone) is type(lrn), f"{name}: from_state built a {type(clone).__name__}"
    assert np.array_equal(_predictions(clone), _predictions(lrn)), f"{name}: the restored model predicts differently"
    assert state_bytes(clone) == state_bytes(lrn), f"{name}: the restored state differs"
    X, Y = _stream(200, seed=2)  # identical later learning, bit for bit (any internal generator too)
    for x, y in zip(X, Y):
        lrn.update(x, y)
        clone.update(x, y)
    assert np.array_equal(_predictions(clone), _predictions(lrn)), f"{name}: the restored model learns differently"
    assert state_bytes(clone) == state_bytes(lrn), f"{name}: the states part after learning the same"
    assert clone.summary() == lrn.summary(), f"{name}: the summaries part after learning the same"


def check_state_rejects_foreign_or_versioned(name: str, case: LearnerCase) -> None:
    st = _fresh(name, case).get_state()
    other = next((n for n in sorted(REGISTRY) if n != name), "another-learner")
    _raises(StateError, lambda: from_state({**st, "format_version": 999}), f"{name}: unknown format_version")
    _raises(StateError, lambda: type(_fresh(name, case)).from_state({**st, "learner": other}),
            f"{name}: another learner's state", match="not")
    _raises(StateError, lambda: from_state({k: v for k, v in st.items() if k != "data"}), f"{name}: no data")


def check_memory_bounded(name: str, case: LearnerCase) -> None:
    bound = case.memory_bound(N_IN, N_OUT)
    lrn = _fresh(name, case, **case.memory_params)
    rng = np.random.default_rng(5)  # novel inputs all the time: a box much larger than any kernel width
    sizes = []
    for i in range(1500):
        x = rng.uniform(-20.0, 20.0, size=N_IN)
        lrn.update(x, np.array([math.sin(x[0]), math.cos(x[1])]))
        if i % 50 == 0:
            sizes.append(lrn.summary()["model_size"])
            assert lrn.model_size == sizes[-1], f"{name}: model_size disagrees with the summary"
    size = lrn.summary()["model_size"]
    assert lrn.model_size == size, f"{name}: model_size disagrees with the summary"
    assert size <= bound and max(sizes) <= bound, f"{name}: model_size {max(sizes + [size])} exceeds its bound {bound}"
    assert size == bound, f"{name}: the stream never reached the cap ({size} < {bound}): the check is too weak"
    assert len(state_bytes(lrn)) < 200_000, f"{name}: state of {len(state_bytes(lrn))} bytes"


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


def check_bad_input_raises_and_changes_nothing(name: str, case: LearnerCase) -> None:
    lrn = _trained(name, case, n=100)
    before = state_bytes(lrn)
    good_x, good_y = np.array([0.1, 0.2, 0.3]), np.array([0.5, -0.5])
    for bad in BAD_X:
        _raises(InputError, lambda: lrn.predict(bad), f"{name}: predict({bad!r})")
        _raises(InputError, lambda: lrn.predict_std(bad), f"{name}: predict_std({bad!r})")
        _raises(InputError, lambda: lrn.update(bad, good_y), f"{name}: update({bad!r}, y)")
        assert state_bytes(lrn) == before, f"{name}: state changed after bad x {bad!r}"
    for bad in BAD_Y:
        _raises(InputError, lambda: lrn.update(good_x, bad), f"{name}: update(x, {bad!r})")
        assert state_bytes(lrn) == before, f"{name}: state changed after bad y {bad!r}"
    # InputError is also a ValueError (callers may catch either)
    _raises(ValueError, lambda: lrn.update(good_x, [float("nan"), 0.0]), f"{name}: NaN target as ValueError")


def check_constant_target_is_learned(name: str, case: LearnerCase) -> None:
    const = np.array([0.7, -0.3])
    lrn = _fresh(name, case)
    pool = np.random.default_rng(3).uniform(-1.0, 1.0, size=(200, N_IN))
    for i in range(3000):
        lrn.update(pool[i % len(pool)], const)
    err = np.abs(np.array([lrn.predict(x) for x in pool]) - const).max()
    assert err < 0.05, f"{name}: constant target off by {err:.3g}"


def check_rank_deficient_inputs_stay_bounded(name: str, case: LearnerCase) -> None:
    """30 000 updates on the circle (3 of 7 directions excited): everything stays finite and does
    not grow: each float array's magnitude after 5 passes is within 10x of that after pass 1."""
    X, Y = _circle(5)
    Y = Y + np.random.default_rng(4).normal(0.0, 0.01, size=Y.shape)
    lrn = make(name, 6, 3, **case.circle_params)
    after_first: dict[str, float] = {}
    for i, (x, y) in enumerate(zip(X, Y)):
        lrn.update(x, y)
        if i + 1 == 6000:
            after_first = {k: float(np.abs(a).max(initial=0.0)) for k, a in _float_arrays(lrn.get_state()["data"]).items()}
    arrays = _float_arrays(lrn.get_state()["data"])
    assert arrays, f"{name}: no float arrays found in its state"
    for key, a in arrays.items():
        assert np.all(np.isfinite(a)), f"{name}: {key} is not finite"
        top = float(np.abs(a).max(initial=0.0))
        first = after_first.get(key, top)
        assert top <= 10.0 * first + 1.0, f"{name}: {key} grew from {first:.3g} to {top:.3g}"
    pred = np.array([lrn.predict(x) for x in X[:6000:50]])
    assert np.all(np.isfinite(pred)), f"{name}: non-finite predictions"
    # the fit on the linear outputs shows the model is still useful, not just finite
    rmse = float(np.sqrt(np.mean((pred[:, :2] - Y[:6000:50, :2]) ** 2)))
    assert rmse < 0.05, f"{name}: RMSE {rmse:.3g} on the linear outputs"
    assert all(math.isfinite(v) for v in _numbers(lrn.summary())), f"{name}: non-finite summary"


def check_reset_forgets_everything(name: str, case: LearnerCase) -> None:
    lrn = _trained(name, case)
    assert np.abs(_predictions(lrn)).max() > 0, f"{name}: learned nothing to forget"
    params = lrn.params
    lrn.reset()
    assert np.array_equal(_predictions(lrn), np.zeros((len(PROBES), N_OUT))), f"{name}: predicts after reset"
    assert lrn.summary()["n_samples"] == 0, f"{name}: n_samples after reset"
    assert lrn.params == params, f"{name}: reset changed the parameters"
    assert state_bytes(lrn) == state_bytes(_fresh(name, case)), f"{name}: reset state differs from a fresh one"


def check_copy_is_independent(name: str, case: LearnerCase) -> None:
    lrn = _trained(name, case)
    before = state_bytes(lrn)
    twin = lrn.copy()
    assert state_bytes(twin) == before, f"{name}: the copy differs"
    X, Y = _stream(100, seed=8)
    for x, y in zip(X, Y):
        twin.update(x, y + 1.0)
    assert state_bytes(lrn) == before, f"{name}: learning on the copy changed the original"
    assert not np.array_equal(_predictions(twin), _predictions(lrn)), f"{name}: the copy did not learn"
    twin_state = state_bytes(twin)
    for x, y in zip(X, Y):
        lrn.update(x, y)
    assert state_bytes(twin) == twin_state, f"{name}: learning on the original changed the copy"


def check_params_are_documented_keywords(name: str, case: LearnerCase) -> None:
    known = learner_params(name)
    lrn = _fresh(name, case)
    assert set(lrn.params) == set(known), f"{name}: params {sorted(lrn.params)} != keywords {sorted(known)}"
    for key in case.params:
        assert key in known, f"{name}: the case's {key!r} is not a keyword"
    assert state_bytes(make(name, N_IN, N_OUT, **lrn.params)) == state_bytes(lrn), f"{name}: params rebuild another"


def check_unknown_parameter_is_named(name: str, case: LearnerCase) -> None:
    _raises(ConfigError, lambda: make(name, N_IN, N_OUT, bogus_knob=1), f"{name}: unknown parameter",
            match="bogus_knob")
    for n_in, n_out in ((0, 1), (1, 0), (2.5, 1), (True, 1)):
        _raises(ConfigError, lambda: make(name, n_in, n_out), f"{name}: dimensions {n_in!r}, {n_out!r}")


def check_invalid_parameters_are_named(name: str, case: LearnerCase) -> None:
    for param, value in case.invalid_params:
        _raises(ConfigError, lambda: make(name, N_IN, N_OUT, **{**case.params, param: value}),
                f"{name}: {param}={value!r}", match=param)


CHECKS: tuple[Callable[[str, LearnerCase], None], ...] = (
    check_zero_before_learning, check_predict_has_no_side_effect, check_predict_std_shapes,
    check_state_round_trip_is_exact, check_state_rejects_foreign_or_versioned, check_memory_bounded,
    check_bad_input_raises_and_changes_nothing, check_constant_target_is_learned,
    check_rank_deficient_inputs_stay_bounded, check_reset_forgets_everything, check_copy_is_independent,
    check_params_are_documented_keywords, check_unknown_parameter_is_named, check_invalid_parameters_are_named,
)


def check_learner(name: str, case: LearnerCase | None = None) -> None:
    """Run every check on learner ``name`` (its shipped case unless given); AssertionError on the first failure."""
    if case is None:
        if name not in CASES:
            raise ConfigError(f"no LearnerCase for learner {name!r}: pass one (shipped: {', '.join(sorted(CASES))})")
        case = CASES[name]
    for check in CHECKS:
        check(name, case)
