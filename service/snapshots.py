"""Per-robot model snapshots on disk: versioned, checksummed, written atomically.

One file per robot, ``<dir>/<robot>.snapshot``::

    b"FFCSNAP1" | crc32 of the body (4 bytes, big-endian) | body (msgpack via schemas.codec)

body = {format, format_version, robot, class, config, written_ns, taken_ns,
        position: {n, file, log_time_ns}, compensator: Compensator.get_state()}

``position.n`` is the per-robot index of the last sample the model has learned (or seen while
frozen): recovery restores the snapshot and replays the logged samples with a larger n. A write
goes to a temporary file in the same directory, is fsynced, renamed over the old file
(``os.replace`` is atomic on POSIX) and the directory is fsynced, so a crash at any moment leaves
either the old or the new snapshot, never a torn one.
"""
from __future__ import annotations

import os
import struct
import threading
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from ffcomp.schemas import codec
from ffcomp.schemas.keys import is_robot_id
from ffcomp.service.compensator import Compensator
from ffcomp.service.errors import ConfigError, InputError, StateError

MAGIC = b"FFCSNAP1"
FORMAT = "ffcomp-snapshot"
FORMAT_VERSION = 1
SUFFIX = ".snapshot"
_HEADER = struct.Struct(">8sI")


@dataclass(frozen=True)
class Snapshot:
    robot: str
    compensator_state: dict[str, Any]
    n: int
    """per-robot index of the last sample included (0: none)"""
    log_file: str | None
    log_time_ns: int
    written_ns: int
    taken_ns: int
    """when the state was taken (log events older than this are in the snapshot)"""
    robot_class: str | None = None
    config: dict[str, Any] | None = None
    path: Path | None = None

    def compensator(self) -> Compensator:
        return Compensator.from_state(self.compensator_state)


class SnapshotStore:
    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.written = 0
        self.last_error: str | None = None

    def path_for(self, robot: str) -> Path:
        if not is_robot_id(robot):
            raise InputError(f"robot id {robot!r} is not valid for a snapshot file name")
        return self.directory / f"{robot}{SUFFIX}"

    # ---------------------------------------------------------------------------- write
    def write(
        self,
        robot: str,
        compensator_state: dict[str, Any],
        *,
        n: int,
        log_position: dict[str, Any] | None = None,
        robot_class: str | None = None,
        config: dict[str, Any] | None = None,
        taken_ns: int | None = None,
    ) -> Path:
        """Write one robot's snapshot atomically; returns its path. OSError propagates.

        ``taken_ns``: wall time (time.time_ns) when ``compensator_state`` was taken, under the
        same lock as ``n``; log events older than it are part of the snapshot."""
        pos = log_position or {}
        now = time.time_ns()
        body = codec.encode(
            {
                "format": FORMAT,
                "format_version": FORMAT_VERSION,
                "robot": robot,
                "class": robot_class,
                "config": config,
                "written_ns": now,
                "taken_ns": int(taken_ns if taken_ns is not None else now),
                "position": {"n": int(n), "file": pos.get("file"), "log_time_ns": int(pos.get("log_time_ns") or 0)},
                "compensator": compensator_state,
            }
        )
        final = self.path_for(robot)
        tmp = self.directory / f".{robot}{SUFFIX}.tmp-{os.getpid()}-{threading.get_ident()}"
        try:
            with open(tmp, "wb") as f:
                f.write(_HEADER.pack(MAGIC, zlib.crc32(body)))
                f.write(body)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, final)
            _fsync_dir(self.directory)
        except OSError as exc:
            self.last_error = f"snapshot of {robot} failed: {exc}"
            try:
                tmp.unlink()
            except OSError:
                pass
            raise
        self.written += 1
        return final

    # ---------------------------------------------------------------------------- read
    def load(self, robot: str) -> Snapshot | None:
        p = self.path_for(robot)
        return read_snapshot(p) if p.exists() else None

    def load_all(self) -> tuple[dict[str, Snapshot], dict[str, str]]:
        """All snapshots in the directory, and the files that could not be read (path → why).

        A bad file is reported, never fatal: the robot then starts from the log alone."""
        good: dict[str, Snapshot] = {}
        bad: dict[str, str] = {}
        for p in sorted(self.directory.glob(f"*{SUFFIX}")):
            try:
                snap = read_snapshot(p)
            except (StateError, OSError) as exc:
                bad[str(p)] = str(exc)
                continue
            good[snap.robot] = snap
        return good, bad


def read_snapshot(path: str | Path) -> Snapshot:
    """Read and check one snapshot file; StateError names what is wrong with it."""
    p = Path(path)
    raw = p.read_bytes()
    if len(raw) < _HEADER.size:
        raise StateError(f"{p}: too short for a snapshot ({len(raw)} bytes)")
    magic, crc = _HEADER.unpack_from(raw)
    if magic != MAGIC:
        raise StateError(f"{p}: not an ffcomp snapshot (magic {magic!r})")
    body = raw[_HEADER.size :]
    if zlib.crc32(body) != crc:
        raise StateError(f"{p}: checksum mismatch (corrupt file)")
    try:
        d = codec.unpack_large(body)
    except Exception as exc:  # noqa: BLE001 - the codec's own error type is not ours to know
        raise StateError(f"{p}: cannot decode: {exc}") from exc
    if not isinstance(d, dict) or d.get("format") != FORMAT:
        raise StateError(f"{p}: not an ffcomp snapshot body")
    if d.get("format_version") != FORMAT_VERSION:
        raise StateError(f"{p}: snapshot format_version {d.get('format_version')!r} unsupported (this reads {FORMAT_VERSION})")
    try:
        pos = d["position"]
        snap = Snapshot(
            robot=str(d["robot"]),
            compensator_state=d["compensator"],
            n=int(pos["n"]),
            log_file=pos.get("file"),
            log_time_ns=int(pos.get("log_time_ns") or 0),
            written_ns=int(d["written_ns"]),
            taken_ns=int(d.get("taken_ns", d["written_ns"])),
            robot_class=d.get("class"),
            config=d.get("config"),
            path=p,
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise StateError(f"{p}: missing or bad field: {exc}") from exc
    if not is_robot_id(snap.robot) or p.name != f"{snap.robot}{SUFFIX}":
        raise StateError(f"{p}: holds robot {snap.robot!r}, which does not match its file name")
    return snap


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # some platforms cannot open a directory; the rename is still atomic
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


class Periodic:
    """Calls ``fn`` every ``interval`` seconds on a daemon thread until stopped (periodic snapshots)."""

    def __init__(self, interval: float, fn: Callable[[], Any], name: str = "ffcomp-periodic") -> None:
        if not interval > 0:
            raise ConfigError(f"interval must be > 0 s, got {interval!r}")
        self.interval = float(interval)
        self._fn = fn
        self._stop = threading.Event()
        self.errors = 0
        self.last_error: str | None = None
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            try:
                self._fn()
            except Exception as exc:  # keep the schedule alive; the caller sees errors in stats
                self.errors += 1
                self.last_error = str(exc)

    def stop(self, timeout: float = 10.0) -> None:
        self._stop.set()
        self._thread.join(timeout)
