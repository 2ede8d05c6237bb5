"""The pairing rules of docs/wire.md, one by one, on service.pairer.Pairer (pure, no Zenoh), and the
delay estimator of service.delay on a plant whose delay is known."""
from __future__ import annotations

import math

import numpy as np
import pytest

from ffcomp.service.config import parse_fleet
from ffcomp.service import delay as delay_mod
from ffcomp.service.delay import EVERY, GIVE_UP_WINDOWS, DelayEstimator
from ffcomp.service.errors import ConfigError
from ffcomp.service.pairer import CLOCK_STEP, HOLD_MAX, Pairer

DT = 0.01
TAU = 0.1
TOL = 0.004


def _pairer(**kw) -> Pairer:
    return Pairer(tau=TAU, tolerance=TOL, capacity=512, n_axes=3, **kw)


def _state(j: int) -> np.ndarray:
    return np.array([j / 100, 0.0, 0.5, 0.0, 0.0, 0.0])


def _commands(p: Pairer, n: int, t0: float = 50.0, seq0: int = 0, dv: float = 0.2) -> list:
    out: list = []
    for j in range(n):
        out += p.command(t0 + j * DT, seq0 + j, _state(seq0 + j), (dv, dv, dv))
    return out


def _obs(t: float, seq: int | None = None, **kw) -> dict:
    m = {"v": 1, "t": t, "v_meas": [0.0, 0.0, 0.0], **kw}
    if seq is not None:
        m["seq"] = seq
    return m


def test_pairs_by_time_with_the_tau_and_the_tolerance() -> None:
    p = _pairer()
    _commands(p, 20)
    cmd = p.observe(_obs(50.0 + 5 * DT + TAU + 0.003))
    assert cmd.seq == 5 and cmd.delta_v == (0.2, 0.2, 0.2)
    assert p.observe(_obs(50.0 + 6 * DT + TAU + 0.005)) is None  # 5 ms from both neighbours: none
    assert p.counts.no_command == 1 and p.unpaired == 1


def test_a_command_is_learned_once() -> None:
    """Three identical observes of seq 1 are one sample (today: paired 3)."""
    p = _pairer()
    _commands(p, 5)
    got = [p.observe(_obs(50.0 + DT + TAU, seq=1)) for _ in range(3)]
    assert [g is not None for g in got] == [True, False, False]
    assert p.counts.duplicates == 2 and p.unpaired == 2
    assert p.observe(_obs(50.0 + DT + TAU)) is None  # by time, the same command: still once
    assert p.counts.duplicates == 3


def test_seq_wins_but_t_must_be_plausible() -> None:
    p = _pairer()
    _commands(p, 20)
    assert p.observe(_obs(50.0 + 9 * DT + TAU, seq=3)).seq == 3  # by time this would be command 9
    assert p.observe(_obs(50.0 + 4 * DT + 998.0, seq=4)) is None  # 998 s off: refused, not learned
    assert p.observe(_obs(50.0 + 5 * DT - 0.05, seq=5)) is None  # before its own command
    assert p.counts.seq_t_mismatch == 2
    assert p.observe(_obs(50.0 + 6 * DT + TAU + 0.249, seq=6)) is not None  # just inside τ + 0.25 s: accepted


def test_an_early_observe_is_held_until_its_command_arrives() -> None:
    p = _pairer()
    _commands(p, 10)
    assert p.observe(_obs(50.0 + 12 * DT + TAU, seq=12)) is None  # seq 12 not issued yet
    assert p.observe(_obs(50.0 + 11 * DT + TAU)) is None  # by time: 20 ms ahead of the newest command
    assert p.held == 2 and p.counts.early_held == 2 and p.unpaired == 0
    released = _commands(p, 3, seq0=10, t0=50.0 + 10 * DT)
    assert sorted(cmd.seq for cmd, _obs in released) == [11, 12]
    assert p.held == 0 and p.counts.early_paired == 2
    # far ahead: refused at once, not held
    assert p.observe(_obs(50.0 + 60 * DT + TAU)) is None and p.counts.ahead == 1
    assert p.observe(_obs(50.0 + 60 * DT + TAU, seq=500)) is None and p.counts.seq_unknown == 1


def test_held_observes_are_bounded_and_expire() -> None:
    p = _pairer()
    _commands(p, 5)
    for k in range(HOLD_MAX + 3):
        p.observe(_obs(50.0 + 4 * DT + TAU + 0.02 + k * 1e-4))
    assert p.held == HOLD_MAX and p.counts.early_expired == 3
    _commands(p, 30, seq0=5, t0=50.0 + 5 * DT + 0.05)  # commands jump past them: they can never pair
    assert p.held == 0 and p.counts.early_expired == HOLD_MAX + 3
    assert p.unpaired == HOLD_MAX + 3


def test_fallback_notices_set_the_applied_delta_v_to_zero() -> None:
    p = _pairer()
    _commands(p, 10)
    p.observe(_obs(50.0 + 0.5, fallbacks=[3, 12]))  # 12 has not reached the server yet
    _commands(p, 5, seq0=10, t0=50.0 + 10 * DT)
    a = p.observe(_obs(50.0 + 3 * DT + TAU))
    b = p.observe(_obs(50.0 + 4 * DT + TAU))
    c = p.observe(_obs(50.0 + 12 * DT + TAU))
    assert a.seq == 3 and a.delta_v == (0.0, 0.0, 0.0)
    assert b.seq == 4 and b.delta_v == (0.2, 0.2, 0.2)
    assert c.seq == 12 and c.delta_v == (0.0, 0.0, 0.0)
    assert p.counts.fallbacks == 2


def test_held_notices_label_with_the_delta_v_the_robot_kept() -> None:
    """(seq, from_seq): the robot got the Δv answered for from_seq; a notice that comes before its
    command waits for it."""
    p = _pairer()
    for j in range(10):
        p.command(50.0 + j * DT, j, _state(j), (0.01 * j,) * 3)
    p.observe(_obs(50.0 + 0.5, held=[[4, 2], [11, 9]]))  # 11 has not reached the server yet
    for j in range(10, 15):
        p.command(50.0 + j * DT, j, _state(j), (0.01 * j,) * 3)
    a = p.observe(_obs(50.0 + 4 * DT + TAU))
    b = p.observe(_obs(50.0 + 11 * DT + TAU))
    c = p.observe(_obs(50.0 + 12 * DT + TAU))
    assert a.seq == 4 and a.delta_v == (0.02,) * 3
    assert b.seq == 11 and b.delta_v == (0.09,) * 3
    assert c.seq == 12 and c.delta_v == (0.12,) * 3
    assert p.counts.fallbacks == 2


@pytest.mark.parametrize("step", [1.0, -1.0])
def test_a_clock_step_learns_nothing_across_it_and_pairing_resumes(step: float) -> None:
    """A 100 Hz stream (predict, then the measurement of the command τ earlier) whose clock steps
    at tick 200. Every learned pair must be one command and its own measurement, by true time."""
    p = _pairer()
    k_step, n = 200, 500
    true_of_cmd: dict[int, float] = {}
    learned = []
    lag = int(round(TAU / DT))
    for k in range(n):
        t_true = 10.0 + k * DT
        off = step if k >= k_step else 0.0
        true_of_cmd[k] = t_true
        assert p.command(t_true + off, k, _state(k), (0.1, 0.1, 0.1)) == ()  # nothing is held here
        if k >= lag:
            # the measurement of command k - lag, stamped when it is taken (now), by the clock of now
            cmd = p.observe(_obs(t_true + off))
            if cmd is not None:
                learned.append((cmd.seq, t_true))
    across = [s for s, t_meas in learned if true_of_cmd[s] < 10.0 + k_step * DT <= t_meas]
    wrong = [s for s, t_meas in learned if not math.isclose(t_meas - true_of_cmd[s], TAU, abs_tol=1e-6)]
    assert across == [] and wrong == []
    assert len(learned) >= n - lag - 2 * lag - 2  # only the step's window is lost
    assert max(s for s, _ in learned) == n - 1 - lag  # pairing resumed
    if step < 0:  # seen by the commands first: one step, and the observes' side does not count it again
        assert p.counts.clock_steps == 1 and p.counts.clock_skipped >= 1
    else:
        assert p.counts.clock_gaps == 1 and p.counts.clock_skipped == lag


def test_small_reordering_is_not_a_clock_step() -> None:
    p = _pairer()
    _commands(p, 30)
    p.command(50.0 + 5 * DT + 0.001, 999, _state(0), (0.0, 0.0, 0.0))  # late, out of order
    assert p.counts.clock_steps == 0 and len(p.history) == 31
    p.observe(_obs(50.0 + 29 * DT + TAU))
    p.observe(_obs(50.0 + 29 * DT + TAU - CLOCK_STEP / 2))  # an older measurement, not a step
    assert p.counts.clock_steps == 0


# --------------------------------------------------------------------------- the delay
def _plant_run(est: DelayEstimator, delay: float, seconds: float, seed: int = 0, time_constant: float = 0.025,
               noise: float = 0.02, mean: bool = False) -> list[float]:
    """Commands: random steps every 0.3 s (a robot driving); velocity: dead time + first-order lag;
    measurements with noise, stamped by the sender's clock: the velocity at the stamp, or with
    ``mean`` its mean over the period from the stamp on (a velocity from two successive poses).
    Feeds ``est``; returns its τ in use."""
    rng = np.random.default_rng(seed)
    n = int(seconds / DT)
    u = np.repeat(rng.uniform(-1, 1, (n // 30 + 1, 3)), 30, axis=0)[:n]
    u = u + 0.02 * rng.standard_normal(u.shape)
    a = math.exp(-DT / time_constant)
    g = time_constant / DT * (1 - a)  # the share of a period's mean owed to the velocity at its start
    v = np.zeros(3)
    d = int(round(delay / DT))
    times = 100.0 + DT * np.arange(n)
    taus = []
    for k in range(d, n):
        start = v
        v = a * v + (1 - a) * u[k - d]
        meas = (1 - g) * u[k - d] + g * start if mean else v
        if est.add(times[k], (meas + noise * rng.standard_normal(3)).tolist()):
            i = k + 1
            est.update(times[:i], u[:i])
        taus.append(est.tau)
    return taus


@pytest.mark.parametrize("mean", [False, True], ids=["sampled", "interval-mean"])
@pytest.mark.parametrize("time_constant", [0.025, 0.05])
@pytest.mark.parametrize("delay", [0.07, 0.13])
def test_the_delay_estimate_finds_the_dead_time(delay: float, time_constant: float, mean: bool) -> None:
    """Whether the velocity is sampled at its stamp or averaged over the period after it, and
    whether the motors' time constant lies on the grid of tried ones (5 periods) or between two."""
    est = DelayEstimator(TAU, 3, auto=False)
    _plant_run(est, delay, 40.0, time_constant=time_constant, mean=mean)  # checked every 6 s: 5 windows
    st = est.state
    assert st.estimate is not None and abs(st.estimate - delay) <= DT / 4, st  # well inside the midpoint to a neighbour
    assert st.confidence >= 0.8 and st.period == pytest.approx(DT)
    assert est.tau == TAU  # not auto: the configured τ stays in use


def test_auto_finds_the_delay_within_bounds() -> None:
    est = DelayEstimator(TAU, 3, auto=True)
    taus = _plant_run(est, 0.13, 30.0)
    assert abs(taus[-1] - 0.13) <= DT
    far = DelayEstimator(TAU, 3, auto=True)
    _plant_run(far, 0.35, 30.0)
    assert far.tau <= far.hi + 1e-12 and far.hi == pytest.approx(0.2)  # bounded: max(2τ, τ + 0.1 s)


def _scripted_taus(monkeypatch: pytest.MonkeyPatch, bests: list[float], tau: float = 0.13,
                   with_settled: bool = False):
    """τ in use after each of the windows whose own best lag is each of ``bests`` (None: a window
    that gives no estimate), and whether it had settled then."""
    est = DelayEstimator(tau, 1, auto=True)
    lags = 0.05 + DT * np.arange(16)
    script = iter(bests)
    def table(*_a):
        best = next(script)
        return None if best is None else (lags, ((lags - best) ** 2)[None, :] * 1e6)
    monkeypatch.setattr(est, "_window_table", table)
    cmd_t = 100.0 + DT * np.arange(10)
    taus, settled = [], []
    for _ in bests:
        est.update(cmd_t, np.zeros((10, 1)))
        taus.append(est.tau)
        settled.append(est.settled)
    return (taus, settled) if with_settled else taus


def test_auto_goes_straight_to_its_first_estimate_and_moves_smoothly_after(monkeypatch: pytest.MonkeyPatch) -> None:
    """Until τ first settles nothing is paired by time with it (deferred), so it goes straight to
    the first confident estimate; once the robot learns with it, τ moves one period per window and
    is not settled while it moves (the samples wait)."""
    taus, settled = _scripted_taus(monkeypatch, [0.15] * 6 + [0.10] * 30, tau=0.1, with_settled=True)
    first = next(i for i, t in enumerate(taus) if t != pytest.approx(0.1))
    assert taus[first] == pytest.approx(0.15) and settled[first] and not any(settled[:first])
    assert np.abs(np.diff(taus[first:])).max() <= DT + 1e-9
    assert taus[-1] == pytest.approx(0.10) and settled[-1]
    moving = [i for i in range(first + 1, len(taus)) if abs(taus[i] - taus[i - 1]) > 1e-9 and not settled[i]]
    assert moving  # on its way between two estimates the samples wait


def test_after_giving_up_the_first_confident_estimate_is_still_gone_to_straight(monkeypatch: pytest.MonkeyPatch) -> None:
    """GIVE_UP_WINDOWS windows without an estimate: τ as it is counts. When a confident estimate
    then comes, nothing was paired with a confident τ yet, so τ goes there in one move."""
    bests = [None] * GIVE_UP_WINDOWS + [0.2] * 6
    taus, settled = _scripted_taus(monkeypatch, bests, tau=0.1, with_settled=True)
    assert settled[GIVE_UP_WINDOWS - 1] and taus[GIVE_UP_WINDOWS - 1] == pytest.approx(0.1)
    moves = [i for i in range(1, len(taus)) if abs(taus[i] - taus[i - 1]) > 1e-9]
    assert len(moves) == 1 and taus[moves[0]] == pytest.approx(0.2) and settled[moves[0]]


def test_auto_is_not_settled_while_a_move_is_interrupted(monkeypatch: pytest.MonkeyPatch) -> None:
    """τ settled at 150 ms and on its way to 100 ms: windows that disagree stop it (not confident),
    but the samples still wait, until GIVE_UP_WINDOWS such windows in a row; then τ as it is counts."""
    wild = [0.19, 0.06] * 10
    bests = [0.15] * 6 + [0.10] * 10 + wild[:GIVE_UP_WINDOWS + 3]
    taus, settled = _scripted_taus(monkeypatch, bests, tau=0.1, with_settled=True)
    assert 0.10 + 1e-9 < taus[15] < 0.15 - 1e-9 and not settled[15]  # moving, one period per window
    stop = next(i for i in range(16, len(taus)) if taus[i] == taus[i - 1])  # the first window in doubt
    assert taus[stop] > 0.10 + 1e-9
    assert not any(settled[15:stop + GIVE_UP_WINDOWS - 1])  # stopped mid-way: the samples still wait
    assert settled[stop + GIVE_UP_WINDOWS - 1] and taus[-1] == taus[stop]


def test_a_settled_auto_tau_holds_against_an_estimate_between_two_lags(monkeypatch: pytest.MonkeyPatch) -> None:
    """A delay between two commands' lags: the estimate sits near the midpoint. τ stays where it
    settled until the estimate is clearly nearer another lag (HOLD_PERIODS), so pairing does not
    flip a period back and forth with the noise. The windows are scripted: the rule is what is tested."""
    bests = [0.13] * 5 + [0.1356] * 20 + [0.1395] * 20  # settles at 130; just past the midpoint; clearly 140
    taus, settled = _scripted_taus(monkeypatch, bests, with_settled=True)
    assert taus[4:25] == [pytest.approx(0.13)] * 21 and all(settled[4:25])
    assert taus[-1] == pytest.approx(0.14) and settled[-1]
    monkeypatch.setattr(delay_mod, "HOLD_PERIODS", 0.0)  # without the hold, the midpoint flips it
    assert _scripted_taus(monkeypatch, bests)[24] == pytest.approx(0.14)


def test_auto_waits_for_tau_then_learns_what_it_deferred_with_it() -> None:
    """tau = "auto", configured 0.1 s, true delay 0.15 s: until τ has settled on the estimate, an
    observe paired by time is deferred, not learned and not lost; then each is paired with the
    settled τ and handed out by the next commands. Every sample learned has the true lag."""
    p = Pairer(tau=TAU, tolerance=TOL, capacity=4096, n_axes=3, tau_auto=True)
    rng = np.random.default_rng(5)
    n, d = 4000, 15
    u = np.repeat(rng.uniform(-1, 1, (n // 30 + 1, 3)), 30, axis=0)[:n] + 0.02 * rng.standard_normal((n, 3))
    a, v = math.exp(-DT / 0.025), np.zeros(3)
    t_cmd, learned, settled_at = {}, [], None
    for k in range(n):
        t = 100.0 + k * DT
        t_cmd[k] = t
        learned += [(c.seq, o["t"]) for c, o in p.command(t, k, np.concatenate([u[k], np.zeros(3)]), (0.0,) * 3)]
        if k >= d:
            v = a * v + (1 - a) * u[k - d]
            c = p.observe(_obs(t, v_meas=(v + 0.02 * rng.standard_normal(3)).tolist()))
            if c is not None:
                learned.append((c.seq, t))
        if settled_at is None and p.delay.settled:
            settled_at = k
    assert settled_at is not None and p.tau == pytest.approx(0.15)
    assert p.counts.deferred >= (settled_at - d) - 5 and p.deferred == 0
    assert p.counts.deferred_paired >= p.counts.deferred - 5 and p.counts.deferred_expired == 0
    assert all(math.isclose(t_m - t_cmd[s], 0.15, abs_tol=1e-6) for s, t_m in learned)
    assert len(learned) >= n - d - 25  # nothing but the first few commands' measurements is lost
    assert p.unpaired <= 25


def test_deferred_observes_expire_with_their_commands_and_with_a_clock_step() -> None:
    p = Pairer(tau=TAU, tolerance=TOL, capacity=64, n_axes=3, tau_auto=True)
    _commands(p, 200)
    for k in range(150):  # before any estimate: all deferred, at most as many as commands are kept
        assert p.observe(_obs(50.0 + k * DT + TAU)) is None
    assert p.deferred == 64 and p.counts.deferred == 150 and p.counts.deferred_expired == 150 - 64
    p.observe(_obs(50.0 + 150 * DT + TAU, seq=150))  # with seq: paired at once, whatever τ is
    assert p.counts.deferred == 150 and p.deferred == 64
    p.command(50.0 + 200 * DT - 5.0, 200, _state(0), (0.0,) * 3)  # the clock steps back 5 s
    assert p.deferred == 0 and p.counts.deferred_expired == 150
    assert p.unpaired == 150 and p.counts.clock_steps == 1


def test_a_deferred_observe_whose_command_left_the_history_counts_as_expired(monkeypatch: pytest.MonkeyPatch) -> None:
    """The deferred queue holds as many observes as the history holds commands, but the oldest
    of them point τ further back: at release, those whose command has gone count as expired."""
    settled = _settle_switch(monkeypatch)
    p = Pairer(tau=TAU, tolerance=TOL, capacity=64, n_axes=3, tau_auto=True)
    for k in range(200):
        p.command(50.0 + k * DT, k, _state(k), (0.0,) * 3)
        if k >= 10:
            p.observe(_obs(50.0 + k * DT))  # measures command k - 10
    assert p.deferred == 64
    settled[0] = True
    released = []
    for k in range(200, 210):
        released += p.command(50.0 + k * DT, k, _state(k), (0.0,) * 3)
    # 190 deferred, 126 of them beyond the cap; the 64 kept measure commands 126..189, and when the
    # first release comes (command 200) the history holds 137..200: 11 have lost their command
    assert p.counts.no_command == 0 and p.deferred == 0
    assert p.counts.deferred_expired == 126 + 11 and len(released) == 64 - 11
    assert sorted(c.seq for c, _ in released) == list(range(137, 190))


def test_auto_without_an_estimate_gives_up_waiting_and_pairs_with_its_tau() -> None:
    """Standing still there is nothing to estimate from: after GIVE_UP_WINDOWS windows "auto"
    pairs with the τ it has (the configured one) and learns what it deferred with it."""
    p = Pairer(tau=TAU, tolerance=TOL, capacity=8192, n_axes=3, tau_auto=True)
    learned = []
    n = int((GIVE_UP_WINDOWS + 3) * EVERY / DT)
    for k in range(n):
        t = 100.0 + k * DT
        learned += [c.seq for c, _o in p.command(t, k, _state(0), (0.0,) * 3)]
        if k >= 10:
            c = p.observe(_obs(t))
            learned += [c.seq] if c is not None else []
        if k == int((GIVE_UP_WINDOWS - 2) * EVERY / DT):
            assert not p.delay.settled and not learned
    assert p.delay.settled and p.tau == TAU and p.delay.state.estimate is None
    assert sorted(learned) == list(range(n - 10)) and p.counts.deferred_paired == p.counts.deferred > 0


def test_no_estimate_while_standing_still() -> None:
    est = DelayEstimator(TAU, 3, auto=True)
    t = 100.0 + DT * np.arange(2000)
    for k in range(2000):
        if est.add(t[k], [0.0, 0.0, 0.0]):
            est.update(t[: k + 1], np.zeros((k + 1, 3)))
    assert est.state.estimate is None and est.tau == TAU


# --------------------------------------------------------------------------- config
def test_tau_auto_in_the_fleet_file() -> None:
    fleet = parse_fleet('[classes.a]\npreset = "ssl_omni"\ntau = "auto"\n[classes.b]\npreset = "ssl_omni"\n'
                        '[robots]\ndefault = "a"\n')
    a, b = fleet.classes["a"], fleet.classes["b"]
    assert a.tau_auto and a.tau == 0.1 and a.config_dict()["tau_auto"] is True
    assert not b.tau_auto and b.config_dict()["tau_auto"] is False
    with pytest.raises(ConfigError, match='classes.c.tau: .* or "auto"'):
        parse_fleet('[classes.c]\npreset = "ssl_omni"\ntau = "sometimes"\n')


def test_tau_auto_measures_from_the_given_tau_and_round_trips_through_the_sims_fleet_file() -> None:
    """tau_auto = true measures τ starting from the class's own tau; false, or a number alone, keeps it
    fixed. The fleet file that `--via-server` writes keeps both (it used to drop "auto")."""
    from ffcomp.sim.remote import fleet_toml

    fleet = parse_fleet('[classes.a]\nlearner = "rls"\ntau = 0.13\ntau_auto = true\n'
                        '[classes.b]\npreset = "ssl_omni"\ntau = "auto"\ntau_auto = false\n'
                        '[classes.c]\nlearner = "rls"\ntau = 0.07\n[robots]\ndefault = "a"\n')
    a, b, c = fleet.classes["a"], fleet.classes["b"], fleet.classes["c"]
    assert (a.tau, a.tau_auto) == (0.13, True)
    assert (b.tau, b.tau_auto) == (0.1, True)  # "auto" says so itself
    assert (c.tau, c.tau_auto) == (0.07, False)
    again = parse_fleet(fleet_toml(dict(fleet.classes))).classes
    assert {k: (v.tau, v.tau_auto) for k, v in again.items()} == {"a": (0.13, True), "b": (0.1, True),
                                                                   "c": (0.07, False)}
    with pytest.raises(ConfigError, match="classes.d.tau_auto: must be true or false"):
        parse_fleet('[classes.d]\nlearner = "rls"\ntau_auto = 1\n')


# --------------------------------------------------------------------------- the server's view
@pytest.mark.parametrize("auto", [False, True])
def test_worker_reports_a_delay_that_differs_from_the_configured_tau(auto: bool) -> None:
    """Class "fast" says τ = 0.1 s; the robot's measurements follow its commands by 0.15 s. The
    learning worker measures it, shows it in info (beside the configured τ) and records one
    tau_mismatch event; with tau = "auto" pairing then uses the measured delay."""
    from pathlib import Path

    from ffcomp.schemas.checks import validate
    from ffcomp.service.config import parse_fleet
    from ffcomp.service.robot import RobotSlot
    from ffcomp.service.worker import LearningWorker
    from test_server_worker import ListRecorder

    text = (Path(__file__).parent / "data" / "fleets" / "test_fleet.toml").read_text()
    if auto:
        text = text.replace('[classes.fast]\nlearner = "rls"\ntau = 0.1', '[classes.fast]\nlearner = "rls"\ntau = "auto"')
    fleet = parse_fleet(text)
    assert fleet.class_for("pair-delay").tau_auto is auto
    slot = RobotSlot("pair-delay", fleet.class_for("pair-delay"))
    rec = ListRecorder()
    w = LearningWorker(capacity=20_000, publish_interval=0.0, summary_interval=0.0, recorder=rec, slots=lambda: [slot])
    rng = np.random.default_rng(3)
    n, d = 4500, 15
    u = np.repeat(rng.uniform(-1, 1, (n // 30 + 1, 3)), 30, axis=0)[:n] + 0.02 * rng.standard_normal((n, 3))
    v = np.zeros(3)
    a = math.exp(-DT / 0.025)
    for k in range(n):  # queued before the worker starts: its order is the order of the stream
        t = 200.0 + k * DT
        w.push_command(slot, (t, k, np.concatenate([u[k], np.zeros(3)]), (0.0, 0.0, 0.0)))
        if k >= d:
            v = a * v + (1 - a) * u[k - d]
            w.push_observe(slot, codec_observe(t, v + 0.02 * rng.standard_normal(3)))
    w.start()
    w.stop(timeout=60.0)
    assert w.queued() == 0
    info = validate("admin_info", slot.info_message())
    delay = info["delay"]
    assert delay["tau"] == 0.1 and delay["tau_auto"] is auto
    assert abs(delay["tau_estimate"] - 0.15) <= DT and delay["confidence"] >= 0.8
    if auto:
        assert abs(delay["tau_used"] - 0.15) <= DT
        lags = [m["t_meas"] - m["t_cmd"] for m in rec.of("sample", "pair-delay")]
        assert abs(delay["tau_used"] - round(delay["tau_used"] / DT) * DT) < 1e-9  # whole periods
        # every sample: the ones measured before τ settled were deferred, then paired with it
        assert all(abs(lag - 0.15) <= 1e-6 for lag in lags) and len(lags) >= n - d - 25
        assert info["pairing"]["deferred_paired"] > 500 and info["pairing"]["deferred"] == info["pairing"]["deferred_paired"]
    else:
        assert delay["tau_used"] == 0.1
        lags = [m["t_meas"] - m["t_cmd"] for m in rec.of("sample", "pair-delay")[-100:]]
        assert all(abs(lag - 0.1) <= TOL for lag in lags)
    events = [m for m in rec.of("event", "pair-delay") if m["event"] == "tau_mismatch"]
    assert len(events) == 1 and abs(events[0]["detail"]["tau_estimate"] - 0.15) <= DT
    validate("event", events[0])


def codec_observe(t: float, v: np.ndarray) -> dict:
    from ffcomp.schemas import codec

    return codec.observe(t, v.tolist())


def test_a_deferred_observe_keeps_the_applied_delta_v_its_notices_gave(monkeypatch: pytest.MonkeyPatch) -> None:
    """Fallback notices are applied when the observe comes, not when its deferral ends."""
    settled = [False]
    monkeypatch.setattr(DelayEstimator, "settled", property(lambda self: settled[0]))
    p = _pairer(tau_auto=True)
    _commands(p, 10)
    assert p.observe(_obs(50.0 + 3 * DT + TAU, fallbacks=[3])) is None and p.deferred == 1
    assert p.observe(_obs(50.0 + 4 * DT + TAU)) is None and p.deferred == 2
    settled[0] = True
    released = _commands(p, 1, seq0=10, t0=50.0 + 10 * DT)
    assert [(c.seq, c.delta_v) for c, _o in released] == [(3, (0.0, 0.0, 0.0)), (4, (0.2, 0.2, 0.2))]
    assert p.counts.deferred_paired == 2 and p.counts.fallbacks == 1


def _settle_switch(monkeypatch: pytest.MonkeyPatch) -> list[bool]:
    settled = [False]
    monkeypatch.setattr(DelayEstimator, "settled", property(lambda self: settled[0]))
    return settled


def test_a_bad_stamp_is_refused_while_deferring_not_taken_for_the_future(monkeypatch: pytest.MonkeyPatch) -> None:
    """While τ settles, a stamp 1000 s ahead is refused as "ahead", as it would be otherwise: it
    must not become the newest observe stamp and make the next good one look like a clock step."""
    _settle_switch(monkeypatch)
    p = _pairer(tau_auto=True)
    _commands(p, 100)
    for k in range(20):
        assert p.observe(_obs(50.0 + k * DT + TAU)) is None
    assert p.observe(_obs(1050.0)) is None
    p.observe(_obs(50.0 + 20 * DT + TAU))
    assert p.counts.ahead == 1 and p.counts.clock_steps == 0 and p.deferred == 21 and len(p.history) == 100


def test_a_far_future_stamp_does_not_stop_the_delay_estimator() -> None:
    """The estimator keeps its window in stamp order: a refused stamp 1000 s ahead, had it gone in,
    would make every later measurement look old, and "auto" would never get another estimate."""
    p = _pairer(tau_auto=True)
    windows = []
    for k in range(800):  # 8 s at 100 Hz, the bad stamp after 2 s
        t = 50.0 + k * DT
        p.command(t, k, _state(k), (0.0,) * 3)
        if k >= 10:
            p.observe(_obs(t, v_meas=[0.1 * math.sin(k / 7), 0.0, 0.0]))
        if k == 200:
            p.observe(_obs(1050.0))
        windows.append(p.delay.state.windows)
    assert p.counts.ahead == 1
    assert windows[-1] > windows[300] > 0  # estimates went on after it


def test_a_deferred_observe_keeps_the_gap_rule_of_its_own_epoch(monkeypatch: pytest.MonkeyPatch) -> None:
    """After a pause, a measurement whose t - τ lies before the first new command is skipped: at
    once if τ says so when it comes, and when τ settles by the gap it came after, not a later one."""
    settled = _settle_switch(monkeypatch)
    p = _pairer(tau_auto=True)
    _commands(p, 100)  # 50.00 .. 50.99
    _commands(p, 50, t0=51.5, seq0=100)  # a pause: the first new command starts epoch 51.5
    assert p.counts.clock_gaps == 1
    assert p.observe(_obs(51.55)) is None and p.counts.clock_skipped == 1 and p.deferred == 0
    assert p.observe(_obs(51.62)) is None and p.deferred == 1  # 51.52 is after the pause: deferred
    _commands(p, 5, t0=53.0, seq0=150)  # another pause
    p.delay.tau = 0.63  # the settled τ points the deferred one at 50.99, before its pause
    settled[0] = True
    assert _commands(p, 1, t0=53.05, seq0=155) == []
    assert p.counts.clock_skipped == 2 and p.counts.deferred_paired == 0 and p.deferred == 0


def test_held_then_deferred_observes_are_counted_once(monkeypatch: pytest.MonkeyPatch) -> None:
    settled = _settle_switch(monkeypatch)
    p = _pairer(tau_auto=True)
    _commands(p, 10)
    settled[0] = True
    assert p.observe(_obs(50.0 + 11 * DT + TAU)) is None and p.held == 1  # early: held
    settled[0] = False
    _commands(p, 3, t0=50.0 + 10 * DT, seq0=10)  # its command comes; τ moves meanwhile
    c = p.counts
    assert p.held == 0 and p.deferred == 1 and c.early_deferred == 1 and c.early_paired == 0
    settled[0] = True
    released = _commands(p, 1, t0=50.0 + 13 * DT, seq0=13)
    assert [cmd.seq for cmd, _o in released] == [11]
    assert c.early_held == c.early_paired + c.early_deferred + c.early_expired + p.held
    assert c.deferred == c.deferred_paired + c.deferred_expired + p.deferred and p.unpaired == 0


def test_a_deferred_observe_whose_command_is_still_to_come_waits_in_order(monkeypatch: pytest.MonkeyPatch) -> None:
    """τ settles shorter than when they came: the newest deferred ones' commands are not there yet;
    they stay deferred (in order, not held), and pair when their commands come."""
    settled = _settle_switch(monkeypatch)
    p = _pairer(tau_auto=True)
    p.delay.tau = 0.15
    _commands(p, 20)
    for k in range(5):
        p.observe(_obs(50.0 + (15 + k) * DT + 0.15))  # commands 15..19, by τ = 0.15
    assert p.deferred == 5
    p.delay.tau = 0.05  # settles at 50 ms: they now answer commands 25..29, not sent yet
    settled[0] = True
    got = []
    for j in range(20, 32):
        got += [cmd.seq for cmd, _o in p.command(50.0 + j * DT, j, _state(j), (0.2,) * 3)]
    assert got == [25, 26, 27, 28, 29] and p.held == 0 and p.counts.deferred_paired == 5
