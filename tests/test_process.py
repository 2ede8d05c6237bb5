"""The one helper that runs a server in a subprocess (ffcomp.service.process): it waits until the
server's liveliness token is visible, reports a server that dies before serving with its output,
and ends a process by its PID in bounded time even when SIGTERM is ignored."""
from __future__ import annotations

import sys
import time

import pytest

from conftest import TEST_FLEET, open_client
from ffcomp.service.process import ServerNotReady, ServerProcess, serve


def test_serve_returns_a_server_that_answers_and_stops_cleanly(tmp_path) -> None:
    srv = serve(["--fleet", str(TEST_FLEET), "--data", str(tmp_path / "data"), "--server-id", "helper"],
                log_path=tmp_path / "server.log")
    try:
        assert srv.alive()
        s = open_client(srv.port)
        try:
            tokens = [str(r.ok.key_expr) for r in s.liveliness().get("ffcomp/server/*", timeout=2.0) if r.ok]
            fleet = [r for r in s.get("ffcomp/fleet", timeout=5.0) if r.ok is not None]
        finally:
            s.close()
        assert tokens == ["ffcomp/server/helper"] and len(fleet) == 1
    finally:
        assert srv.stop() == 0, srv.log_tail()
    assert not srv.alive()


def test_a_server_that_exits_before_serving_is_reported_with_its_output(tmp_path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[classes.x]\npreset = \"no_such_preset\"\n")
    start = time.monotonic()
    with pytest.raises(ServerNotReady, match="exited with code") as err:
        serve(["--fleet", str(bad), "--data", str(tmp_path / "data")], ready_timeout=60.0,
              log_path=tmp_path / "server.log")
    assert "no_such_preset" in str(err.value) and time.monotonic() - start < 60.0


def test_stop_kills_by_pid_when_sigterm_is_ignored() -> None:
    stubborn = ServerProcess(command=[sys.executable, "-c", "import signal, time\n"
                                      "signal.signal(signal.SIGTERM, signal.SIG_IGN)\nprint('up', flush=True)\n"
                                      "time.sleep(60)"], listen=False).start()
    deadline = time.monotonic() + 20.0
    while "up" not in stubborn.log():  # SIGTERM is ignored from here on
        assert time.monotonic() < deadline and stubborn.alive()
        time.sleep(0.02)
    start = time.monotonic()
    code = stubborn.stop(timeout=0.5)
    assert code == -9 and time.monotonic() - start < 10.0 and not stubborn.alive()
    stubborn.remove_log()
    assert not stubborn.log_path.exists()
