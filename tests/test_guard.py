"""The do-no-harm guard: compensation is ramped in by evidence, withdrawn where it hurts, and its
state round-trips."""
from __future__ import annotations

import msgpack
import numpy as np
import pytest

from ffcomp.service.compensator import Compensator, CompensatorSettings
from ffcomp.service.errors import ConfigError, StateError
from ffcomp.service.guard import HarmGuard
from ffcomp.service.learners import make


def _feed(guard: HarmGuard, e0: np.ndarray, p: np.ndarray) -> None:
    for a, b in zip(e0, p):
        guard.observe(a, b, np.ones(len(a), dtype=bool))


def test_gain_opens_for_a_helpful_model_and_stays_shut_for_a_harmful_or_useless_one() -> None:
    rng = np.random.default_rng(0)
    e0 = rng.normal(0.0, 0.3, (2000, 3))
    helpful = -e0 + rng.normal(0.0, 0.05, e0.shape)       # predicts the error away
    harmful = np.column_stack([-e0[:, 0], e0[:, 1], rng.normal(0, 0.3, 2000)])  # right, wrong sign, noise
    g = HarmGuard(3)
    assert g.gain.tolist() == [0.0, 0.0, 0.0]  # no evidence, no compensation
    # helpful but as noisy as the error itself: the best scale is 1/2 (least squares), reached
    # only as the evidence grows
    noisy = -e0 + rng.normal(0.0, 0.3, e0.shape)
    gains = []
    for lo, hi in ((0, 20), (20, 100), (100, 2000)):
        _feed(g, e0[lo:hi], noisy[lo:hi])
        gains.append(float(g.gain.mean()))
    assert gains[0] == 0.0 and gains[1] < gains[2] and abs(gains[2] - 0.5) < 0.1, gains
    g = HarmGuard(3)
    _feed(g, e0, helpful)
    assert (g.gain > 0.95).all()
    h = HarmGuard(3)
    _feed(h, e0, harmful)
    assert h.gain[0] > 0.9 and h.gain[1] == 0.0 and h.gain[2] < 0.1


def test_gain_falls_when_the_model_stops_helping_and_returns_when_it_helps_again() -> None:
    rng = np.random.default_rng(1)
    e0 = rng.normal(0.0, 0.3, (1500, 1))
    g = HarmGuard(1, window=200)
    _feed(g, e0[:500], -e0[:500])
    assert g.gain[0] > 0.95
    _feed(g, e0[500:1000], e0[500:1000])  # the robot changed: the model now doubles the error
    assert g.gain[0] == 0.0
    _feed(g, e0[1000:], -e0[1000:])
    assert g.gain[0] > 0.8


def _comp(**over) -> Compensator:
    s = CompensatorSettings(n_axes=2, use_acc=False, input_bounds=1.0, output_bounds=1.0, min_samples=0,
                            guard_window=200, **over)
    return Compensator(make("rls", 2, 2), s)


def test_compensation_never_doubles_the_error_of_a_robot_that_changed_sign() -> None:
    """Trained on a robot that lags (gain 0.7), then the robot overshoots (gain 1.3) with learning
    frozen... is what `freeze` would allow; with learning on, the guard withdraws the stale Δv
    while the model re-learns, so the error never exceeds the uncompensated robot's by much."""
    comp = _comp(residual_lam=0.0)
    rng = np.random.default_rng(2)
    def run(gain: float, n: int) -> tuple[float, float]:
        e_comp, e_none = [], []
        for _ in range(n):
            v = rng.uniform(0.2, 1.0, 2)
            pred = comp.predict(v)
            meas = gain * pred.v_cmd + rng.normal(0, 0.01, 2)
            comp.learn(pred.state, pred.delta_v, meas)
            e_comp.append(np.abs(meas - v).mean())
            e_none.append(np.abs(gain * v - v).mean())
        return float(np.mean(e_comp)), float(np.mean(e_none))
    run(0.7, 1500)
    assert (comp.guard.gain > 0.9).all()
    e_comp, e_none = run(1.3, 300)
    assert e_comp <= 1.05 * e_none, (e_comp, e_none)


def test_guard_and_residual_state_round_trip_and_version_1_states_load() -> None:
    comp = _comp(residual_lam=0.99)
    rng = np.random.default_rng(3)
    for _ in range(300):
        v = rng.uniform(0.2, 1.0, 2)
        pred = comp.predict(v)
        comp.learn(pred.state, pred.delta_v, 0.8 * pred.v_cmd + np.array([0.05, 5.0]))
    clone = Compensator.from_state(msgpack.unpackb(msgpack.packb(comp.get_state())))
    assert clone.summary() == comp.summary() and clone.get_state() == comp.get_state()
    v = np.array([0.5, 0.4])
    assert np.array_equal(clone.predict(v).v_cmd, comp.predict(v).v_cmd)
    assert comp.clip_counts()["error_clipped"][1] == 300 and comp.clip_counts()["label_clipped"][1] > 0
    # a version-1 state (before the guard and the residual) restores as it ran: without them
    old = {k: v for k, v in comp.get_state().items() if k not in ("residual", "guard", "clips")}
    old["format_version"] = 1
    old["settings"] = {k: v for k, v in old["settings"].items() if k not in ("guard", "guard_window", "guard_z",
                                                                          "residual_lam")}
    old["frozen"] = True
    restored = Compensator.from_state(old)
    assert restored.guard is None and restored.residual is None and restored.frozen
    assert np.array_equal(restored.predict(v).delta_v,
                          np.clip(restored.learner.predict(v / 1.0) * 1.0, -1.0, 1.0))  # the learner, whole
    # a residual that does not fit the settings is refused
    bad = comp.get_state()
    bad["residual"] = make("rls", 2, 1, lam=0.99).get_state()
    with pytest.raises(StateError, match="residual"):
        Compensator.from_state(bad)


def test_a_wild_measurement_cannot_poison_the_guard() -> None:
    comp = _comp(residual_lam=0.99)
    rng = np.random.default_rng(4)
    for _ in range(300):
        v = rng.uniform(0.2, 1.0, 2)
        pred = comp.predict(v)
        comp.learn(pred.state, pred.delta_v, 0.8 * pred.v_cmd)
    pred = comp.predict(np.array([0.5, 0.5]))
    comp.learn(pred.state, pred.delta_v, np.array([1e200, -1e300]))  # finite, absurd
    assert np.isfinite(comp.guard.gain).all()
    assert np.isfinite(comp.predict(np.array([0.5, 0.5])).delta_v).all()
    state = msgpack.unpackb(msgpack.packb(comp.get_state()))
    assert Compensator.from_state(state).get_state() == comp.get_state()  # still restorable


def test_a_window_too_short_for_any_evidence_is_refused() -> None:
    with pytest.raises(ConfigError, match="guard_window"):
        CompensatorSettings(n_axes=2, use_acc=False, guard_window=20)


def test_frozen_keeps_the_guard_as_it_is() -> None:
    comp = _comp()
    for k in range(200):
        v = np.array([0.3 + 0.001 * k, 0.5])
        pred = comp.predict(v)
        comp.learn(pred.state, pred.delta_v, 0.8 * pred.v_cmd)
    comp.freeze()
    before = comp.guard.get_state()
    pred = comp.predict(np.array([0.4, 0.4]))
    comp.learn(pred.state, pred.delta_v, 2.0 * pred.v_cmd)
    assert comp.guard.get_state() == before


def test_a_model_gone_non_finite_is_restored_to_its_last_good_state() -> None:
    """OTL-style exponential RLS with λ = 0.5 on barely exciting inputs overflows to NaN
    (tests/test_compensator.py); learn() notices before the next update and puts it back."""
    import math

    s = CompensatorSettings(n_axes=3, use_acc=True, input_bounds=[0.5, 0.5, 1.0, 0.5, 0.5, 2.0], output_bounds=0.5,
                            min_samples=0)
    comp = Compensator(make("rls", 6, 3, lam=0.5, forgetting="exponential", trace_max_factor=math.inf), s)
    v_des, a_des = np.array([0.2, 0.1, 0.5]), np.zeros(3)
    restored = []
    with np.errstate(all="ignore"):
        for k in range(3000):
            pred = comp.predict(v_des * (1 + 0.01 * math.sin(k)), a_des)
            res = comp.learn(pred.state, pred.delta_v, 0.8 * pred.v_cmd + 0.05)
            if res.restored:
                restored.append(k)
    assert restored, "the learner never went non-finite: the test would test nothing"
    assert comp.summary()["restored_nonfinite"] == len(restored)
    with np.errstate(all="ignore"):
        clone = Compensator.from_state(msgpack.unpackb(msgpack.packb(comp.get_state())))
    assert clone.get_state() == comp.get_state()  # the last good copy is part of the state


def _smooth_signal(rng: np.random.Generator, n: int, scale: float, corr: float = 0.98) -> np.ndarray:
    """A slowly varying error, as along a path (AR(1), unit variance scaled)."""
    x = np.zeros(n)
    for i in range(1, n):
        x[i] = corr * x[i - 1] + np.sqrt(1 - corr * corr) * rng.normal()
    return scale * x


def test_after_a_repair_the_guard_drops_the_evidence_of_the_failed_robot() -> None:
    # the failed robot: a large error that the model predicts away; then the wheel is repaired: the
    # error is gone but the model still predicts the old compensation, which now only harms
    rng = np.random.default_rng(2)
    d = _smooth_signal(rng, 3000, 0.5)
    failed_e0, p = d[:2000], -d
    repaired_e0 = rng.normal(0.0, 0.02, 1000)
    gains = {}
    for change_z in (0.0, 3.0):
        g = HarmGuard(1, window=500, response=1.0, change_z=change_z, recent_z=0.0)  # the change test alone
        _feed(g, failed_e0[:, None], p[:2000, None])
        assert g.gain[0] > 0.95
        _feed(g, repaired_e0[:300, None], p[2000:2300, None])  # 3 s at 100 Hz
        gains[change_z] = (float(g.gain[0]), int(g.changes[0]))
    assert gains[3.0] == (0.0, gains[3.0][1]) and gains[3.0][1] >= 1, gains
    assert gains[0.0][0] > 0.3 and gains[0.0][1] == 0, gains  # without the change test it trusts the old evidence


def test_the_recent_window_bounds_the_gain_when_the_model_starts_to_harm() -> None:
    # as above, but with a noisy repaired robot, where the change test alone cannot tell the
    # windows apart: the recent window's own bound still cuts the gain, long before the whole
    # window would; and while the model helps, the recent bound leaves the gain as it was
    rng = np.random.default_rng(4)
    d = _smooth_signal(rng, 3000, 0.5)
    failed_e0 = d[:2000] + rng.normal(0.0, 0.05, 2000)
    p = -d
    repaired_e0 = _smooth_signal(rng, 1000, 0.3)  # errors the model knows nothing of
    gains = {}
    for recent_z in (0.0, 1.0):
        g = HarmGuard(1, window=500, response=1.0, change_z=0.0, recent_z=recent_z)
        _feed(g, failed_e0[:, None], p[:2000, None])
        helped = float(g.gain[0])
        _feed(g, repaired_e0[:200, None], p[2000:2200, None])  # 2 s at 100 Hz
        gains[recent_z] = (helped, float(g.gain[0]))
    assert gains[1.0][0] > 0.9 and abs(gains[1.0][0] - gains[0.0][0]) < 0.05, gains
    assert gains[1.0][1] == 0.0 and gains[0.0][1] > 0.3, gains


def test_a_frozen_guard_keeps_the_whole_window_gain_and_a_restored_one_too() -> None:
    # a dip of the recent window at the moment of freezing must not stay in the frozen gains
    rng = np.random.default_rng(4)
    d = _smooth_signal(rng, 2200, 0.5)
    g = HarmGuard(1, window=500, change_z=0.0, recent_z=1.0)
    _feed(g, d[:2000, None] + rng.normal(0.0, 0.05, (2000, 1)), -d[:2000, None])
    _feed(g, _smooth_signal(rng, 80, 0.3)[:, None], -d[2000:2080, None])  # recent evidence against it
    bounded = float(g.gain[0])
    g.settle()
    whole = float(g.gain[0])
    g.refresh()
    assert bounded == float(g.gain[0]) == 0.0 and whole > 0.3, (bounded, whole)
    comp = _comp()
    for _ in range(600):  # a robot that lags (gain 0.8): the model learns to help
        v = rng.uniform(-1.0, 1.0, 2)
        dv = np.asarray(comp.predict_state(v).delta_v)
        comp.learn(v, dv, 0.8 * (v + dv))
    comp.freeze()
    settled = comp.guard.copy()
    settled.settle()
    restored = Compensator.from_state(comp.get_state())
    assert restored.frozen and restored.guard.gain_list == comp.guard.gain_list == settled.gain_list
    assert min(comp.guard.gain_list) > 0.5


def test_a_dv_that_changes_faster_than_the_robot_follows_is_not_credited_when_its_response_is_modelled() -> None:
    # a healthy robot (nothing to compensate) whose motor follows the command with a lag, and a model
    # whose Δv chatters: the robot only realises a lagged part of each Δv, so e0 = ε − Δv holds
    # −(the part it did not realise), which looks like an error that Δv predicts away
    rng = np.random.default_rng(3)
    dv = rng.normal(0.0, 0.2, 3000)
    realised = np.zeros_like(dv)
    for i in range(1, len(dv)):
        realised[i] = realised[i - 1] + 0.4 * (dv[i] - realised[i - 1])  # 25 ms motor lag at 100 Hz
    eps = realised + rng.normal(0.0, 0.01, len(dv))
    e0 = eps - dv
    raw = HarmGuard(1, response=1.0, change_z=0.0)
    _feed(raw, e0[:, None], dv[:, None])
    lagged = HarmGuard(1, response=2.5, change_z=0.0)  # the robot's response modelled
    for a, b in zip(e0, dv):
        lagged.observe(np.array([a]), np.array([b]), np.ones(1, dtype=bool), np.array([b]))
    assert raw.gain[0] > 0.3 and lagged.gain[0] == 0.0, (raw.gain, lagged.gain)


def test_old_states_and_logs_restore_with_the_guard_as_it_was() -> None:
    from ffcomp.service.compensator import SETTINGS_ADDED_LATER
    comp = _comp()
    state = comp.get_state()
    for k in SETTINGS_ADDED_LATER:
        del state["settings"][k]
    for k in ("realised", "recent", "changes"):
        del state["guard"][k]
    old = Compensator.from_state(state)
    assert old.settings.guard_response == 1.0 and old.settings.guard_change_z == 0.0
    assert old.settings.guard_recent_z == 0.0 and CompensatorSettings().guard_recent_z > 0.0
    assert CompensatorSettings().guard_change_z > 0.0
    with pytest.raises(ConfigError, match="guard_response"):
        CompensatorSettings(guard_response=0.5)


def test_axes_ramp_in_together_for_one_window_then_per_axis() -> None:
    """guard_joint_ramp: while compensation ramps in, an axis whose evidence is thin (here one with
    nothing but noise to learn) holds the other axis at its gain; after one guard window it no
    longer does, and without the setting it never did."""
    def run(joint: bool) -> list[list[float]]:
        s = CompensatorSettings(n_axes=2, use_acc=False, min_samples=200, guard_window=300.0,
                                guard_joint_ramp=joint)
        comp = Compensator(make("rls", 2, 2, lam=0.999, delta=0.1), s)
        rng = np.random.default_rng(1)
        gains = []
        for i in range(1200):
            v = np.array([np.sin(0.02 * i), np.cos(0.013 * i)])
            pred = comp.predict(v)
            # axis 0 loses 20 % of its speed (learnable); axis 1 only has measurement noise
            meas = pred.v_cmd * np.array([0.8, 1.0]) + rng.normal(0.0, [0.002, 0.05])
            comp.learn(pred.state, pred.delta_v, meas)
            gains.append(list(comp.guard.gain_list))
        return gains

    joint, per_axis = run(True), run(False)
    ramp = joint[200:499]  # samples 201..499: learned < min_samples + guard_window
    assert all(g[0] == g[1] for g in ramp)
    assert max(g[0] for g in per_axis[200:499]) > 0.5 > max(g[0] for g in ramp)  # held back, then not
    assert joint[-1][0] > 0.8 and joint[-1][0] > joint[-1][1] + 0.3, joint[-1]


def _noisy_heading_axis(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """An axis measured from a noisy pose: e0 = the model's error along a smooth path plus the
    pose noise differentiated (what successive poses give), and a model that predicts the error
    away. Per sample the noise is about 30 × the error; in the mean of ten, about 3 ×."""
    rng = np.random.default_rng(seed)
    t = 0.01 * np.arange(n)
    err = 0.1 * np.sin(0.8 * t) + 0.05
    pose_noise = rng.normal(0.0, 0.02, n + 1)
    e0 = err + (pose_noise[1:] - pose_noise[:-1]) / 0.01
    return e0[:, None], -err[:, None]


def test_blocks_let_the_gain_open_on_an_axis_whose_noise_is_a_differentiated_pose() -> None:
    e0, p = _noisy_heading_axis(8000, seed=3)
    per_sample, in_blocks = HarmGuard(1, window=4000), HarmGuard(1, window=4000, block=10)
    _feed(per_sample, e0, p)
    _feed(in_blocks, e0, p)
    assert per_sample.gain[0] < 0.2, per_sample.gain  # the noise hides the help
    assert in_blocks.gain[0] > 0.8, in_blocks.gain


def test_blocks_still_shut_the_gain_for_a_model_that_harms() -> None:
    e0, p = _noisy_heading_axis(8000, seed=4)
    g = HarmGuard(1, window=4000, block=10)
    _feed(g, e0, -p)  # the wrong sign: it doubles the error
    assert g.gain[0] == 0.0


def test_a_block_is_gathered_over_active_samples_only_and_round_trips() -> None:
    g = HarmGuard(2, window=200, block=4)
    on, off = np.ones(2, dtype=bool), np.zeros(2, dtype=bool)
    for k in range(3):
        g.observe(np.full(2, 0.5), np.full(2, -0.5), on)
        g.observe(np.full(2, 9.0), np.full(2, 9.0), off)  # a stop: not gathered
    assert g.pending[2].tolist() == [3.0, 3.0] and not g.block_sums.any()
    assert 2.9 < g.weight[0] < 3.0  # the samples' own sums go on per sample
    state = msgpack.unpackb(msgpack.packb(g.get_state()))
    h = HarmGuard(2, window=200, block=4)
    h.set_state(state)
    for guard in (g, h):
        guard.observe(np.full(2, 0.5), np.full(2, -0.5), on)  # the fourth: the block's mean goes in
    assert g.block_sums[[3, 7]].tolist() == h.block_sums[[3, 7]].tolist() == [[4.0, 4.0]] * 2
    assert g.block_sums[1].tolist() == [4 * -0.25] * 2 and not g.pending.any() and not h.pending.any()
    assert g.get_state() == h.get_state()
    old = {k: v for k, v in state.items() if k not in ("pending", "block_sums")}  # a state from before blocks
    h.set_state(old)
    assert not h.pending.any() and not h.block_sums.any()
    with pytest.raises(StateError, match="pending"):
        h.set_state({**state, "pending": [[0.0, 0.0], [0.0, 0.0], [4.0, 4.0]]})  # a full block never waits
    with pytest.raises(ConfigError, match="guard_block"):
        HarmGuard(2, window=200, block=0)
    with pytest.raises(ConfigError, match="guard_block"):
        CompensatorSettings(guard_block=2.5)
    assert CompensatorSettings.from_recorded({}).guard_block == 1  # old logs replay per sample


@pytest.mark.parametrize("block", [10, 25, 100])
def test_a_useless_model_gets_no_gain_whatever_the_block(block: int) -> None:
    """A block is one independent sample at least: counted as `correlation` samples' worth, a
    block longer than that would vouch for a model after one block (its own fit is exact)."""
    for seed in range(10):
        rng = np.random.default_rng(seed)
        g = HarmGuard(1, window=500, block=block)
        highest = 0.0
        for e0, p in zip(rng.normal(0.0, 0.3, (1500, 1)), rng.normal(0.0, 0.3, (1500, 1))):
            g.observe(e0, p, np.ones(1, dtype=bool))
            highest = max(highest, float(g.gain[0]))
        assert highest <= 0.05, (seed, highest)


def test_set_state_forgets_the_block_estimates_it_had() -> None:
    e0, p = _noisy_heading_axis(3000, seed=5)
    g = HarmGuard(1, window=1000, block=10)
    _feed(g, e0[:1000], p[:1000])
    early = msgpack.unpackb(msgpack.packb(g.get_state()))
    _feed(g, e0[1000:], p[1000:])
    fresh = HarmGuard(1, window=1000, block=10)
    for guard in (g, fresh):
        guard.set_state(early)
        _feed(guard, e0[1000:1005], p[1000:1005])  # within the block: the estimates are the restored ones
    assert g.gain.tolist() == fresh.gain.tolist() and g.get_state() == fresh.get_state()


def test_guard_block_beyond_the_window_is_refused_by_the_settings() -> None:
    with pytest.raises(ConfigError, match=r"guard_block \(600\) must not exceed guard_window \(500"):
        CompensatorSettings(guard_window=500.0, guard_block=600)
