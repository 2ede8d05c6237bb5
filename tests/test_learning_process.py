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
