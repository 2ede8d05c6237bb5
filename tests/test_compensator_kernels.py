"""The compiled predict and learn steps (service/compensator_kernels.py) against the Python path.

Recordings replay bit for bit, so the compiled steps must give exactly the Python path's numbers:
two compensators, one on each path, get the same stream (signed zeros, v_des = 0, errors and labels
beyond their clips, freezes, a non-finite model), and every reply, label, error and the final state
must agree to the bit.
"""
from __future__ import annotations

from typing import Any

import msgpack
import numpy as np
import pytest

from ffcomp.service.compensator import Compensator, CompensatorSettings
from ffcomp.service.learners import make
from ffcomp.service.learners._lwpr_kernels import field_slices

SSL_LIKE: dict[str, Any] = {
    "n_axes": 3, "use_acc": True, "input_bounds": [2.0, 2.0, 10.0, 3.0, 3.0, 50.0],
    "output_bounds": [1.0, 1.0, 5.0], "error_clip": [1.0, 1.0, 5.0], "k": 1.0, "min_samples": 40,
    "guard": True, "guard_window": 60.0, "guard_z": 2.0, "residual_lam": 0.995, "label_filter": 1.5,
    "guard_block": 10,
}
LWPR_PARAMS = {"init_D": 50.0, "w_gen": 0.1, "init_alpha": 250.0, "meta": True, "final_lambda": 0.9999}

VARIANTS = {
    "ssl_preset_like": {},
    "no_guard_no_residual": {"guard": False, "residual_lam": 0.0},
    "guard_only_no_zero_rule": {"residual_lam": 0.0, "zero_if_v_des_zero": False, "k": [0.5, 1.0, 1.5]},
    # the guard's lagged response and a change test sensitive enough to fire on this stream
    "guard_lagged_and_changing": {"guard_response": 4.0, "guard_change_z": 1.0, "guard_window": 400.0},
    "guard_lagged_and_changing_per_sample": {"guard_response": 4.0, "guard_change_z": 1.0, "guard_window": 400.0,
                                             "guard_block": 1},
    # the label unfiltered (the presets filter it), and a stronger filter with the guard's own lag on top
    "label_unfiltered": {"label_filter": 1.0},
    "label_filtered_guard_lagged": {"label_filter": 2.5, "guard_response": 3.0},
    "guard_per_axis_from_the_start": {"guard_joint_ramp": False},
    # the guard's standard errors per sample (before guard_block), and from blocks of another size
    "guard_per_sample": {"guard_block": 1},
    "guard_blocks_of_4_lagged_no_zero_rule": {"guard_block": 4, "guard_response": 3.0, "zero_if_v_des_zero": False},
}

CHANGING = {"guard_lagged_and_changing", "guard_lagged_and_changing_per_sample"}
"""the variants whose stream changes at sample 700, with a change test that fires on it"""


def pair(**overrides: Any) -> tuple[Compensator, Compensator]:
    s = CompensatorSettings.from_dict({**SSL_LIKE, **overrides})
    compiled = Compensator(make("lwpr", s.n_in, s.n_axes, **LWPR_PARAMS), s)
    python = Compensator(make("lwpr", s.n_in, s.n_axes, **LWPR_PARAMS), s)
    python._steps = None
    assert compiled._steps is not None
    return compiled, python


def stream(n: int, seed: int, change_at: int | None = None) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(state, Δv applied, v_meas): smooth motion with signed zeros, stops and wild measurements;
    from ``change_at`` on the robot's error changes sign (a repaired wheel, for the guard)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        t = 0.01 * i
        v = np.array([0.8 * np.sin(t), 0.6 * np.cos(0.7 * t), 2.0 * np.sin(0.3 * t)])
        a = np.array([0.8 * np.cos(t), -0.42 * np.sin(0.7 * t), 0.6 * np.cos(0.3 * t)])
        kind = i % 17
        if kind == 3:
            v[:] = 0.0
        elif kind == 5:
            v[:] = -0.0
        elif kind == 7:
            v[1] = -0.0
            a[0] = -0.0
        dv = rng.normal(0.0, 0.05, 3)
        if kind == 9:
            dv[2] = -0.0
        sign = -1.0 if change_at is not None and i >= change_at else 1.0
        vm = v + sign * (0.1 * v + 0.05) + rng.normal(0.0, 0.01, 3)
        if kind == 11:
            vm += np.array([3.0, -3.0, 20.0])  # beyond error_clip: clipped errors and labels
        if kind == 13:
            vm = v.copy()  # zero error, exactly
        out.append((np.concatenate([v, a]), dv, vm))
    return out


def bits(x: Any) -> bytes:
    return np.asarray(x, dtype=np.float64).tobytes()


def state_bytes(comp: Compensator) -> bytes:
    return msgpack.packb(comp.get_state(), use_bin_type=True)


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_compiled_steps_match_the_python_path_bit_for_bit(variant: str) -> None:
    compiled, python = pair(**VARIANTS[variant])
    changing = variant in CHANGING
    for i, (state, dv, vm) in enumerate(stream(1300, seed=len(variant), change_at=700 if changing else None)):
        if changing and i == 700:  # both guards' recent window: no gain where the whole window had one
            for comp in (compiled, python):
                g = comp.guard.get_state()
                g["recent"] = [[100.0] * 3, [0.0] * 3, [100.0] * 3, [100.0] * 3]
                comp.guard.set_state(g)
        if i in (600, 640):  # frozen for a while: predicts go on, nothing is learned
            compiled.freeze() if i == 600 else compiled.unfreeze()
            python.freeze() if i == 600 else python.unfreeze()
        a, b = compiled.predict_lists(state), python.predict_lists(state)
        assert (bits(a[0]), bits(a[1]), a[2]) == (bits(b[0]), bits(b[1]), b[2]), i
        ra, rb = compiled.learn(state, dv, vm), python.learn(state, dv, vm)
        assert (bits(ra.label), bits(ra.error), ra.learned, ra.restored) == \
            (bits(rb.label), bits(rb.error), rb.learned, rb.restored), i
        assert compiled.guard is None or compiled.guard.gain_list == python.guard.gain_list
    assert compiled.trained and compiled.learner.model_size > 3
    if changing:
        assert compiled.guard.changes.sum() > 0  # the change test fired (and agreed)
    if compiled.settings.label_filter > 1.0:  # the filter ran on both paths (and agreed)
        assert np.abs(compiled._dv_filtered).sum() > 0 and bits(compiled._dv_filtered) == bits(python._dv_filtered)
    else:
        assert not compiled._dv_filtered.any() and not python._dv_filtered.any()
    assert state_bytes(compiled) == state_bytes(python)
    assert compiled.summary() == python.summary()


def learn_all(comps: tuple[Compensator, ...], rows: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> None:
    for state, dv, vm in rows:
        for comp in comps:
            comp.learn(state, dv, vm)


def test_a_copy_and_a_restored_compensator_keep_their_compiled_steps() -> None:
    compiled, python = pair()
    data = stream(700, seed=3)
    learn_all((compiled, python), data[:500])
    copied = compiled.copy()
    restored = Compensator.from_state(compiled.get_state())
    assert copied._steps is not None and restored._steps is not None
    for state, dv, vm in data[500:]:
        expect = python.learn(state, dv, vm)
        for comp in (compiled, copied, restored):
            got = comp.learn(state, dv, vm)
            assert bits(got.label) == bits(expect.label)
            assert comp.predict_lists(state) == python.predict_lists(state)
    assert state_bytes(copied) == state_bytes(restored) == state_bytes(python)


@pytest.mark.parametrize("label_filter", [1.0, 1.5])
def test_a_model_gone_non_finite_is_restored_on_either_path(label_filter: float) -> None:
    compiled, python = pair(label_filter=label_filter)
    data = stream(620, seed=5)
    learn_all((compiled, python), data[:550])
    beta0 = field_slices(6)["beta0"][0]
    for comp in (compiled, python):  # poison every receptive field's offset on the first axis
        comp.learner._data[0, :, beta0] = np.inf
    for state, dv, vm in data[550:]:
        ra, rb = compiled.learn(state, dv, vm), python.learn(state, dv, vm)
        assert (ra.restored, bits(ra.label)) == (rb.restored, bits(rb.label))
    assert compiled.summary()["restored_nonfinite"] == python.summary()["restored_nonfinite"] >= 1
    assert state_bytes(compiled) == state_bytes(python)


@pytest.mark.parametrize("label_filter", [1.0, 1.5])
def test_bad_input_takes_the_python_path_and_is_refused_alike(label_filter: float) -> None:
    compiled, _ = pair(label_filter=label_filter)
    learn_all((compiled,), stream(50, seed=3))  # the filter holds something to lose
    before = state_bytes(compiled)
    for state, dv, vm in ((np.full(6, np.nan), np.zeros(3), np.zeros(3)), (np.zeros(5), np.zeros(3), np.zeros(3)),
                          (np.zeros(6), np.zeros(3), np.array([np.inf, 0.0, 0.0]))):
        with pytest.raises(ValueError):
            compiled.learn(state, dv, vm)
    assert state_bytes(compiled) == before
