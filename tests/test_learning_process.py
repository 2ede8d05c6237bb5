"""The server's own tests again, with the learning worker in a process of its own (server.learning = "process").

Every test of tests/test_server.py runs here against a server whose fleet differs from the shared
test fleet in that one key: predicts, learning, pairing, admin ops, snapshots and malformed traffic
must behave the same whether learning runs in a thread or in a child process.
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterator

import pytest

from conftest import TEST_FLEET, start_server
from ffcomp.service.process import ServerProcess
from test_server import *  # noqa: F401,F403  (the tests themselves, collected again in this module)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    text = TEST_FLEET.read_text()
    assert "[server]\n" in text
    fleet = tmp_path_factory.mktemp("fleet") / "fleet.toml"
    fleet.write_text(text.replace("[server]\n", '[server]\nlearning = "process"\n', 1))
    srv = start_server(None, "--fleet", str(fleet))
    try:
        yield srv
    finally:
        code = srv.stop()
        assert code == 0, srv.log()[-3000:]


# --------------------------------------------------------------------------- the process itself
def _learning_stats(raw) -> dict:
    ok, body, _ = raw.query("ffcomp/server/*/stats")
    assert ok
    from ffcomp.schemas import codec

    return codec.decode_json(None, body)["learning"]


def _gone(pid: int, timeout: float) -> bool:
    """Bounded wait until process ``pid`` has ended (a zombie counts as ended: its parent reaps it)."""
    import os
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with open(f"/proc/{pid}/stat") as f:
                if f.read().rsplit(")", 1)[1].split()[0] == "Z":
                    return True
        except FileNotFoundError:
            return True
        time.sleep(0.05)
    return not os.path.exists(f"/proc/{pid}")


def test_a_log_recorded_with_a_learning_process_replays_exactly(server_factory) -> None:
    """The samples, summaries and admin events the child sends back are recorded by the server as a
    learning thread would have recorded them: replay rebuilds every model bit for bit."""
    import numpy as np

    from conftest import open_client
    from ffcomp.service import replay as replay_mod
    from ffcomp.service.recording.reader import LogSet
    from test_server import Raw, run_disturbed_loop

    srv = server_factory("--fleet", str(TEST_FLEET), "--learning", "process")
    raw = Raw(open_client(srv.port))
    try:
        assert _learning_stats(raw)["mode"] == "process"
        run_disturbed_loop(raw, "conv-lp", 300, t0=0.0, gain=np.array([0.7, 0.8, 0.6]), offset=np.array([0.1, 0, 0]))
        run_disturbed_loop(raw, "lp-ssl", 300, t0=0.0, gain=np.array([0.9, 0.9, 0.8]), offset=np.zeros(3))
        raw.wait_info("conv-lp", lambda i: i["samples"] == 290)
        ok, _ = raw.admin("conv-lp", "reset")  # applied by the child's worker, recorded with its n
        assert ok
        run_disturbed_loop(raw, "conv-lp", 100, t0=10.0, gain=np.array([0.7, 0.8, 0.6]), offset=np.zeros(3))
        raw.wait_info("conv-lp", lambda i: i["samples"] == 380)
        raw.wait_info("lp-ssl", lambda i: i["samples"] == 290)
        info = raw.info("conv-lp")
        assert info["counters"]["paired"] == 380 and info["counters"]["predicts"] == 400
    finally:
        raw.s.close()
    assert srv.stop() == 0, srv.log()[-3000:]
    logs = srv.data_dir / "logs"
    summaries = [r for r in LogSet.of([logs]).records() if r.kind == "summary" and r.topic == "/robot/conv-lp/summary"]
    assert summaries and max(r.message["counters"]["predicts"] for r in summaries) > 0  # the server's counters
    res = replay_mod.replay([logs])
    for robot, applied in (("conv-lp", 380), ("lp-ssl", 290)):
        rb = res.robots[robot]
        assert rb.exact and rb.missing == 0 and rb.applied == applied, (robot, rb)


def test_the_learning_process_ends_with_the_server(server_factory) -> None:
    """SIGTERM: the child finishes and exits with the server. SIGKILL of the server: the child sees its
    socket close and exits on its own (no orphan left learning)."""
    from conftest import open_client
    from test_server import Raw

    for how in ("term", "kill"):
        srv = server_factory("--fleet", str(TEST_FLEET), "--learning", "process")
        raw = Raw(open_client(srv.port))
        try:
            raw.predict("conv-end", 1.0, 1, [0.1, 0.0, 0.0])
            child = _learning_stats(raw)["pid"]
            assert isinstance(child, int) and not _gone(child, 0.0)
        finally:
            raw.s.close()
        if how == "term":
            assert srv.stop() == 0
        else:
            srv.kill()
        assert _gone(child, 10.0), how


def test_predicts_go_on_when_the_learning_process_dies(server_factory) -> None:
    """A learning process killed from outside: the server keeps answering from the models last
    published, says so in its stats, and refuses admin ops that need learning with an error reply."""
    import os
    import signal

    import numpy as np

    from conftest import open_client
    from test_server import Raw, run_disturbed_loop

    srv = server_factory("--fleet", str(TEST_FLEET), "--learning", "process")
    raw = Raw(open_client(srv.port))
    try:
        run_disturbed_loop(raw, "conv-dies", 200, t0=0.0, gain=np.array([0.7, 0.8, 0.6]), offset=np.zeros(3))
        raw.wait_info("conv-dies", lambda i: i["samples"] == 190)
        before = raw.predict("conv-dies", 100.0, 10_000, [0.5, 0.2, 0.3])
        stats = _learning_stats(raw)
        assert stats["alive"] is True
        os.kill(stats["pid"], signal.SIGKILL)
        assert _gone(stats["pid"], 10.0)
        import time

        deadline = time.monotonic() + 10.0
        while _learning_stats(raw)["alive"] and time.monotonic() < deadline:
            time.sleep(0.05)
        stats = _learning_stats(raw)
        assert stats["alive"] is False and "ended" in (stats["last_error"] or "")
        after = raw.predict("conv-dies", 100.0, 10_001, [0.5, 0.2, 0.3])
        assert after["delta_v"] == before["delta_v"] and after["model"] == before["model"]
        ok, err = raw.admin("conv-dies", "reset")
        assert not ok and err["code"] == "unavailable" and "learning process" in err["message"]
        raw.observe("conv-dies", 100.1, [0.5, 0.2, 0.3])  # taken and counted, never learned
        assert raw.info("conv-dies")["samples"] == 190
    finally:
        raw.s.close()
    assert srv.stop() == 0, srv.log()[-3000:]


# --------------------------------------------------------------------------- the two processes' contract
_FLEET = """
[server]
queue_size = 50000
publish_interval = 0.05
summary_interval = 0
[classes.ssl]
preset = "ssl_omni"
[classes.ssl.settings]
min_samples = 20
[robots]
default = "ssl"
"""


def _feed(lp, slot, k0: int, k1: int) -> None:
    import numpy as np

    rng = np.random.default_rng(k0)
    for k in range(k0, k1):
        lp.push_command(slot, (k * 0.01, k, np.concatenate([rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3)]),
                               (0.0, 0.0, 0.0)))
    for k in range(k0, k1):
        lp.push_observe(slot, {"v": 1, "t": k * 0.01 + 0.1, "v_meas": [0.1, 0.2, 0.3], "seq": k})


def _wait(pred, timeout: float) -> bool:
    import time

    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


def test_a_robot_removed_and_created_again_never_gets_its_old_model_back() -> None:
    """Work the child still had queued for a robot when it was removed (given up to another server,
    say) is learned on the old copy; what that copy publishes must not reach the robot created again."""
    import time

    import numpy as np

    from ffcomp.service.config import parse_fleet
    from ffcomp.service.learning_process import LearningProcess
    from ffcomp.service.robot import Fleet

    fleet = Fleet(parse_fleet(_FLEET))
    lp = LearningProcess(fleet=fleet, capacity=50_000, publish_interval=0.05, summary_interval=0.0)
    lp.start()
    try:
        slot, _ = fleet.get_or_create("r1")
        _feed(lp, slot, 0, 400)
        assert _wait(lambda: slot.serving.n == 400, 20.0), slot.serving.n
        _feed(lp, slot, 400, 1400)  # still queued in the child when r1 goes
        fleet.remove("r1")
        again, _ = fleet.get_or_create("r1")
        time.sleep(2.0)  # the old copy learns its queue and publishes meanwhile
        state = np.array([0.5, 0.2, 0.3, 0.0, 0.0, 0.0])
        assert again.serving.n == 0 and again.published.n == 0
        assert again.serving.predict_lists(state) == again.working.predict_lists(state)  # a fresh model's answer
        _feed(lp, again, 2000, 2100)  # and the new one learns and is served as usual
        assert _wait(lambda: again.serving.n == 100, 20.0), again.serving.n
    finally:
        lp.stop()


def test_a_dead_learning_process_queues_nothing_more() -> None:
    import os
    import signal

    from ffcomp.service.config import parse_fleet
    from ffcomp.service.learning_process import LearningProcess
    from ffcomp.service.robot import Fleet

    fleet = Fleet(parse_fleet(_FLEET))
    lp = LearningProcess(fleet=fleet, capacity=50_000, publish_interval=0.05, summary_interval=0.0)
    lp.start()
    try:
        slot, _ = fleet.get_or_create("r1")
        os.kill(lp.pid, signal.SIGKILL)
        assert _wait(lambda: not lp.alive, 10.0)
        for k in range(200):  # new robots (installs), their work, removals: none of it can go anywhere
            s, _ = fleet.get_or_create(f"n{k}")
            _feed(lp, s, 0, 5)
            fleet.remove(f"n{k}")
        assert len(lp._out) == 0 and slot.counters.dropped_by_predict == 0
        assert fleet.get("n0") is None and lp.dropped >= 200 * 10
    finally:
        lp.stop()


def test_a_stalled_learning_process_leaves_admin_answering(server_factory) -> None:
    """SIGSTOP on the child: info answers from the last pairing report, ops that need the child are
    refused as unavailable (never internal); SIGCONT: everything works again."""
    import os
    import signal
    import time

    import numpy as np

    from conftest import open_client
    from test_server import Raw, run_disturbed_loop

    srv = server_factory("--fleet", str(TEST_FLEET), "--learning", "process")
    raw = Raw(open_client(srv.port))
    child = None
    try:
        run_disturbed_loop(raw, "conv-stall", 100, t0=0.0, gain=np.array([0.7, 0.8, 0.6]), offset=np.zeros(3))
        info = raw.wait_info("conv-stall", lambda i: i["samples"] == 90)
        child = _learning_stats(raw)["pid"]
        os.kill(child, signal.SIGSTOP)
        t0 = time.monotonic()
        stalled = raw.info("conv-stall")
        assert time.monotonic() - t0 < 4.0 and stalled["pairing"] == info["pairing"]
        ok, err = raw.admin("conv-stall", "freeze")
        assert not ok and err["code"] == "unavailable" and "learning process" in err["message"], err
        os.kill(child, signal.SIGCONT)
        child = None
        ok, ack = raw.admin("conv-stall", "freeze")
        assert ok, ack
        assert raw.wait_info("conv-stall", lambda i: i["frozen"])["frozen"] is True
    finally:
        if child is not None:
            os.kill(child, signal.SIGCONT)
        raw.s.close()
    assert srv.stop() == 0, srv.log()[-3000:]


def test_the_live_view_and_the_log_get_the_samples_of_a_learning_process(tmp_path, monkeypatch) -> None:
    """`--foxglove` puts a live view in front of the recorder; the samples the child sends back go
    through it to the log too (the view reads them by field name)."""
    import conftest
    from ffcomp.service.recording.reader import LogSet
    from test_liveview import test_ffcomp_serve_streams_the_live_view_of_a_learning_robot as live_view_test

    monkeypatch.setattr(conftest, "LEARNING_UNDER_TEST", "process")
    live_view_test(tmp_path)
    samples = [r for r in LogSet.of([tmp_path / "data" / "logs"]).records() if r.kind == "sample"]
    assert len(samples) > 100


def test_background_nice_lowers_the_whole_learning_process(server_factory) -> None:
    import os
    import sys

    from conftest import open_client
    from test_server import Raw

    if not sys.platform.startswith("linux"):
        pytest.skip("nice values per process: Linux")
    srv = server_factory("--fleet", str(TEST_FLEET), "--learning", "process", "--background-nice", "5")
    raw = Raw(open_client(srv.port))
    try:
        child = _learning_stats(raw)["pid"]
        mine = os.getpriority(os.PRIO_PROCESS, srv.pid)
        threads = os.listdir(f"/proc/{child}/task")
        assert len(threads) >= 3  # its reader, the learning worker, its sender (and numba's)
        for tid in threads:  # every thread of it, started after the nice
            assert os.getpriority(os.PRIO_PROCESS, int(tid)) == min(19, mine + 5), tid
    finally:
        raw.s.close()
    assert srv.stop() == 0
