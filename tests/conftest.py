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
      ``FFCOMP_DATA`` set to a fresh temporary directory (``.data_dir``; override through env),
      and waits (bounded) until the server's liveliness token ``<prefix>/server/*`` is visible.
      Raises RuntimeError with the log tail if the server exits or does not come up in time.
      ``ServerProcess`` has ``.proc``, ``.port``, ``.prefix``, ``.log_path``, ``.log()`` and
      ``.stop(timeout=10.0) -> returncode`` (SIGTERM, then SIGKILL by PID after the timeout); it is
      also a context manager that stops on exit.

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
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Iterator

import pytest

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


class ServerProcess:
    """A running `ffcomp serve` subprocess."""

    def __init__(self, proc: subprocess.Popen, port: int, prefix: str, log_path: Path) -> None:
        self.proc = proc
        self.port = port
        self.prefix = prefix
        self.log_path = log_path
        self.data_dir: Path | None = None  # FFCOMP_DATA of the server (logs/, snapshots/)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout: float = 10.0) -> int:
        """SIGTERM, wait up to ``timeout``; then SIGKILL. Returns the exit code."""
        if self.proc.poll() is None:
            try:
                os.kill(self.proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                os.kill(self.proc.pid, signal.SIGKILL)
                self.proc.wait(timeout=10)
        return int(self.proc.returncode)

    def kill(self) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=10)

    def __enter__(self) -> "ServerProcess":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop()


def wait_for_server(port: int, prefix: str = "ffcomp", timeout: float = 60.0,
                    proc: subprocess.Popen | None = None, log: Callable[[], str] = lambda: "") -> None:
    """Bounded wait until a liveliness token ``<prefix>/server/*`` is visible on ``port``."""
    deadline = time.monotonic() + timeout

    def check_alive() -> None:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"server exited with code {proc.returncode} before it was ready:\n{log()[-3000:]}")

    while not _port_open(port):
        check_alive()
        if time.monotonic() > deadline:
            raise RuntimeError(f"server did not listen on port {port} within {timeout} s:\n{log()[-3000:]}")
        time.sleep(0.05)
    session = open_client(port)
    try:
        while True:
            check_alive()
            if list(session.liveliness().get(f"{prefix}/server/*", timeout=0.5)):
                return
            if time.monotonic() > deadline:
                raise RuntimeError(f"no liveliness token {prefix}/server/* within {timeout} s:\n{log()[-3000:]}")
            time.sleep(0.05)
    finally:
        session.close()


def start_server(port: int | None = None, *extra_args: str, env: dict[str, str] | None = None,
                 prefix: str = "ffcomp", ready_timeout: float = 60.0) -> ServerProcess:
    """Launch `python -m ffcomp serve` on tcp/127.0.0.1:port and wait until it is ready."""
    port = free_port() if port is None else port
    args = [sys.executable, "-m", "ffcomp", "serve", "--listen", f"tcp/127.0.0.1:{port}"]
    if prefix != "ffcomp":
        args += ["--prefix", prefix]
    args += list(extra_args)
    full_env = dict(os.environ)
    full_env["PYTHONUNBUFFERED"] = "1"
    # Recordings and snapshots go to a fresh directory per server unless the caller chooses one.
    data_dir = Path(tempfile.mkdtemp(prefix=f"ffcomp-data-{port}-"))
    full_env["FFCOMP_DATA"] = str(data_dir)
    full_env.update(env or {})
    fd, log_name = tempfile.mkstemp(prefix=f"ffcomp-serve-{port}-", suffix=".log")
    log_path = Path(log_name)
    with os.fdopen(fd, "wb") as log_file:
        proc = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=log_file, stderr=subprocess.STDOUT,
                                env=full_env, cwd=str(REPO))
    server = ServerProcess(proc, port, prefix, log_path)
    server.data_dir = Path(full_env["FFCOMP_DATA"])
    try:
        wait_for_server(port, prefix, ready_timeout, proc, server.log)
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
