"""One server per data directory: an exclusive, advisory ``flock`` on a lock file in it.

Two servers on the same logs/ or snapshots/ would interleave logs and overwrite each other's
snapshots, and each would replay the other's log at its next start. The lock belongs to the open
file description, so the kernel drops it when the process ends, however it ends (kill -9
included): a stale lock file never blocks a restart. The file is never deleted (deleting it
would let a third server lock a new file while the second still holds the old one).
"""
from __future__ import annotations

import errno
import fcntl
import os
from pathlib import Path

from ffcomp.schemas.errors import FfcompError

LOCK_NAME = ".ffcomp.lock"


class DirectoryInUse(FfcompError, OSError):
    """Another process holds the directory's lock; the message names the directory and its pid."""


class DirectoryLock:
    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory)
        self.path = self.directory / LOCK_NAME
        self._fd: int | None = None

    def acquire(self) -> "DirectoryLock":
        """Lock now or raise DirectoryInUse (never waits)."""
        self.directory.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            holder = _read(fd)
            os.close(fd)
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise DirectoryInUse(f"{self.directory} is in use by another ffcomp server"
                                     f"{f' (pid {holder})' if holder else ''}; give this one its own --data "
                                     f"directory, or stop the other first") from None
            raise
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the last descriptor drops the flock
            self._fd = None

    @property
    def held(self) -> bool:
        return self._fd is not None


def _read(fd: int) -> str:
    try:
        return os.pread(fd, 32, 0).decode(errors="replace").strip()
    except OSError:
        return ""
