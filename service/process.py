"""A server in a subprocess: started, waited for until it serves, ended by its PID in bounded time.

The tests, the simulators (``ffcomp demo``, ``--via-server``) and the benchmarks all run ``ffcomp
serve`` this way:

    with ServerProcess(["--fleet", "f.toml", "--data", "d"]).start() as srv:
        srv.wait_ready(60.0)          # its liveliness token <prefix>/server/* is visible
        ...                          # srv.port, srv.endpoint, srv.pid, srv.log()

``ServerProcess(port=P, prefix=X).wait_ready()`` waits for a server started some other way.
``ServerProcess`` listens on ``tcp/127.0.0.1:<port>`` (a free port unless given; ``listen=False``
when the arguments choose the endpoint). ``command`` replaces ``python -m ffcomp serve`` for a
process that serves the same way (a wrapper that sets a resource limit first, the benchmarks'
echo). Output goes to ``log_path`` (a temporary file unless given; :meth:`remove_log`).
:meth:`stop` sends SIGTERM, then SIGKILL after its timeout.
"""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

from ffcomp.schemas import keys
from ffcomp.schemas.errors import FfcompError

SERVE = (sys.executable, "-m", "ffcomp", "serve")


def free_port() -> int:
    """A TCP port on 127.0.0.1 that the OS just handed out (closed again before returning)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def port_open(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


class ServerNotReady(FfcompError, RuntimeError):
    """The process exited or did not serve in time; the message ends with its output's tail."""


class ServerProcess:
    def __init__(self, args: Sequence[str] = (), *, port: int | None = None, prefix: str = keys.DEFAULT_PREFIX,
                 listen: bool = True, command: Sequence[str] = SERVE, env: Mapping[str, str] | None = None,
                 cwd: str | Path | None = None, log_path: str | Path | None = None) -> None:
        self.port = free_port() if port is None else port
        self.prefix = prefix
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.argv = [*command, *(["--listen", self.endpoint] if listen else []), *args]
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        self.cwd = cwd
        self._own_log = log_path is None
        self.log_path = Path(log_path) if log_path is not None else None
        self.proc: subprocess.Popen[bytes] | None = None  # None: not started (or started elsewhere)

    # ------------------------------------------------------------------ start, readiness
    def start(self) -> "ServerProcess":
        if self.log_path is None:
            fd, name = tempfile.mkstemp(prefix=f"ffcomp-serve-{self.port}-", suffix=".log")
            os.close(fd)
            self.log_path = Path(name)
        with open(self.log_path, "wb") as log_file:  # the child keeps its own descriptor
            self.proc = subprocess.Popen(self.argv, stdin=subprocess.DEVNULL, stdout=log_file,
                                         stderr=subprocess.STDOUT, env=self.env, cwd=self.cwd)
        return self

    @property
    def pid(self) -> int:
        assert self.proc is not None, "not started"
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def _check_alive(self) -> None:
        """Raises ServerNotReady if the process it started has exited (nothing for a server started elsewhere)."""
        if self.proc is not None and self.proc.poll() is not None:
            raise ServerNotReady(f"{' '.join(self.argv[:4])} exited with code {self.proc.returncode} before "
                                 f"it served:\n{self.log_tail()}")

    def wait_listening(self, timeout: float = 60.0) -> None:
        """Until the process accepts TCP on its port (a Zenoh client cannot open before that)."""
        deadline = time.monotonic() + timeout
        while not port_open(self.port):
            self._check_alive()
            if time.monotonic() > deadline:
                raise ServerNotReady(f"nothing listening on port {self.port} after {timeout} s:\n{self.log_tail()}")
            time.sleep(0.02)

    def wait_ready(self, timeout: float = 60.0, config: Any = None) -> None:
        """Until a liveliness token ``<prefix>/server/*`` is visible through a Zenoh session of its
        own (``config``: a zenoh.Config for it; default a peer connected to the port, no scouting)."""
        import zenoh

        from ffcomp.schemas import zconf

        deadline = time.monotonic() + timeout
        if config is None:
            self.wait_listening(timeout)
            config = zconf.client_config(connect=[self.endpoint])
        session = zenoh.open(config)
        try:
            while True:
                self._check_alive()
                if list(session.liveliness().get(keys.server_wildcard(self.prefix), timeout=0.5)):
                    return
                if time.monotonic() > deadline:
                    raise ServerNotReady(f"no liveliness token {keys.server_wildcard(self.prefix)} within "
                                         f"{timeout} s:\n{self.log_tail()}")
                time.sleep(0.05)
        finally:
            session.close()

    # ------------------------------------------------------------------ output, end
    def log(self) -> str:
        if self.log_path is None:
            return ""
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def log_tail(self, n: int = 3000) -> str:
        return self.log()[-n:]

    def stop(self, timeout: float = 10.0) -> int:
        """SIGTERM, then SIGKILL after ``timeout`` s; the exit code."""
        return self._end(signal.SIGTERM, timeout)

    def remove_log(self) -> None:
        """Delete the output file if it was a temporary one."""
        if self._own_log and self.log_path is not None:
            try:
                self.log_path.unlink()
            except OSError:
                pass

    def kill(self) -> int:
        """SIGKILL now (a crash, for the tests of recovery); the exit code."""
        return self._end(signal.SIGKILL, 10.0)

    def _end(self, sig: int, timeout: float) -> int:
        p = self.proc
        if p is None:
            return 0
        if p.poll() is None:
            try:
                os.kill(p.pid, sig)
            except ProcessLookupError:
                pass
            try:
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                os.kill(p.pid, signal.SIGKILL)
                p.wait(10.0)
        return int(p.returncode)

    def __enter__(self) -> "ServerProcess":
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def serve(args: Sequence[str] = (), *, ready_timeout: float = 60.0, **options: Any) -> ServerProcess:
    """A started ServerProcess that serves (or ServerNotReady, the process ended)."""
    srv = ServerProcess(args, **options).start()
    try:
        srv.wait_ready(ready_timeout)
    except BaseException:
        srv.stop(5.0)
        raise
    return srv
