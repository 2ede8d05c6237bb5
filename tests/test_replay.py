"""Replay: recorded settings rebuild the live model bit for bit; other learners show what they
would have done; crashed (footer-less) logs are read up to their torn tail."""
from __future__ import annotations

import json

import numpy as np
import pytest

from ffcomp.service import replay as replay_mod
from ffcomp.service.errors import ConfigError
from ffcomp.service.recording import McapRecorder
from ffcomp.service.recording.reader import LogSet
from test_recorder_support import LiveSim, state_bytes


def _record(tmp_path, learner="rls", params=None, steps=150, robots=("r1", "r2"), events=True):
    rec = McapRecorder(tmp_path / "log", flush_interval=0.02)
    sim = LiveSim(rec, learner, params)
    for rid in robots:
        sim.add(rid)
    sim.run(steps, list(robots))
    if events:
        sim.event("r1", "freeze")
        sim.run(20, list(robots))
        sim.event("r1", "unfreeze")
        sim.run(20, list(robots))
        sim.event("r2", "reset")
        sim.run(steps // 2, list(robots))
        sim.summary("r1")
    rec.close()
    return sim


@pytest.mark.parametrize("learner,params", [("rls", {"lam": 0.995}), ("lwpr", {"init_D": 20.0})])
def test_replay_with_recorded_settings_is_bit_exact(tmp_path, learner, params):
    sim = _record(tmp_path, learner, params)
    res = replay_mod.replay([tmp_path / "log"])
    assert set(res.robots) == {"r1", "r2"}
    for rid, live in sim.robots.items():
        rb = res.robots[rid]
        assert rb.exact and rb.missing == 0 and rb.applied == live.n
        assert state_bytes(rb.comp) == state_bytes(live.comp), f"{rid}: replayed model differs from the live one"
        x = np.array([0.4, -0.2, 0.1, 0.3, 0.0, -0.1])
        assert np.array_equal(rb.comp.predict(x[:3], x[3:]).delta_v, live.comp.predict(x[:3], x[3:]).delta_v)
    assert sim.robots["r1"].comp.summary()["frozen_skipped"] == 20  # the freeze really was replayed


def test_replay_other_learner_reports_errors(tmp_path, capsys):
    _record(tmp_path, "rls", {"lam": 0.999}, steps=300, events=False)
    out_json = tmp_path / "r.json"
    rc = replay_mod.main([str(tmp_path / "log"), "--robot", "r1", "--learner", "rls", "--set", "lam=0.99",
                          "--json", str(out_json)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "r1" in text and "r2" not in text.split("RMS error")[1]
    rep = json.loads(out_json.read_text())
    r1 = rep["robots"]["r1"]
    assert rep["mode"] == "counterfactual" and list(rep["robots"]) == ["r1"]
    assert r1["params"]["lam"] == 0.99 and r1["samples_replayed"] == 300
    for key in ("error_rms_uncompensated", "error_rms_live", "error_rms_replayed"):
        assert len(r1[key]) == 3 and all(np.isfinite(r1[key]))
    # the simulated robot has a gain of 0.8 and an offset: compensation must beat none
    assert np.mean(r1["late_error_rms_replayed"]) < np.mean(r1["late_error_rms_uncompensated"])


def test_replay_rejects_unknown_parameter(tmp_path, capsys):
    _record(tmp_path, steps=10, events=False)
    assert replay_mod.main([str(tmp_path / "log"), "--set", "lamda=0.9"]) == 2
    assert "lamda" in capsys.readouterr().err
    with pytest.raises(ConfigError):
        replay_mod.parse_sets(["no-equals-sign"])
    with pytest.raises(ConfigError, match="n_axes"):
        replay_mod.replay([tmp_path / "log"], settings={"n_axes": 2})


def test_replay_reads_a_log_without_footer(tmp_path, capsys):
    """A writer killed mid-file leaves no summary/footer and a torn chunk: replay recovers the
    complete chunks, says so, and the model equals the live one trained on what was recovered."""
    rec = McapRecorder(tmp_path / "log", flush_interval=0.02)
    sim = LiveSim(rec)
    sim.add("r1")
    for _ in range(10):  # in flush intervals, as a live server writes: each interval's samples follow its records
        sim.run(20, ["r1"])
        assert rec.drain()
    path = tmp_path / "log" / rec.position()["file"]
    data = path.read_bytes()
    rec.close()
    torn = tmp_path / "torn"
    torn.mkdir()
    (torn / path.name).write_bytes(data[: len(data) * 7 // 10])  # cut through a chunk
    res = replay_mod.replay([torn])
    rep = res.logs.reports[0]
    assert not rep.clean and rep.error
    rb = res.robots["r1"]
    assert 0 < rb.n < 200 and rb.exact
    # the recovered prefix equals a fresh model trained on exactly those samples
    check = LiveSim(McapRecorderStub())
    check.add("r1")
    check.run(rb.n, ["r1"])
    assert state_bytes(check.robots["r1"].comp) == state_bytes(rb.comp)
    assert replay_mod.main([str(torn)]) == 0
    assert "NOT closed cleanly" in capsys.readouterr().out


class McapRecorderStub:
    """Discards records (the check run needs only its model)."""

    def record(self, kind, robot, message, log_time_ns):
        pass


def test_replay_missing_path_is_an_error(tmp_path, capsys):
    assert replay_mod.main([str(tmp_path / "nope.mcap")]) == 2
    assert "nope.mcap" in capsys.readouterr().err


def test_logset_reads_files_in_order(tmp_path):
    rec = McapRecorder(tmp_path / "log", flush_interval=0.01, rotate_bytes=2000)
    sim = LiveSim(rec)
    sim.add("r1")
    for _ in range(10):  # each drain waits for a flush, after which the recorder checks the size
        sim.run(30, ["r1"])
        assert rec.drain()
    rec.close()
    logs = LogSet.of([tmp_path / "log"])
    assert len(logs.paths) >= 2, "rotation by size did not happen"
    ns = [r.message["n"] for r in logs.records(kinds={"sample"})]
    assert ns == list(range(1, 301))
    assert all(r.clean for r in logs.reports)
    res = replay_mod.replay([tmp_path / "log"])
    assert state_bytes(res.robots["r1"].comp) == state_bytes(sim.robots["r1"].comp)
