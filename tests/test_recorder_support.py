"""A small in-process "live server" that learns and records like the real one (shared by the
recorder, replay, crash and log tests), plus tests of the record builders it uses."""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ffcomp import schemas
from ffcomp.schemas import codec
from ffcomp.service.compensator import Compensator, CompensatorSettings
from ffcomp.service.learners import make
from ffcomp.service.recording.records import LearnedSample, config_event, robot_event, sample_record

SETTINGS = {"n_axes": 3, "use_acc": True, "min_samples": 20, "input_bounds": 2.0, "output_bounds": 0.5}


@dataclass
class LiveRobot:
    robot: str
    comp: Compensator
    n: int = 0
    seq: int = 0
    t: float = 0.0
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(1))


class LiveSim:
    """Learns from a simulated omni robot (v_meas = v_cmd·0.8 − 0.05 + noise) and records every
    predict, observe, sample, summary and robot event exactly as the server is asked to (through
    record_pair and record_samples where the recorder has them, as the server does)."""

    def __init__(self, recorder: Any, learner: str = "rls", params: dict[str, Any] | None = None,
                 settings: dict[str, Any] | None = None) -> None:
        self.rec = recorder
        self.learner = learner
        self.params = params or {}
        self.settings = {**SETTINGS, **(settings or {})}
        self.robots: dict[str, LiveRobot] = {}
        self.sent = 0

    def add(self, robot: str, comp: Compensator | None = None, n: int = 0) -> LiveRobot:
        restored = comp is not None
        if comp is None:
            st = CompensatorSettings.from_dict(self.settings)
            comp = Compensator(make(self.learner, st.n_in, st.n_axes, **self.params), st)
        r = self.robots[robot] = LiveRobot(robot, comp, n=n, rng=np.random.default_rng(abs(hash(robot)) % 2**32))
        self._record("event", robot, config_event(
            n, robot_class="default", learner=comp.learner.name, params=comp.learner.params,
            settings=comp.settings.to_dict(), tau=0.1, tolerance=0.01, restored=restored))
        return r

    def _record(self, kind: str, robot: str | None, msg: dict[str, Any]) -> None:
        self.rec.record(kind, robot, msg, time.time_ns())
        self.sent += 1

    def step(self, robot: str) -> None:
        r = self.robots[robot]
        r.t += 0.01
        r.seq += 1
        v_des = np.array([np.sin(r.t), 0.5 * np.cos(0.7 * r.t), 0.3 * np.sin(1.3 * r.t)])
        a_des = np.array([np.cos(r.t), -0.35 * np.sin(0.7 * r.t), 0.39 * np.cos(1.3 * r.t)])
        req = codec.predict_request(r.t, r.seq, v_des, a_des)
        pred = r.comp.predict(v_des, a_des)
        reply = codec.predict_reply(
            r.seq, r.t, pred.delta_v, pred.v_cmd, pred.compensating, r.comp.learner_samples, 0, r.comp.frozen)
        if hasattr(self.rec, "record_pair"):  # the MCAP recorder: the calls the server makes
            self.rec.record_pair(("predict_request", "predict_reply"), robot, req, reply, time.time_ns())
            self.sent += 2
        else:
            self._record("predict_request", robot, req)
            self._record("predict_reply", robot, reply)
        v_meas = pred.v_cmd * 0.8 - 0.05 + r.rng.normal(0, 0.01, 3)
        self._record("observe", robot, codec.observe(r.t + 0.1, v_meas))
        res = r.comp.learn(pred.state, pred.delta_v, v_meas)
        r.n += 1
        if hasattr(self.rec, "record_samples"):  # as the server's learning worker records them
            self.rec.record_samples([LearnedSample(robot, r.n, r.t, r.t + 0.1, r.seq, pred.state, pred.delta_v, v_meas,
                                                   res.label, res.error, res.learned)], time.time_ns())
            self.sent += 1
        else:
            self._record("sample", robot, sample_record(
                r.n, t_cmd=r.t, t_meas=r.t + 0.1, seq=r.seq, state=pred.state, delta_v=pred.delta_v,
                v_meas=v_meas, label=res.label, error=res.error, learned=res.learned))

    def event(self, robot: str, name: str) -> None:
        r = self.robots[robot]
        getattr(r.comp, name)()
        self._record("event", robot, robot_event(name, r.n))

    def summary(self, robot: str) -> None:
        r = self.robots[robot]
        s = r.comp.summary()
        self._record("summary", robot, {
            "v": 1, "robot": robot, "samples": s["samples"], "updates": s["samples"], "model_size": 1,
            "frozen": s["frozen"], "error_rms": s["error_rms"],
            "counters": {"predicts": r.seq, "observes": r.seq, "paired": r.n, "unpaired": 0, "dropped": 0, "errors": 0},
        })

    def run(self, steps: int, robots: list[str]) -> None:
        for i in range(steps):
            for rid in robots:
                self.step(rid)


def state_bytes(comp: Compensator) -> bytes:
    """The model's full state as bytes: equal bytes = equal model, bit for bit."""
    return codec.encode(comp.get_state())


def test_records_match_their_schemas():
    import jsonschema

    sim_rec: list[tuple[str, str | None, dict]] = []

    class ListRecorder:
        def record(self, kind, robot, message, log_time_ns):
            sim_rec.append((kind, robot, message))

    sim = LiveSim(ListRecorder())
    sim.add("r1")
    sim.run(30, ["r1"])
    sim.event("r1", "freeze")
    sim.summary("r1")
    kinds = {k for k, _, _ in sim_rec}
    assert kinds == {"predict_request", "predict_reply", "observe", "sample", "summary", "event"}
    for kind, _, msg in sim_rec:
        jsonschema.validate(msg, schemas.json_schema(kind))


def test_sample_record_keeps_float64_exactly():
    x = np.array([0.1, 1 / 3, np.nextafter(1.0, 2.0)])
    rec = sample_record(1, t_cmd=0.0, t_meas=0.1, seq=0, state=x, delta_v=x, v_meas=x, label=x, error=x, learned=True)
    back = codec.unpack(codec.encode(rec))
    assert np.array_equal(np.asarray(back["state"]), x) and np.asarray(back["state"]).tobytes() == x.tobytes()
