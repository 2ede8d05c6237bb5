"""The compensator on a toy plant with a constant per-axis gain and offset error.

Plant: v_real = G ⊙ v_cmd + b. With the label Δv⁺ = Δv_applied − k·ε, ε = v_meas − v_des, the
per-sample error contracts by (1 − k·G), so for k ∈ (0, 1] and G near 1 the error
must shrink pass after pass and never grow.
"""
from __future__ import annotations

import math
from collections import deque
from typing import Any

import msgpack
import numpy as np
import pytest

from ffcomp.service.compensator import Compensator, CompensatorSettings
from ffcomp.service.errors import ConfigError, InputError, StateError
from ffcomp.service.learners import make
from ffcomp.service.pairing import Command, CommandHistory

G = np.array([0.8, 1.15, 0.9])
B = np.array([0.03, -0.02, 0.05])
DT = 0.01
N_PASS_STEPS = 600

LEARNERS: dict[str, dict[str, Any]] = {
    "rls": {"lam": 0.999},
    "lwpr": {"init_D": 5.0, "w_gen": 0.2, "init_alpha": 50.0},
}

BASE_SETTINGS: dict[str, Any] = {
    "n_axes": 3,
    "use_acc": True,
    "input_bounds": [0.5, 0.5, 1.0, 0.5, 0.5, 2.0],
    "output_bounds": 0.5,
    "error_clip": 1.0,
    "min_samples": 50,
    "guard": False,  # these tests check the paper's controller itself; tests/test_guard.py the guard
}


def trajectory() -> tuple[np.ndarray, np.ndarray]:
    """One pass: smooth v_des (never exactly zero on any axis together) and its a_des."""
    t = np.arange(N_PASS_STEPS) * DT
    w1, w2 = 2 * math.pi / 6.0, 2 * math.pi / 3.0
    v = np.stack([0.4 * np.sin(w1 * t) + 0.1, 0.3 * np.cos(w1 * t), 0.6 * np.sin(w2 * t) + 0.05], axis=1)
    a = np.stack([0.4 * w1 * np.cos(w1 * t), -0.3 * w1 * np.sin(w1 * t), 0.6 * w2 * np.cos(w2 * t)], axis=1)
    return v, a


def plant(v_cmd: np.ndarray) -> np.ndarray:
    return G * v_cmd + B


def compensator(learner: str, **settings: Any) -> Compensator:
    s = CompensatorSettings.from_dict({**BASE_SETTINGS, **settings})
    return Compensator(make(learner, s.n_in, s.n_axes, **LEARNERS[learner]), s)


def run_passes(comp: Compensator, n_passes: int, delay_steps: int = 0) -> list[float]:
    """RMS tracking error ‖v_meas − v_des‖ per pass. With a delay, measurements arrive
    ``delay_steps`` later and are paired with their command through CommandHistory."""
    v_traj, a_traj = trajectory()
    history = CommandHistory(capacity=256)
    in_flight: deque[tuple[float, np.ndarray]] = deque()  # (arrival stamp, measurement)
    tau = delay_steps * DT
    rms = []
    seq = 0
    for _ in range(n_passes):
        sq = []
        for v_des, a_des in zip(v_traj, a_traj):
            t = seq * DT
            pred = comp.predict(v_des, a_des)
            v_meas = plant(pred.v_cmd)
            sq.append(float(np.sum((v_meas - v_des) ** 2)))
            if delay_steps == 0:
                comp.learn(pred.state, pred.delta_v, v_meas)
            else:
                history.add(Command(t=t, seq=seq, state=pred.state, delta_v=pred.delta_v))
                in_flight.append((t + tau, v_meas))
                while in_flight and in_flight[0][0] <= t + 1e-9:
                    t_meas, meas = in_flight.popleft()
                    cmd = history.match(t_meas, tau, tolerance=DT / 2)
                    assert cmd is not None
                    comp.learn(cmd.state, cmd.delta_v, meas)
            seq += 1
        rms.append(math.sqrt(np.mean(sq)))
    return rms


def learner_bytes(comp: Compensator) -> bytes:
    return msgpack.packb(comp.learner.get_state())


# ------------------------------------------------------------------------------ convergence
@pytest.mark.parametrize("learner", sorted(LEARNERS))
@pytest.mark.parametrize("k", [0.3, 0.6, 1.0])
@pytest.mark.parametrize("delay_steps", [0, 7])
def test_error_shrinks_pass_after_pass(learner: str, k: float, delay_steps: int) -> None:
    comp = compensator(learner, k=k)
    rms = run_passes(comp, 6, delay_steps)
    floor = 1e-6 * rms[0]
    for prev, cur in zip(rms, rms[1:]):
        assert cur < prev or cur < floor, f"error did not shrink: {rms}"
    assert max(rms) <= rms[0] * (1 + 1e-9), f"diverged: {rms}"
    # After 6 passes: a larger k converges faster (the per-sample contraction is 1 − k·G).
    assert rms[-1] < {0.3: 0.35, 0.6: 0.15, 1.0: 0.1}[k] * rms[0], f"too little improvement: {rms}"


def test_uncompensated_error_is_the_plant_error() -> None:
    """Sanity of the harness: with compensation never enabled the error is (G − 1)v + b."""
    comp = compensator("rls", min_samples=10**9)
    v, _ = trajectory()
    expected = math.sqrt(np.mean(np.sum(((G - 1) * v + B) ** 2, axis=1)))
    rms = run_passes(comp, 2)
    assert rms == pytest.approx([expected, expected], rel=1e-12)


# ------------------------------------------------------------------------------ exact v_des
@pytest.mark.parametrize("learner", sorted(LEARNERS))
def test_output_is_exactly_v_des_before_learning_and_below_min_samples(learner: str) -> None:
    comp = compensator(learner, min_samples=120)
    v_traj, a_traj = trajectory()
    for i, (v_des, a_des) in enumerate(zip(v_traj, a_traj)):
        pred = comp.predict(v_des, a_des)
        if i < 120:
            assert not pred.compensating
            assert np.array_equal(pred.v_cmd, v_des)  # bitwise
            assert np.array_equal(pred.delta_v, np.zeros(3))
        else:
            assert pred.compensating
        comp.learn(pred.state, pred.delta_v, plant(pred.v_cmd))
    assert comp.learner_samples == len(v_traj)
    assert not np.array_equal(comp.predict(v_traj[0], a_traj[0]).v_cmd, v_traj[0])


@pytest.mark.parametrize("learner", sorted(LEARNERS))
def test_untrained_learner_with_min_samples_zero_gives_v_des(learner: str) -> None:
    comp = compensator(learner, min_samples=0)
    v_traj, a_traj = trajectory()
    for v_des, a_des in zip(v_traj[:50], a_traj[:50]):
        assert np.array_equal(comp.predict(v_des, a_des).v_cmd, v_des)


@pytest.mark.parametrize("learner", sorted(LEARNERS))
def test_zero_v_des_gives_zero_delta(learner: str) -> None:
    comp = compensator(learner, min_samples=0)
    run_passes(comp, 2)
    pred = comp.predict(np.zeros(3), np.array([0.3, -0.2, 0.1]))
    assert np.array_equal(pred.delta_v, np.zeros(3)) and np.array_equal(pred.v_cmd, np.zeros(3))
    assert not pred.compensating
    # The behaviour is configurable: off, the learned offset −b/G is applied at standstill too.
    free = Compensator(comp.learner.copy(), CompensatorSettings.from_dict(
        {**BASE_SETTINGS, "min_samples": 0, "zero_if_v_des_zero": False}))
    dv = free.predict(np.zeros(3), np.zeros(3)).delta_v
    assert np.abs(dv).max() > 0.01


def test_non_finite_learner_output_never_reaches_the_robot() -> None:
    """OTL-style exponential RLS with λ = 0.5 on non-exciting input overflows to NaN within ~1000
    samples: the compensator never commands anything but finite values, counts what it refused,
    and learn() puts the model back to its last good state (tests/test_guard.py)."""
    s = CompensatorSettings.from_dict({**BASE_SETTINGS, "min_samples": 0})
    comp = Compensator(make("rls", s.n_in, 3, lam=0.5, forgetting="exponential", trace_max_factor=math.inf), s)
    v_des, a_des = np.array([0.2, 0.1, 0.5]), np.zeros(3)
    restored = 0
    with np.errstate(all="ignore"):
        for i in range(3000):
            pred = comp.predict(v_des * (1 + 0.01 * math.sin(i)), a_des)
            assert np.all(np.isfinite(pred.v_cmd))
            restored += comp.learn(pred.state, pred.delta_v, plant(pred.v_cmd)).restored
        # a model that is bad right now: what predict does with it
        bad = comp.learner.copy()
        bad._W[:] = np.nan  # noqa: SLF001 - the learner's weights, poisoned on purpose
        comp.learner = bad
        counted = comp.summary()["nonfinite_predictions"]
        pred = comp.predict(v_des, a_des)
        assert comp.predict_lists(pred.state) == ([0.0, 0.0, 0.0], v_des.tolist(), False)
    assert np.array_equal(pred.v_cmd, v_des) and not pred.compensating
    assert comp.summary()["nonfinite_predictions"] == counted + 2
    assert restored > 0 and comp.summary()["restored_nonfinite"] == restored


@pytest.mark.parametrize("learner", sorted(LEARNERS))
def test_predict_lists_is_predict_state_bit_for_bit(learner: str) -> None:
    """The server's list-returning hot path must give exactly predict_state's numbers: before
    min_samples, at v_des = 0, clipped at the bounds and in between."""
    comp = compensator(learner, min_samples=300, output_bounds=[0.004, 0.5, 0.02])
    v_traj, a_traj = trajectory()
    states = [comp.state_of(v, a) for v, a in zip(v_traj[::7], a_traj[::7])]
    states.append(comp.state_of(np.zeros(3), a_traj[0]))

    def check() -> set[bool]:
        seen = set()
        for st in states:
            ref = comp.predict_state(st)
            dv, v_cmd, on = comp.predict_lists(st)
            assert (dv, v_cmd, on) == (ref.delta_v.tolist(), ref.v_cmd.tolist(), ref.compensating)
            assert all(type(v) is float for v in dv + v_cmd)
            seen.add(on)
        return seen

    assert check() == {False}  # below min_samples
    run_passes(comp, 1)
    assert check() == {True, False}  # v_des = 0 stays off
    clipped = [abs(comp.predict_state(st).delta_v[0]) == 0.004 for st in states]
    assert any(clipped) and not all(clipped)


# ------------------------------------------------------------------------------ clips
def test_output_is_clipped_to_bounds() -> None:
    bounds = np.array([0.004, 0.01, 0.02])
    comp = compensator("rls", output_bounds=bounds.tolist(), min_samples=0)
    v_traj, a_traj = trajectory()
    hit = np.zeros(3, dtype=bool)
    for _ in range(3):
        for v_des, a_des in zip(v_traj, a_traj):
            pred = comp.predict(v_des, a_des)
            assert np.all(np.abs(pred.delta_v) <= bounds)
            assert np.array_equal(pred.v_cmd, v_des + pred.delta_v)
            hit |= np.abs(pred.delta_v) == bounds
            res = comp.learn(pred.state, pred.delta_v, plant(pred.v_cmd))
            assert np.all(np.abs(res.label) <= bounds)
    assert hit.all(), "the bounds were never reached: the test would not see a missing clip"


def test_label_and_error_clip() -> None:
    comp = compensator("rls", error_clip=[0.01, 0.02, 0.05], k=[1.0, 0.5, 1.0], output_bounds=[0.5, 0.5, 0.03])
    state = comp.state_of([0.2, 0.1, 0.3], [0.0, 0.0, 0.0])
    res = comp.learn(state, [0.1, -0.1, 0.02], [0.7, -0.4, 0.3 + 0.001])
    np.testing.assert_array_equal(res.error, np.array([0.7, -0.4, 0.3 + 0.001]) - np.array([0.2, 0.1, 0.3]))
    # axis 0: ε = 0.5 clipped to 0.01; axis 1: ε = −0.5 clipped to −0.02, k = 0.5;
    # axis 2: ε = 0.001 unclipped, label 0.02 − 0.001 within the 0.03 output bound
    np.testing.assert_allclose(res.label, [0.1 - 0.01, -0.1 + 0.5 * 0.02, 0.02 - 0.001], rtol=0, atol=1e-15)
    res = comp.learn(state, [0.0, 0.0, 0.0], [0.2, 0.1, 0.3 - 0.04])
    assert res.label[2] == pytest.approx(0.03)  # 0 − (−0.04) = 0.04 → output bound 0.03
    assert res.learned


# ------------------------------------------------------------------------------ freeze
@pytest.mark.parametrize("learner", sorted(LEARNERS))
def test_freeze_predicts_but_does_not_learn(learner: str) -> None:
    comp = compensator(learner, min_samples=0)
    run_passes(comp, 1)
    v_traj, a_traj = trajectory()
    before_pred = [comp.predict(v, a).v_cmd for v, a in zip(v_traj[::20], a_traj[::20])]
    comp.freeze()
    frozen_state = learner_bytes(comp)
    samples = comp.learner_samples
    for v_des, a_des in zip(v_traj, a_traj):
        pred = comp.predict(v_des, a_des)
        res = comp.learn(pred.state, pred.delta_v, plant(pred.v_cmd) + 0.3)
        assert not res.learned
    assert learner_bytes(comp) == frozen_state
    assert comp.learner_samples == samples
    assert comp.summary()["frozen"] and comp.summary()["frozen_skipped"] == len(v_traj)
    after_pred = [comp.predict(v, a).v_cmd for v, a in zip(v_traj[::20], a_traj[::20])]
    assert all(np.array_equal(p, q) for p, q in zip(before_pred, after_pred))
    comp.unfreeze()
    pred = comp.predict(v_traj[0], a_traj[0])
    assert comp.learn(pred.state, pred.delta_v, plant(pred.v_cmd)).learned
    assert learner_bytes(comp) != frozen_state


# ------------------------------------------------------------------------------ extra inputs
def test_extra_inputs_are_learned() -> None:
    """The plant's offset depends on an extra input (say IMU pitch): with it as a learner input the
    compensator cancels it; the same plant without the extra input keeps a residual error."""
    v_traj, a_traj = trajectory()
    pitch = 0.2 * np.sin(2 * math.pi * np.arange(N_PASS_STEPS) * DT / 2.0)

    def run(use_extra: bool) -> list[float]:
        settings = {**BASE_SETTINGS, "n_extra": 1 if use_extra else 0,
                    "input_bounds": BASE_SETTINGS["input_bounds"] + ([0.2] if use_extra else []), "min_samples": 0}
        s = CompensatorSettings.from_dict(settings)
        comp = Compensator(make("rls", s.n_in, 3, lam=0.999), s)
        rms = []
        for _ in range(5):
            sq = []
            for v_des, a_des, p in zip(v_traj, a_traj, pitch):
                pred = comp.predict(v_des, a_des, [p] if use_extra else None)
                v_meas = plant(pred.v_cmd) + np.array([0.0, 0.0, 0.4 * p])
                sq.append(float(np.sum((v_meas - v_des) ** 2)))
                comp.learn(pred.state, pred.delta_v, v_meas)
            rms.append(math.sqrt(np.mean(sq)))
        return rms

    with_extra, without = run(True), run(False)
    assert with_extra[-1] < 0.02 * with_extra[0]
    assert without[-1] > 10 * with_extra[-1], (with_extra, without)


def test_extra_input_checks() -> None:
    s = CompensatorSettings.from_dict({**BASE_SETTINGS, "n_extra": 2, "input_bounds": 1.0})
    comp = Compensator(make("rls", s.n_in, 3), s)
    assert comp.state_of([0.1, 0.2, 0.3], [0, 0, 0], [0.5, 0.6]).shape == (8,)
    with pytest.raises(InputError, match="extra"):
        comp.predict([0.1, 0.2, 0.3], [0, 0, 0])
    with pytest.raises(InputError, match="extra"):
        comp.predict([0.1, 0.2, 0.3], [0, 0, 0], [0.5])
    plain = compensator("rls")
    with pytest.raises(InputError, match="extra"):
        plain.predict([0.1, 0.2, 0.3], [0, 0, 0], [0.5])


# ------------------------------------------------------------------------------ bad input, settings
def test_bad_samples_raise_and_change_nothing() -> None:
    comp = compensator("rls", min_samples=0)
    run_passes(comp, 1)
    before = msgpack.packb(comp.get_state())
    state = comp.state_of([0.1, 0.2, 0.3], [0.0, 0.0, 0.0])
    bad_calls = [
        lambda: comp.predict([0.1, float("nan"), 0.3]),
        lambda: comp.predict([0.1, 0.2]),
        lambda: comp.predict([0.1, 0.2, 0.3], [0.0, float("inf"), 0.0]),
        lambda: comp.predict("fast"),
        lambda: comp.learn(state, [0.0, 0.0, float("nan")], [0.1, 0.2, 0.3]),
        lambda: comp.learn(state, [0.0, 0.0, 0.0], [0.1, 0.2]),
        lambda: comp.learn(state[:5], [0.0, 0.0, 0.0], [0.1, 0.2, 0.3]),
        lambda: comp.learn(state, [0.0, 0.0, 0.0], None),
    ]
    for call in bad_calls:
        with pytest.raises(InputError):
            call()
    assert msgpack.packb(comp.get_state()) == before


def test_sample_the_learner_refuses_changes_nothing() -> None:
    """A finite but absurd state (RLS refuses magnitudes beyond 1e100): the error is raised and
    neither the learner nor the compensator's own statistics move."""
    comp = compensator("rls", min_samples=0)
    run_passes(comp, 1)
    before, summary = msgpack.packb(comp.get_state()), comp.summary()
    state = comp.state_of([1e101, 0.2, 0.3], [0.0, 0.0, 0.0])
    with pytest.raises(InputError, match="rls"):
        comp.learn(state, [0.0, 0.0, 0.0], [0.1, 0.2, 0.3])
    assert msgpack.packb(comp.get_state()) == before
    assert comp.summary() == summary


def test_unknown_settings_are_named() -> None:
    with pytest.raises(ConfigError, match="gain_boost") as info:
        CompensatorSettings.from_dict({**BASE_SETTINGS, "gain_boost": 2, "kk": 1})
    assert "kk" in str(info.value)


@pytest.mark.parametrize(
    "key,value",
    [("k", 0.0), ("k", -0.5), ("k", 2.0), ("k", [1.0, 1.0]), ("output_bounds", -1.0), ("error_clip", 0.0),
     ("input_bounds", [1.0, 1.0]), ("min_samples", -1), ("n_axes", 0), ("use_acc", "yes"),
     ("k", float("nan"))],
)
def test_bad_settings_values_are_named(key: str, value: Any) -> None:
    with pytest.raises(ConfigError, match=key):
        CompensatorSettings.from_dict({**BASE_SETTINGS, key: value})


def test_learner_shape_must_match_settings() -> None:
    s = CompensatorSettings.from_dict(BASE_SETTINGS)
    with pytest.raises(ConfigError, match="n_in"):
        Compensator(make("rls", 3, 3), s)


# ------------------------------------------------------------------------------ state
def test_state_round_trip_and_reset() -> None:
    comp = compensator("rls", min_samples=0)
    run_passes(comp, 1)
    clone = Compensator.from_state(msgpack.unpackb(msgpack.packb(comp.get_state())))
    v_traj, a_traj = trajectory()
    for v, a in zip(v_traj[::25], a_traj[::25]):
        assert np.array_equal(clone.predict(v, a).v_cmd, comp.predict(v, a).v_cmd)
    assert clone.summary() == comp.summary()
    with pytest.raises(StateError):
        Compensator.from_state({**comp.get_state(), "format_version": 3})
    for err_ms in ([0.0, 0.0], [0.0, float("nan"), 0.0], "high"):
        with pytest.raises(StateError, match="err_ms"):
            Compensator.from_state({**comp.get_state(), "err_ms": err_ms})
    comp.reset()
    assert comp.learner_samples == 0
    assert np.array_equal(comp.predict(v_traj[3], a_traj[3]).v_cmd, v_traj[3])


# ------------------------------------------------------------------------------ pairing
def _cmd(t: float, seq: int) -> Command:
    return Command(t=t, seq=seq, state=np.full(6, t), delta_v=np.zeros(3))


def test_history_matches_the_nearest_command_within_tolerance() -> None:
    h = CommandHistory(capacity=4)
    for seq, t in enumerate([1.00, 1.01, 1.02, 1.03, 1.04]):
        h.add(_cmd(t, seq))
    assert len(h) == 4 and h.by_seq(0) is None  # the oldest was evicted
    assert h.match(1.1225, tau=0.1, tolerance=0.005).seq == 2  # nearest to 1.0225 is 1.02
    assert h.match(1.1275, tau=0.1, tolerance=0.005).seq == 3
    assert h.match(1.2, tau=0.1, tolerance=0.005) is None  # 1.1 is 0.06 past the newest
    assert h.match(1.09, tau=0.1, tolerance=0.005) is None  # 0.99 lies before the oldest kept
    assert h.match(1.14, tau=0.1, tolerance=0.005).seq == 4
    assert h.by_seq(3).t == 1.03


def test_history_holds_nothing_the_cyclic_gc_tracks() -> None:
    """The server keeps thousands of commands per robot: none of them may lengthen a full GC. A
    collection walks whatever a tracked container refers to (every element of a deque, even of
    floats), so no column may refer to its commands as objects."""
    import gc

    h = CommandHistory(capacity=100)
    for seq in range(350):  # past two compactions of the dead prefix
        h.add_values(1.0 + 0.01 * seq, seq, np.full(6, 0.1 * seq), (0.1, -0.2, 0.3 * seq))
    columns = [v for v in vars(h).values() if not isinstance(v, (int, float))]
    assert len(columns) == 5 and all(len(gc.get_referents(c)) <= 1 for c in columns)  # at most its type
    cmd = h.by_seq(320)
    assert len(h) == 100 and h.by_seq(249) is None and h.by_seq(250) is not None
    assert cmd is not None and cmd.t == 1.0 + 0.01 * 320 and cmd.delta_v == (0.1, -0.2, 0.3 * 320)
    assert np.array_equal(cmd.state, np.full(6, 0.1 * 320)) and h.match(cmd.t, 0.0, 1e-9).seq == 320
    h.set_delta_v(h.find_seq(320), (1.0, 2.0, 3.0))
    assert h.by_seq(320).delta_v == (1.0, 2.0, 3.0) and h.by_seq(319).delta_v == (0.1, -0.2, 0.3 * 319)
    ts, u = h.recent(1.0 + 0.01 * 348 - 1e-9, 3)
    assert np.array_equal(ts, [1.0 + 0.01 * 348, 1.0 + 0.01 * 349])
    assert np.array_equal(u, [[0.1 * 348 + 0.1, 0.1 * 348 - 0.2, 0.1 * 348 + 0.3 * 348],
                              [0.1 * 349 + 0.1, 0.1 * 349 - 0.2, 0.1 * 349 + 0.3 * 349]])


def test_a_command_that_does_not_fit_changes_nothing() -> None:
    h = CommandHistory(capacity=4)
    h.add_values(1.0, 1, np.zeros(3), (0.0, 0.0))
    def held() -> list[tuple]:
        return [(c.t, c.seq, c.state.tolist(), c.delta_v) for c in (h.command(i) for i in range(len(h)))]

    before = held()
    for t, seq, state, dv in [(2.0, 2**63, np.zeros(3), (0.0, 0.0)), (0.5, 2**63, np.zeros(3), (0.0, 0.0)),
                              (2.0, 2, np.zeros(1), (0.0, 0.0)), (2.0, 2, ["x", 1, 2], (0.0, 0.0)),
                              (0.5, 2, ["x", 1, 2], (0.0, 0.0)), (2.0, 2, np.zeros(3), ("a", 0.0))]:
        with pytest.raises((ValueError, OverflowError, TypeError)):
            h.add_values(t, seq, state, dv)
        assert held() == before and h.out_of_order == 0
    h.add_values(3.0, 3, np.ones(3), (1.0, 1.0))
    h.add_values(2.0, 2, np.full(3, 2.0), (2.0, 2.0))  # late: in between
    assert [(c.t, c.seq, c.state[0], c.delta_v) for c in (h.command(i) for i in range(3))] == [
        (1.0, 1, 0.0, (0.0, 0.0)), (2.0, 2, 2.0, (2.0, 2.0)), (3.0, 3, 1.0, (1.0, 1.0))]


def test_history_keeps_time_order_for_late_commands() -> None:
    h = CommandHistory(capacity=10)
    for seq, t in [(0, 1.0), (1, 1.02), (2, 1.01), (3, 1.03)]:
        h.add(_cmd(t, seq))
    assert h.out_of_order == 1 and h.summary() == {"held": 4, "capacity": 10, "out_of_order": 1}
    assert [h.match(t, 0.0, 1e-6).seq for t in (1.0, 1.01, 1.02, 1.03)] == [0, 2, 1, 3]
    h.clear()
    assert len(h) == 0 and h.match(1.0, 0.0, 1.0) is None
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ConfigError, match="capacity"):
            CommandHistory(capacity=bad)  # type: ignore[arg-type]
