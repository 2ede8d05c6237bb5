"""The learning signal end to end (docs/wire.md): a real client against a real in-process server
over Zenoh whose predict replies are dropped 30 % of the time. The robot keeps the last Δv it got,
the client reports what it got, and the server labels those commands with it, so the model converges
to the one learned without timeouts; a client of the old contract (v_des, no notices) does not. The
recorded log replays to the live model bit for bit. The delay estimate on the SSL simulator, and
`ffcomp experiment signal --quick`."""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from conftest import free_port
from ffcomp.clients.client import CompensationClient
from ffcomp.schemas import codec, keys
from ffcomp.schemas.zconf import client_config
from ffcomp.service import replay as replay_mod
from ffcomp.service.config import parse_fleet
from ffcomp.service.persistence import Persistence, PersistenceOptions
from ffcomp.service.server import Server
from test_client import echo, fake_factory, wait_until  # noqa: F401  (fake_factory: a fixture)
from test_recorder_support import state_bytes

FLEET = Path(__file__).parent / "data" / "fleets" / "test_fleet.toml"
GAIN = np.array([0.95, 0.97, 0.96])  # the plant: v = GAIN * v_cmd + OFFSET, 100 ms later
OFFSET = np.array([0.15, -0.1, 0.3])
DELAY = 10  # ticks of 10 ms (the class's tau)
STEPS = 700


class _Unanswered:
    """A query whose reply is dropped: the server does everything else as usual."""

    def __init__(self, query: Any) -> None:
        self._q = query
        self.key_expr, self.payload = query.key_expr, query.payload

    def reply(self, *args: Any, **kwargs: Any) -> None:
        pass

    def reply_err(self, *args: Any, **kwargs: Any) -> None:
        pass


class DroppingServer(Server):
    """Answers a predict only when ``answer(seq)``; every predict is remembered and recorded."""

    def __init__(self, *args: Any, answer: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.answer = answer

    def _on_predict(self, query: Any) -> None:
        try:
            seq = codec.decode_predict_request(query.payload.to_bytes())["seq"]
        except Exception:
            seq = None
        super()._on_predict(query if seq is None or self.answer(seq) else _Unanswered(query))


def _v_des(k: int) -> list[float]:
    return [0.6 * np.sin(0.011 * k), 0.5 * np.cos(0.017 * k), 1.0 * np.sin(0.007 * k + 1.0)]


def _run(tmp: Path, robot: str, drop_p: float, report: bool) -> tuple[np.ndarray, dict, Path]:
    """Drive STEPS ticks (sender's clock 10 ms apart, not real time); the learned Δv on probe
    states, the robot's info, and the log directory."""
    rng = np.random.default_rng(7)
    drop = set(np.nonzero(rng.random(STEPS + 100) < drop_p)[0].tolist())
    port = free_port()
    fleet = parse_fleet(FLEET.read_text())
    persist = Persistence(PersistenceOptions(log_dir=tmp / "logs", snapshot_dir=None, flush_interval=0.02,
                                             restore=False), server_id="sig-test")
    server = DroppingServer(fleet, client_config(connect=[], listen=[f"tcp/127.0.0.1:{port}"]), server_id="sig-test",
                            recorder=persist.open_recorder(), answer=lambda seq: seq not in drop)
    persist.attach(server)
    server.start()
    try:
        # a client of the old contract sends v_des on a timeout and no notices
        with CompensationClient(f"tcp/127.0.0.1:{port}", timeout=0.2, backoff_after=0,
                                hold=0.1 if report else 0.0) as client:
            assert client.wait_for_server(10.0)
            bot = client.robot(robot)
            raw_put = client.session.declare_publisher(keys.observe_key(robot))
            sent: list[np.ndarray] = []
            fallbacks = 0
            last: Any = None  # the last reply used
            for k in range(STEPS):
                t = 10.0 + 0.01 * k
                r = bot.predict(_v_des(k), a_des=[0.0, 0.0, 0.0], t=t)
                fallbacks += r.fallback
                if not r.fallback:
                    last = r
                elif report and last is not None and t - last.t <= 0.1:  # the robot keeps the last Δv
                    assert np.array_equal(r.delta_v, last.delta_v) and np.allclose(r.v_cmd, _v_des(k) + last.delta_v)
                else:
                    assert not r.delta_v.any() and np.array_equal(r.v_cmd, _v_des(k))
                sent.append(r.v_cmd)
                if k >= DELAY:
                    v_meas = GAIN * sent[k - DELAY] + OFFSET
                    if report:
                        bot.observe(v_meas, t=t)
                    else:  # a client of the old contract: its observes carry no fallback notices
                        raw_put.put(codec.encode_observe(t, v_meas))
            assert fallbacks == len(drop & set(range(STEPS)))
            deadline = time.monotonic() + 20.0
            while True:
                info = bot.info()
                c = info["counters"]
                if c["paired"] + c["unpaired"] >= STEPS - DELAY or time.monotonic() > deadline:
                    break
                time.sleep(0.05)
            raw_put.undeclare()
            slot = server.fleet.get(robot)
            server.worker.control(slot, "publish")
            comp = slot.published.comp
            probe = [comp.predict(_v_des(k), [0.0, 0.0, 0.0]).delta_v for k in range(0, 3000, 7)]
            return np.array(probe), {**info, "n": slot.published.n}, tmp / "logs"
    finally:
        server.stop()


def test_timeouts_converge_to_the_compensation_without_them(tmp_path: Path) -> None:
    clean, info0, _ = _run(tmp_path / "a", "conv-sig-a", 0.0, True)
    new, info1, logs = _run(tmp_path / "b", "conv-sig-b", 0.3, True)
    old, info2, _ = _run(tmp_path / "c", "conv-sig-c", 0.3, False)
    assert info0["pairing"]["fallbacks"] == 0
    assert info1["pairing"]["fallbacks"] > 0.2 * STEPS and info2["pairing"]["fallbacks"] == 0

    def rel(x: np.ndarray) -> float:
        return float(np.sqrt(np.mean((x - clean) ** 2)) / np.sqrt(np.mean(clean ** 2)))

    print(f"relative RMSE of the learned Δv vs no timeouts: reported {rel(new):.4f}, old client {rel(old):.4f}")
    assert rel(new) <= 0.05, rel(new)
    assert rel(old) > 0.2, rel(old)  # today's labels: the fallbacks are learned as compensated

    # the recorded samples carry the applied Δv: replay rebuilds the live model bit for bit
    res = replay_mod.replay([logs])
    rb = res.robots["conv-sig-b"]
    assert rb.exact and rb.applied == info1["n"] > 0.9 * (STEPS - DELAY)
    probe = np.array([rb.comp.predict(_v_des(k), [0.0, 0.0, 0.0]).delta_v for k in range(0, 3000, 7)])
    assert np.array_equal(probe, new)


def test_experiment_signal_quick(tmp_path: Path) -> None:
    from ffcomp.sim.experiments import cli, signal

    assert cli.main(["signal", "--quick", "--out", str(tmp_path)]) == 0
    res = json.loads((tmp_path / "signal.json").read_text())
    assert set(res) >= {"timeouts", "delay", "clock", "targets", "plan"}
    assert set(res["timeouts"]["runs"]) == {"no_timeouts", *(c + s for c in signal.CLIENTS for s in ("", "_bursts"))}
    assert set(res["delay"]) == {"130ms", "70ms"} and set(res["clock"]["runs"]) == {"no_step", "+1s", "-1s"}
    assert set(res["delay_star"]) == {"130ms", "70ms"}  # shown, not a target
    assert all(set(d["runs"]) == {"true_tau", "auto"} for d in res["delay_star"].values())
    assert "### Delay on the star (not a target)" in (tmp_path / "signal.md").read_text()
    assert res["timeouts"]["runs"]["reported"]["fallbacks"] > 0
    # the verdicts are computed from the runs: recomputing them gives the same, changing a run changes them
    assert signal.targets(res) == res["targets"]
    for v in res["targets"].values():
        assert set(v) == {"value", "limit", "met"} and isinstance(v["met"], bool)
    res["clock"]["runs"]["-1s"]["learned_across_step"] = 5
    assert signal.targets(res)["clock_-1s_no_sample_across"]["met"] is False
    res["timeouts"]["rel_reported"] = 0.0
    assert signal.targets(res)["timeouts_within_5pct"]["met"] is True
    assert (tmp_path / "signal.md").read_text().startswith("## Learning signal")
    from ffcomp.clients.client import DEFAULT_HOLD
    from ffcomp.sim.ai import HOLD

    assert HOLD == DEFAULT_HOLD  # the simulated client holds like the real one


@pytest.mark.parametrize("true_delay", [0.13, 0.07])
def test_the_delay_estimate_on_the_ssl_simulator(true_delay: float) -> None:
    """The SSL robot drives circles (its commands rotate, its unequal wheels couple x and y, ω is
    differentiated from a noisy heading and steered on it), τ configured 100 ms, "auto": after
    six laps the estimate is the link's delay and pairing uses it (a per-axis fit read 150-180
    ms for 130 and 110 ms for 70 here). Six, not three: while the model learns fastest (the
    second lap) the commands change with what it learns, and at 70 ms the estimate sits one
    period long for a few windows before it comes back (after lap 5 with the label unfiltered,
    after lap 6 with the presets' label filter)."""
    from ffcomp.sim.experiments import signal
    from ffcomp.sim.experiments.common import drive
    from ffcomp.sim.metrics import omni_metrics
    from ffcomp.sim.omni import TRACKING_DISTURBANCE
    from ffcomp.sim.setups import SSLLink, ssl_run
    from ffcomp.sim.trajectories import circle

    link = SSLLink(cmd_delay=true_delay - signal.MEAS_DELAY, meas_delay=signal.MEAS_DELAY)
    be = signal.SignalBackend(seed=signal.seed_for(0, 10, 1), tau_auto=True)
    run = ssl_run("lwpr", circle(laps=1.0), TRACKING_DISTURBANCE, signal.seed_for(0, 0), backend=be, link=link)
    drive(run, [True] * 6, omni_metrics, None)
    delay = be.made[0].pairer.delay
    assert abs(delay.state.estimate - true_delay) <= 0.005, delay.state
    assert abs(delay.tau - true_delay) <= 1e-6, delay.tau


def test_the_client_reports_its_fallbacks_with_the_next_observe_single_and_batch() -> None:
    """No server: every predict falls back (the query went out, nobody answered). The next observe
    of that robot lists those seqs once, by itself (batch observes per robot)."""
    import zenoh

    port = free_port()
    conf = zenoh.Config.from_json5(json.dumps({
        "mode": "peer", "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]}, "connect": {"endpoints": []}}))
    got: list[tuple[str, dict]] = []
    with zenoh.open(conf) as listener:
        sub = listener.declare_subscriber("ffcomp/**", lambda s: got.append((str(s.key_expr), codec.unpack(s.payload.to_bytes()))))
        with CompensationClient(f"tcp/127.0.0.1:{port}", timeout=0.05, backoff_after=0) as client:
            bot = client.robot("fb-1")
            deadline = time.monotonic() + 10.0
            while not got:  # until the client's puts reach the listener (session connected)
                assert time.monotonic() < deadline, "no connection to the listener"
                bot.observe([0.0, 0.0, 0.0], t=0.0)
                time.sleep(0.02)
            time.sleep(0.1)
            got.clear()
            assert all(bot.predict([0.1, 0.0, 0.0], t=1.0 + 0.01 * k).fallback for k in range(3))
            bot.observe([0.0, 0.0, 0.0], t=1.1)
            bot.observe([0.0, 0.0, 0.0], t=1.11)
            r = client.predict_batch({"fb-2": [0.1, 0.0, 0.0], "fb-3": [0.2, 0.0, 0.0]}, t=2.0)
            assert r["fb-2"].fallback and r["fb-3"].fallback
            client.observe_batch({"fb-2": [0.0, 0.0, 0.0], "fb-3": [0.0, 0.0, 0.0]}, t=2.1)
            client.observe_batch({"fb-2": [0.0, 0.0, 0.0]}, t=2.11)
            deadline = time.monotonic() + 5.0
            while len(got) < 4 and time.monotonic() < deadline:
                time.sleep(0.02)
        sub.undeclare()
    single = [m for k, m in got if k == "ffcomp/robot/fb-1/observe"]
    batches = [m["observations"] for k, m in got if k == "ffcomp/batch/observe"]
    assert [m.get("fallbacks") for m in single] == [[0, 1, 2], None]
    for m in single:
        codec.decode_observe(codec.encode(m))  # valid Observe messages
    assert batches[0]["fb-2"]["fallbacks"] == [0] and batches[0]["fb-3"]["fallbacks"] == [0]
    assert "fallbacks" not in batches[1]["fb-2"]


def test_a_lost_reply_keeps_the_last_delta_v_for_a_while_and_says_so(fake_factory) -> None:
    """Replies 2-5 are lost. 2 and 3 (within ``hold`` of reply 1's stamp) keep its Δv; 4 (v_des all
    zero: no creep at standstill) and 5 (0.19 s after it) send v_des. The next observe says which."""

    def some(req: dict, query: Any) -> None:
        if req["seq"] in (0, 1):
            echo(req, query, delta=0.1 * (req["seq"] + 1))

    fake, client = fake_factory(some, timeout=0.2, backoff_after=0)
    bot = client.robot("r1")
    stamps = [10.0, 10.01, 10.02, 10.03, 10.04, 10.2]
    v = [[0.5, 0.0, -1.0]] * 4 + [[0.0, 0.0, 0.0], [0.5, 0.0, -1.0]]
    r = [bot.predict(x, t=t) for x, t in zip(v, stamps)]
    assert not r[1].fallback and np.allclose(r[1].delta_v, 0.2)
    for held in r[2:4]:
        assert held.fallback and held.reason in ("timeout", "no_server")
        assert np.allclose(held.delta_v, 0.2) and np.allclose(held.v_cmd, np.array(v[2]) + 0.2)
    for plain, x in zip(r[4:], v[4:]):
        assert plain.fallback and not plain.delta_v.any() and np.array_equal(plain.v_cmd, x)
    assert bot.observe([0.0, 0.0, 0.0], t=10.3)
    assert wait_until(lambda: len(fake.observes) == 1)
    assert fake.observes[0]["held"] == [[2, 1], [3, 1]] and fake.observes[0]["fallbacks"] == [4, 5]
