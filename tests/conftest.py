"""Shared test helpers: free ports, hermetic Zenoh configs, and a real `ffcomp serve` subprocess.

Everything here keeps tests hermetic: sessions only on tcp/127.0.0.1:<free port>,
multicast and gossip scouting off, every wait bounded, processes ended by PID.

Helpers (plain functions, import them with ``from conftest import ...`` or use the fixtures):

* ``free_port() -> int``                      a TCP port on 127.0.0.1 that was free a moment ago
* ``client_zenoh_config(port) -> zenoh.Config`` peer mode, connect tcp/127.0.0.1:port, no listen,
                                               no scouting
* ``open_client(port) -> zenoh.Session``       ``zenoh.open(client_zenoh_config(port))``
* ``start_server(port, *extra_args, env=None, prefix="ffcomp", ready_timeout=60.0) -> ServerProcess``
      launches ``[sys.executable, "-m", "ffcomp", "serve", "--listen", f"tcp/127.0.0.1:{port}",
      *extra_args]`` (``--prefix`` is added when prefix is not the default), output to a log file,
      ``FFCOMP_DATA`` set to a fresh temporary directory (``.data_dir``; override through env;
      removed with the output file when the whole session passes),
      and waits (bounded) until the server's liveliness token ``<prefix>/server/*`` is visible.
      Raises ServerNotReady (a RuntimeError) with the log tail if the server exits or does not come
      up in time. ``ServerProcess`` is ffcomp.service.process.ServerProcess (``.proc``, ``.port``,
      ``.prefix``, ``.log_path``, ``.log()``, ``.stop(timeout=10.0) -> returncode``: SIGTERM, then
      SIGKILL by PID after the timeout; ``.kill()``; a context manager that stops on exit) plus
      ``.data_dir``.
* ``wait_for_server(port, prefix="ffcomp", timeout=60.0)`` the same wait for a server started
      another way.

Fixtures:

* ``server_factory``  function-scoped; ``server_factory(*extra_args, port=None, env=None, ...)``
                      starts a server (on a free port unless given) and stops every server it
                      started at teardown.
* ``server``          module-scoped: one server on the shared test fleet
                      (tests/data/fleets/test_fleet.toml) per test module; it must exit 0 on SIGTERM.
* ``zsession``        function-scoped factory ``zsession(port) -> zenoh.Session``; closes them all at
                      teardown.

Example::

    def test_fleet(server_factory, zsession):
        srv = server_factory("--fleet", str(fleet_toml))
        s = zsession(srv.port)
        replies = list(s.get("ffcomp/fleet", timeout=2.0))
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Iterator

import pytest

from ffcomp.service import process

REPO = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent
if str(TESTS) not in sys.path:  # `from conftest import start_server` works from any test module
    sys.path.insert(0, str(TESTS))


def free_port() -> int:
    """A TCP port on 127.0.0.1 that the OS just handed out (closed again before returning)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def client_zenoh_config(port: int) -> Any:
    import zenoh

    return zenoh.Config.from_json5(json.dumps({
        "mode": "peer",
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "listen": {"endpoints": []},
        "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
    }))


def open_client(port: int) -> Any:
    import zenoh

    return zenoh.open(client_zenoh_config(port))


def _port_open(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


def wait_listening(port: int, proc: subprocess.Popen, timeout: float = 60.0) -> None:
    """Until ``proc`` accepts TCP on 127.0.0.1:port (a Zenoh client cannot open before its router
    listens); fails if the process exits or the time runs out."""
    deadline = time.monotonic() + timeout
    while not _port_open(port):
        assert proc.poll() is None, f"process {proc.pid} exited with {proc.returncode}"
        assert time.monotonic() < deadline, f"nothing listening on port {port} after {timeout} s"
        time.sleep(0.02)


def stop_process(proc: subprocess.Popen, timeout: float = 15.0) -> int:
    """SIGTERM by PID, SIGKILL after ``timeout``; the return code."""
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(5)
    return proc.returncode


class ServerProcess(process.ServerProcess):
    """A running `ffcomp serve` subprocess (ffcomp.service.process) with its data directory."""

    data_dir: Path | None = None  # FFCOMP_DATA of the server (logs/, snapshots/)


_TEMPORARY: list[Path] = []
"""data directories and output files start_server made; removed when the session passes (a failed
one keeps them to look at)"""


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    if exitstatus == 0:
        for path in _TEMPORARY:
            if path.is_dir():
                shutil.rmtree(path, ignore_errors=True)
            else:
                path.unlink(missing_ok=True)


def wait_for_server(port: int, prefix: str = "ffcomp", timeout: float = 60.0) -> None:
    """Bounded wait until a liveliness token ``<prefix>/server/*`` is visible on ``port`` (for a
    server started some other way than start_server)."""
    process.ServerProcess(port=port, prefix=prefix).wait_ready(timeout)


LEARNING_UNDER_TEST = os.environ.get("FFCOMP_TEST_LEARNING", "")
"""``FFCOMP_TEST_LEARNING=process`` runs every server start_server launches with ``--learning process``
(the whole suite against a learning process; CI runs the shipped default, tests/test_learning_process.py
runs the server tests both ways)"""


def start_server(port: int | None = None, *extra_args: str, env: dict[str, str] | None = None,
                 prefix: str = "ffcomp", ready_timeout: float = 60.0) -> ServerProcess:
    """Launch `python -m ffcomp serve` on tcp/127.0.0.1:port and wait until it is ready."""
    port = free_port() if port is None else port
    args = ["--prefix", prefix] if prefix != "ffcomp" else []
    args += list(extra_args)
    if LEARNING_UNDER_TEST and "--learning" not in args and "--shards" not in args:
        args += ["--learning", LEARNING_UNDER_TEST]
    # Recordings and snapshots go to a fresh directory per server unless the caller chooses one.
    full_env = dict(env or {})
    if "FFCOMP_DATA" not in full_env:
        full_env["FFCOMP_DATA"] = tempfile.mkdtemp(prefix=f"ffcomp-data-{port}-")
        _TEMPORARY.append(Path(full_env["FFCOMP_DATA"]))
    server = ServerProcess(args, port=port, prefix=prefix, env=full_env, cwd=REPO)
    server.data_dir = Path(full_env["FFCOMP_DATA"])
    server.start()
    if server.log_path is not None:
        _TEMPORARY.append(server.log_path)
    try:
        server.wait_ready(ready_timeout)
    except BaseException:
        server.stop(timeout=5.0)
        raise
    return server


TEST_FLEET = Path(__file__).parent / "data" / "fleets" / "test_fleet.toml"


@pytest.fixture(scope="module")
def server() -> Iterator[ServerProcess]:
    srv = start_server(None, "--fleet", str(TEST_FLEET))
    try:
        yield srv
    finally:
        code = srv.stop()
        assert code == 0, srv.log()[-3000:]


@pytest.fixture
def server_factory() -> Iterator[Callable[..., ServerProcess]]:
    started: list[ServerProcess] = []

    def factory(*extra_args: str, port: int | None = None, env: dict[str, str] | None = None,
                prefix: str = "ffcomp", ready_timeout: float = 60.0) -> ServerProcess:
        srv = start_server(port, *extra_args, env=env, prefix=prefix, ready_timeout=ready_timeout)
        started.append(srv)
        return srv

    yield factory
    for srv in started:
        srv.stop()


@pytest.fixture
def zsession() -> Iterator[Callable[[int], Any]]:
    sessions: list[Any] = []

    def factory(port: int) -> Any:
        s = open_client(port)
        sessions.append(s)
        return s

    yield factory
    for s in sessions:
        s.close()
