"""Issue #16: messages an outsider can build from the schemas alone, sent to a real `ffcomp serve`.

Each one must get a clear error naming the problem (a reply, or an ErrorReply on an errors key
for puts), leave every model as it was, and leave the server serving every other endpoint.
"""
from __future__ import annotations

import json
import threading
import time
from typing import Any

import numpy as np
import pytest

from conftest import open_client
from ffcomp.schemas import codec
from ffcomp.schemas.checks import validate
from ffcomp.service.config import load_fleet
from ffcomp.service.robot import RobotSlot
from test_server import TIMEOUT, Raw, model_state, run_disturbed_loop


@pytest.fixture(scope="module")
def raw(server):
    s = open_client(server.port)
    try:
        yield Raw(s)
    finally:
        s.close()


class Errors:
    """Collects the ErrorReplies published on one key expression."""

    def __init__(self, session: Any, key: str) -> None:
        self.got: list[tuple[str, dict]] = []
        self._cond = threading.Condition()
        self._sub = session.declare_subscriber(key, self._on)
        time.sleep(0.2)  # the subscription must reach the server before the puts (no event for that)

    def _on(self, sample: Any) -> None:
        with self._cond:
            self.got.append((str(sample.key_expr), codec.decode_error_reply(sample.payload.to_bytes())))
            self._cond.notify_all()

    def wait(self, n: int, timeout: float = TIMEOUT) -> list[tuple[str, dict]]:
        with self._cond:
            assert self._cond.wait_for(lambda: len(self.got) >= n, timeout), self.got
            return list(self.got)

    def close(self) -> None:
        self._sub.undeclare()


def _fleet(raw: Raw) -> dict:
    ok, body, enc = raw.query("ffcomp/fleet")
    assert ok, body
    return codec.decode_json("fleet_listing", body)


# --------------------------------------------------------------------------- B1: huge finite values
def test_huge_finite_inputs_are_refused_and_stored_nowhere(raw) -> None:
    robot = "bat-huge"  # class "fast" (tests/data/fleets/test_fleet.toml): input bounds 2, 2, 10, 3, 3, 50
    run_disturbed_loop(raw, robot, 40, t0=0.0, gain=np.array([0.8, 0.8, 0.8]), offset=np.zeros(3))
    raw.wait_info(robot, lambda i: i["samples"] == 30)
    before = model_state(raw, robot)
    # a predict at t = 100 that a measurement at 100.1 would pair with (on the old code it did)
    raw.predict(robot, 100.0, 500, [0.5, 0.0, 0.0])
    for field, value in (("v_des", [1e200, 0.0, 0.0]), ("v_des", [0.0, 0.0, -1e154]), ("a_des", [0.0, 3001.0, 0.0])):
        req = {"v": 1, "t": 100.0, "seq": 501, "v_des": [0.1, 0.0, 0.0], field: value}
        ok, err = raw.predict_raw(robot, codec.encode(req))
        i = next(k for k, x in enumerate(value) if x)
        assert not ok and err["code"] == "bad_field" and f"{field}[{i}]" in err["message"], err
        assert "class fast" in err["message"] and err["seq"] == 501
    errors = Errors(raw.s, f"ffcomp/robot/{robot}/errors")
    try:
        raw.observe(robot, 100.1, [1e200, 0.0, 0.0], seq=500)
        raw.observe(robot, 100.1, [0.0, 2001.0, 0.0])
        got = errors.wait(2)
    finally:
        errors.close()
    assert [e["code"] for _, e in got] == ["bad_field", "bad_field"]
    assert "v_meas[0]" in got[0][1]["message"] and got[0][1]["seq"] == 500 and "v_meas[1]" in got[1][1]["message"]
    # nothing stored: the model is as it was, and fleet and info answer (they said "internal" before)
    after = raw.info(robot)
    assert {k: v for k, v in after.items() if k not in ("counters", "pairing", "recorder")} == before
    assert after["counters"]["paired"] == 30
    entry = {r["robot"]: r for r in _fleet(raw)["robots"]}[robot]
    assert entry["samples"] == 30 and all(np.isfinite(entry["error_rms"]))
    # within the limit (1000 x the bound) is still taken
    raw.observe(robot, 100.1, [1999.0, 0.0, 0.0], seq=500)
    raw.wait_info(robot, lambda i: i["samples"] == 31)
    assert _fleet(raw)


def test_an_overflowed_statistic_never_breaks_json_replies() -> None:
    """A model that holds an overflowed error statistic (rebuilt from a log written before inputs
    were bounded: the compensator itself takes any finite value) still lists and reports."""
    fleet = load_fleet(None)
    slot = RobotSlot("r-old", fleet.class_for("r-old"))
    state = np.array([0.5, 0.0, 0.0, 0.0, 0.0, 0.0])
    slot.working.learn(state, np.zeros(3), np.array([1e200, 0.0, 0.0]))
    assert np.isfinite(slot.working.error_rms[0])  # the compensator's own statistic no longer overflows
    slot.working._stats.err_ms[0] = np.inf  # as a model rebuilt by an older version could hold
    assert not np.isfinite(slot.working.error_rms[0])
    slot.n = 1
    slot.publish()
    entry = slot.fleet_entry()
    validate("fleet_listing", json.loads(codec.encode_json({"v": 1, "server": "s", "robots": [entry]})))
    info = slot.info_message()
    validate("admin_info", json.loads(codec.encode_json(info)))
    assert entry["error_rms"][0] == info["error_rms"][0] > 1e307
    validate("summary", json.loads(codec.encode_json(slot.summary_message())))


# --------------------------------------------------------------------------- B2, B3: through the server
def _deep(levels: int) -> list:
    v: list = [0.0]
    for _ in range(levels):
        v = [v]
    return v


@pytest.mark.parametrize("change, field", [
    ({"seq": 1e308}, "seq"), ({"seq": 2.0**64}, "seq"), ({"seq": 2**63}, "seq"),
    ({"v_des": _deep(1000)}, "v_des"), ({"a_des": [0.0, _deep(900), 0.0]}, "a_des[1]"),
])
def test_seq_beyond_int64_and_deep_nesting_are_bad_field(raw, change: dict, field: str) -> None:
    robot = "bat-wire"
    raw.predict(robot, 1.0, 1, [0.1, 0.0, 0.0])
    ok, err = raw.predict_raw(robot, codec.encode({"v": 1, "t": 2.0, "seq": 2, "v_des": [0.1, 0.0, 0.0], **change}))
    assert not ok and err["code"] == "bad_field" and f"field {field}" in err["message"], err
    assert raw.predict(robot, 3.0, 3, [0.1, 0.0, 0.0])["seq"] == 3  # still serving


# --------------------------------------------------------------------------- B4: replies on their own keys
def test_every_reply_goes_out_on_its_own_concrete_key(raw) -> None:
    """Replies used to carry the query's key: `get ffcomp/**` then held fleet and stats under one key
    and consolidation kept one of them at random."""
    robot = "bat-keys"
    raw.predict(robot, 1.0, 1, [0.1, 0.0, 0.0])
    for _ in range(3):
        replies = list(raw.s.get("ffcomp/**", timeout=TIMEOUT))
        ok_keys = sorted(str(r.ok.key_expr) for r in replies if r.ok is not None)
        assert "ffcomp/fleet" in ok_keys, ok_keys
        assert any(k.startswith("ffcomp/server/") and k.endswith("/stats") for k in ok_keys), ok_keys
        assert not any("*" in k for k in ok_keys), ok_keys
    # a predict asked on a wildcard answers on the robot's predict key; an admin op is never a wildcard
    req = codec.encode_predict_request(2.0, 2, [0.1, 0.0, 0.0])
    replies = list(raw.s.get(f"ffcomp/robot/{robot}/*", payload=req, timeout=TIMEOUT))
    ok = [r.ok for r in replies if r.ok is not None]
    assert [str(s.key_expr) for s in ok] == [f"ffcomp/robot/{robot}/predict"], replies
    assert codec.decode_predict_reply(ok[0].payload.to_bytes())["seq"] == 2
    errs = [codec.decode_error_reply(r.err.payload.to_bytes()) for r in replies if r.err is not None]
    assert [e["code"] for e in errs] == ["unknown_op"], errs
    for key in (f"ffcomp/robot/{robot}/admin/info", "ffcomp/batch/predict"):
        payload = None if "admin" in key else codec.encode_predict_batch_request([(robot, req)])
        replies = list(raw.s.get(key, payload=payload, timeout=TIMEOUT))
        assert [str(r.ok.key_expr) for r in replies] == [key]


# --------------------------------------------------------------------------- B5: a bad item of a batch alone
def test_a_bad_robot_id_in_an_observe_batch_is_refused_alone_and_reported(raw) -> None:
    good, other = "bat-b5-a", "bat-b5-b"
    for robot in (good, other):
        raw.predict(robot, 10.0, 1, [0.5, 0.0, 0.0])
    obs = codec.encode_observe(10.1, [0.4, 0.0, 0.0])
    glob = Errors(raw.s, "ffcomp/errors")
    mine = Errors(raw.s, f"ffcomp/robot/{other}/errors")
    try:
        raw.s.put("ffcomp/batch/observe", codec.encode_observe_batch([
            (good, obs), ("bad.id!", obs), (other, codec.encode({"v": 1, "t": 10.1, "v_meas": [0.4]})),
            ("x" * 65, obs)]))
        (key, err), = glob.wait(1)
        assert key == "ffcomp/errors" and err["code"] == "bad_robot_id", err
        assert "'bad.id!'" in err["message"] and "2 robot id(s)" in err["message"], err
        (key, err), = mine.wait(1)  # the good id with a bad item: on its own errors key
        assert key == f"ffcomp/robot/{other}/errors" and err["code"] == "bad_field" and "v_meas" in err["message"]
        # the good robot learned its measurement (the whole batch was dropped before)
        info = raw.wait_info(good, lambda i: i["samples"] == 1)
        assert info["counters"]["paired"] == 1 and info["error_rms"] == pytest.approx([0.1, 0.0, 0.0])
        # errors that name no robot at all now reach <prefix>/errors too
        raw.s.put("ffcomp/batch/observe", b"\x00not a batch")
        raw.s.put("ffcomp/robot/no.dots/observe", obs)
        got = glob.wait(3)
        # (two subscribers, two threads: in either order)
        assert sorted(e["code"] for _, e in got[1:]) == ["bad_payload", "bad_robot_id"], got
    finally:
        glob.close()
        mine.close()
    assert raw.info(other)["samples"] == 0


# --------------------------------------------------------------------------- B7: listing costs no learner work
def test_fleet_listing_joins_entries_kept_at_publication() -> None:
    """A listing called Learner.summary() per robot (LWPR walks every receptive field): ~0.4 s of
    GIL per query at 1000 robots (bench/fleet_listing.py). Now it joins what publication kept."""
    from ffcomp.service.server import Server

    server = Server(load_fleet(None), None, server_id="list-test")  # never started: no Zenoh needed
    rng = np.random.default_rng(3)
    for i in (2, 0, 1):
        slot, _ = server.fleet.get_or_create(f"r{i}")
        for _ in range(30):
            state = rng.uniform(-1, 1, 6)
            slot.working.learn(state, np.zeros(3), state[:3] * 0.8)
            slot.n += 1
        slot.publish()
    calls: list[str] = []
    for slot in server.fleet.slots():  # count summary() calls on the models a listing can reach
        for comp in (slot.published.comp, slot.working):
            real = comp.learner.summary
            comp.learner.summary = lambda real=real, r=slot.robot: calls.append(r) or real()
    full = validate("fleet_listing", json.loads(server.fleet_listing()))
    assert calls == []
    assert [r["robot"] for r in full["robots"]] == ["r0", "r1", "r2"] and full["total"] == 3
    assert all(r["samples"] == 30 and r["model_size"] > 0 for r in full["robots"])
    want = server.fleet.get("r1").published.comp.error_rms
    assert full["robots"][1]["error_rms"] == want
    page = validate("fleet_listing", json.loads(server.fleet_listing(1, 1)))
    assert page["robots"] == full["robots"][1:2] and (page["offset"], page["limit"], page["total"]) == (1, 1, 3)
    assert json.loads(server.fleet_listing(5, 10))["robots"] == []
    slot, _ = server.fleet.get_or_create("r00")  # a robot created after a listing is in the next one
    assert [r["robot"] for r in json.loads(server.fleet_listing())["robots"]] == ["r0", "r00", "r1", "r2"]


def test_fleet_pages_through_the_server(raw) -> None:
    for i in range(5):
        raw.predict(f"bat-page-{i}", 1.0, 1, [0.1, 0.0, 0.0])
    full = _fleet(raw)
    ids = [r["robot"] for r in full["robots"]]
    assert ids == sorted(ids) and full["total"] == len(ids) >= 5
    pages: list[str] = []
    for offset in range(0, len(ids) + 2, 2):
        ok, body, _ = raw.query(f"ffcomp/fleet?offset={offset};limit=2")
        listing = codec.decode_json("fleet_listing", body)
        assert ok and listing["offset"] == offset and listing["limit"] == 2
        pages += [r["robot"] for r in listing["robots"]]
    assert pages == ids
    for selector, name in (("limit=-1", "limit"), ("limit=x", "limit"), ("page=2", "page"), ("offset=1e3", "offset")):
        ok, body, enc = raw.query(f"ffcomp/fleet?{selector}")
        err = codec.decode_json("error_reply", body)
        assert not ok and enc.startswith("application/json") and err["code"] == "bad_field" and name in err["message"]


# --------------------------------------------------------------------------- one server per data directory
def _serve_briefly(*args: str, timeout: float = 60.0) -> tuple[int | None, str]:
    """Run `ffcomp serve ARGS` until it exits (at most ``timeout``; then it is killed by its PID and
    the code is None): (exit code, its output)."""
    import subprocess

    from conftest import REPO
    from ffcomp.service.process import ServerProcess

    srv = ServerProcess(args, cwd=REPO).start()
    try:
        assert srv.proc is not None
        code: int | None = srv.proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        srv.kill()
        code = None
    out = srv.log()
    srv.remove_log()
    return code, out


def test_a_second_server_on_the_same_data_directory_refuses_to_start(server_factory, tmp_path) -> None:
    from conftest import TEST_FLEET

    data = tmp_path / "data"
    first = server_factory("--fleet", str(TEST_FLEET), env={"FFCOMP_DATA": str(data)})
    code, err = _serve_briefly("--fleet", str(TEST_FLEET), "--data", str(data))
    assert code == 1, err[-2000:]
    assert f"{data / 'logs'} is in use by another ffcomp server (pid {first.pid})" in err, err
    assert first.alive()
    # only the log directory shared (--snapshot-dir elsewhere): refused as well
    code, err = _serve_briefly("--fleet", str(TEST_FLEET), "--record", str(data / "logs"),
                               "--snapshot-dir", str(tmp_path / "snaps"))
    assert code == 1 and "in use" in err, err[-2000:]
    # kill -9 leaves the lock file behind, not the lock: a new server starts at once on the same directory
    first.kill()
    third = server_factory("--fleet", str(TEST_FLEET), env={"FFCOMP_DATA": str(data)})
    assert third.alive() and (data / "logs" / ".ffcomp.lock").read_text().strip() == str(third.pid)
    assert third.stop() == 0


# --------------------------------------------------------------------------- admission of new robots
ADMIT_FLEET = """
[server]
max_robots = {max_robots}
evict_idle_s = {idle}
new_robots_per_s = {rate}
new_robots_burst = {burst}
publish_interval = 0.01
[classes.fast]
learner = "rls"
[classes.fast.settings]
min_samples = 5
[robots]
default = "fast"
admit = "{admit}"
[robots.patterns]
"real-*" = "fast"
"""


def _admit_fleet(max_robots: int = 4, idle: float = 30.0, rate: float = 0.0, burst: int = 100, admit: str = "any"):
    from ffcomp.service.config import parse_fleet

    return parse_fleet(ADMIT_FLEET.format(max_robots=max_robots, idle=idle, rate=rate, burst=burst, admit=admit))


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def _refused(fleet, robot: str) -> str:
    from ffcomp.schemas.errors import MessageError

    with pytest.raises(MessageError) as exc:
        fleet.get_or_create(robot)
    return exc.value.code + ": " + exc.value.message


def test_untrained_silent_robots_make_room_and_trained_ones_never_do() -> None:
    from ffcomp.service.robot import Fleet

    clock = Clock()
    fleet = Fleet(_admit_fleet(max_robots=3, idle=5.0), clock=clock)
    evicted: list[str] = []
    fleet.on_evict = lambda s: evicted.append(s.robot)
    trained, _ = fleet.get_or_create("real-1")
    trained.n = 1  # it paired a sample (the worker's count)
    for junk in ("junk-a", "junk-b"):
        fleet.get_or_create(junk)
    assert "server.max_robots" in _refused(fleet, "real-2")  # all in contact within evict_idle_s
    clock.t += 3.0
    fleet.get("junk-b").last_contact = clock.t  # junk-b still sends
    clock.t += 3.0  # junk-a silent 6 s, junk-b 3 s, real-1 6 s but trained
    slot, created = fleet.get_or_create("real-2")
    assert created and evicted == ["junk-a"] and fleet.evicted == 1
    assert sorted(s.robot for s in fleet.slots()) == ["junk-b", "real-1", "real-2"]
    clock.t += 10.0
    fleet.get("real-2").n = 3
    fleet.get_or_create("real-3")  # junk-b goes; the trained robots stay however silent
    assert evicted == ["junk-a", "junk-b"]
    assert "overloaded" in _refused(fleet, "real-4")
    assert sorted(s.robot for s in fleet.slots()) == ["real-1", "real-2", "real-3"]


def test_new_ids_are_rate_limited_and_listed_admission_refuses_unlisted_ids() -> None:
    from ffcomp.service.robot import Fleet

    clock = Clock()
    fleet = Fleet(_admit_fleet(max_robots=100, rate=2.0, burst=3), clock=clock)
    for i in range(3):
        fleet.get_or_create(f"r{i}")
    msg = _refused(fleet, "r3")
    assert msg.startswith("overloaded") and "server.new_robots_per_s = 2" in msg
    assert fleet.get_or_create("r0") == (fleet.get("r0"), False)  # known robots are not limited
    clock.t += 0.5
    assert fleet.get_or_create("r3")[1] and "new_robots_per_s" in _refused(fleet, "r4")
    listed = Fleet(_admit_fleet(admit="listed"), clock=clock)
    msg = _refused(listed, "junk-1")
    assert msg.startswith("bad_robot_id") and 'robots.admit is "listed"' in msg and len(listed) == 0
    assert listed.get_or_create("real-7")[1]


def test_junk_ids_cannot_keep_a_real_robot_out(server_factory, zsession, tmp_path) -> None:
    """A flood of made-up ids fills the server; once they are silent for evict_idle_s a real robot is
    admitted (before: "overloaded" until a restart), and it keeps learning."""
    fleet_file = tmp_path / "fleet.toml"
    fleet_file.write_text(ADMIT_FLEET.format(max_robots=5, idle=1.0, rate=0.0, burst=100, admit="any"))
    srv = server_factory("--fleet", str(fleet_file), "--no-record", "--no-snapshots")
    raw = Raw(zsession(srv.port))
    codes = []
    for i in range(20):
        ok, rep = raw.predict_raw(f"junk-{i}", codec.encode_predict_request(1.0, 1, [0.1, 0.0, 0.0]))
        codes.append("ok" if ok else rep["code"])
    assert codes == ["ok"] * 5 + ["overloaded"] * 15, codes
    ok, rep = raw.predict_raw("real-1", codec.encode_predict_request(1.0, 1, [0.1, 0.0, 0.0]))
    assert not ok and rep["code"] == "overloaded"  # the junk was in contact a moment ago
    deadline = time.monotonic() + 10.0
    while True:  # bounded: evict_idle_s is 1 s
        ok, rep = raw.predict_raw("real-1", codec.encode_predict_request(1.0, 1, [0.1, 0.0, 0.0]))
        if ok or time.monotonic() > deadline:
            break
        time.sleep(0.2)
    assert ok, rep
    run_disturbed_loop(raw, "real-1", 30, t0=10.0, gain=np.array([0.8, 0.8, 0.8]), offset=np.zeros(3))
    info = raw.wait_info("real-1", lambda i: i["samples"] == 20)
    assert info["compensating"] is True
    listing = _fleet(raw)
    assert listing["total"] == 5 and "real-1" in [r["robot"] for r in listing["robots"]]
    ok, body, _ = raw.query("ffcomp/server/*/stats")
    assert json.loads(body)["robots_evicted"] == 1


def test_admission_settings_are_checked() -> None:
    from ffcomp.service.config import parse_fleet
    from ffcomp.service.errors import ConfigError

    with pytest.raises(ConfigError, match=r"robots.admit: 'some' is not one of any, listed"):
        _admit_fleet(admit="some")
    with pytest.raises(ConfigError, match=r"server.new_robots_burst: must be an integer >= 1"):
        _admit_fleet(burst=0)
    with pytest.raises(ConfigError, match=r"server.evict_idle_s: must be a finite number >= 0"):
        parse_fleet('[server]\nevict_idle_s = -1\n[classes.a]\npreset = "ssl_omni"\n')
    assert _admit_fleet().server.new_robots_per_s == 0.0 and parse_fleet(
        '[classes.a]\npreset = "ssl_omni"\n').server.new_robots_per_s == 50.0


# --------------------------------------------------------------------------- memory per robot
def _lwpr_store_bytes(slot: RobotSlot) -> int:
    return slot.working.learner._data.nbytes + slot.published.comp.learner._data.nbytes


def test_lwpr_models_allocate_what_they_use() -> None:
    """The RF store started with 16 slots per output (157 KB for ssl_omni) and each published copy
    kept the doubled capacity: 314 KB per robot before it learned anything (bench/fleet_memory.py)."""
    from ffcomp.service.learners.lwpr import LWPR

    fleet = load_fleet(None)
    slot = RobotSlot("r-mem", fleet.class_for("r-mem"))
    assert _lwpr_store_bytes(slot) <= 40_000, _lwpr_store_bytes(slot)
    # a copy holds the RFs in use and the one free slot the kernel needs; learning on it matches the original
    rng = np.random.default_rng(5)
    lw = LWPR(2, 1, init_D=25.0)
    for _ in range(300):
        x = rng.uniform(-1, 1, 2)
        lw.update(x, [np.sin(3 * x[0]) * x[1]])
    used = int(lw.model_size)
    cp = lw.copy()
    assert used >= 4 and cp._data.shape[1] == used + 1 <= lw._data.shape[1]
    for _ in range(300):
        x = rng.uniform(-1.5, 1.5, 2)
        y = [np.cos(2 * x[1])]
        lw.update(x, y)
        cp.update(x, y)
    assert cp.model_size == lw.model_size > used
    probe = rng.uniform(-1.5, 1.5, (50, 2))
    assert [cp.predict(x).tolist() for x in probe] == [lw.predict(x).tolist() for x in probe]
    assert codec.encode(cp.get_state()) == codec.encode(lw.get_state())
