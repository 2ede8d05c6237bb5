"""Recording, snapshots and recovery wired together for `ffcomp serve` (one object, few calls).

    ffcomp serve [--data DIR] [--record DIR | --no-record] [--flush-interval S] [--rotate-mb MB]
                 [--rotate-minutes MIN] [--snapshot-dir DIR | --no-snapshots] [--snapshot-interval S]
                 [--no-restore]

Defaults: everything goes under ``./ffcomp-data`` (or ``$FFCOMP_DATA``): MCAP logs in
``logs/``, snapshots in ``snapshots/``; recording is on, logs flush every 100 ms and rotate at
256 MiB or 60 min, snapshots are written every 60 s, on ``admin/snapshot`` and at shutdown, and a
start restores the snapshots and replays the logs written after them.

How `ffcomp serve` uses it (service/cli.py)::

    persist = Persistence.from_args(args, server_id)
    server = Server(..., recorder=persist.open_recorder(), snapshot_hook=persist.snapshot_hook)
    persist.attach(server)   # restore (before anything is recorded), hooks, periodic snapshots

and what the server records for an exact rebuild (service/rebuild.py): the robot's
``config`` event on creation (``on_robot_created``), every learned ``sample`` (worker), and
reset/freeze/unfreeze as robot events recorded by the worker with the exact sample index n.
At shutdown (``on_stop``, after the worker has published everything) the changed models are
snapshotted; the server then records "stop" and closes the recorder (file gets its footer).
A failed restore stops the server from starting: serving empty models would overwrite good
snapshots.
"""
from __future__ import annotations

import argparse
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

from ffcomp.service.compensator import Compensator
from ffcomp.service.errors import ConfigError, UnavailableError
from ffcomp.service.hooks import NullRecorder, Recorder
from ffcomp.service.recording.records import config_event, robot_event
from ffcomp.service.recording.mcapfile import COMPRESSIONS
from ffcomp.service.recording.writer import DEFAULT_COMPRESSION, McapRecorder
from ffcomp.service.recovery import recover
from ffcomp.service.snapshots import Periodic, SnapshotStore

log = logging.getLogger("ffcomp.persistence")

DEFAULT_DATA = "ffcomp-data"


def add_arguments(ap: argparse.ArgumentParser) -> None:
    g = ap.add_argument_group("recording and snapshots")
    g.add_argument("--data", metavar="DIR", default=os.environ.get("FFCOMP_DATA", DEFAULT_DATA),
                   help="base directory of logs/ and snapshots/ (default ./ffcomp-data or $FFCOMP_DATA)")
    g.add_argument("--record", metavar="DIR", help="write MCAP logs here (default DATA/logs)")
    g.add_argument("--no-record", action="store_true", help="do not record")
    g.add_argument("--flush-interval", type=float, default=0.1, metavar="S",
                   help="hand the log to the OS this often; a crash loses at most this much (default 0.1)")
    g.add_argument("--log-compression", choices=sorted(COMPRESSIONS), default=DEFAULT_COMPRESSION,
                   help=f"compression of the logs' chunks (default {DEFAULT_COMPRESSION})")
    g.add_argument("--rotate-mb", type=float, default=256.0, metavar="MB", help="start a new log file at this size (default 256)")
    g.add_argument("--rotate-minutes", type=float, default=60.0, metavar="MIN", help="... or at this age (default 60)")
    g.add_argument("--snapshot-dir", metavar="DIR", help="model snapshots here (default DATA/snapshots)")
    g.add_argument("--no-snapshots", action="store_true", help="never write snapshots (a restart then replays the whole log)")
    g.add_argument("--snapshot-interval", type=float, default=60.0, metavar="S",
                   help="write snapshots of changed models this often; 0 = only on request and at shutdown (default 60)")
    g.add_argument("--no-restore", action="store_true", help="start with empty models (ignore snapshots and logs)")


@dataclass(frozen=True)
class PersistenceOptions:
    log_dir: Path | None
    snapshot_dir: Path | None
    flush_interval: float = 0.1
    compression: str = DEFAULT_COMPRESSION
    rotate_bytes: int = 256 * 2**20
    rotate_seconds: float = 3600.0
    snapshot_interval: float = 60.0
    restore: bool = True

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> "PersistenceOptions":
        data = Path(args.data)
        if not args.flush_interval > 0:
            raise ConfigError(f"--flush-interval must be > 0, got {args.flush_interval}")
        if not args.rotate_mb > 0 or not args.rotate_minutes > 0:
            raise ConfigError("--rotate-mb and --rotate-minutes must be > 0")
        if args.snapshot_interval < 0:
            raise ConfigError(f"--snapshot-interval must be >= 0, got {args.snapshot_interval}")
        return cls(
            log_dir=None if args.no_record else Path(args.record) if args.record else data / "logs",
            snapshot_dir=None if args.no_snapshots else Path(args.snapshot_dir) if args.snapshot_dir else data / "snapshots",
            flush_interval=args.flush_interval,
            compression=args.log_compression,
            rotate_bytes=int(args.rotate_mb * 2**20),
            rotate_seconds=args.rotate_minutes * 60.0,
            snapshot_interval=args.snapshot_interval,
            restore=not args.no_restore,
        )


class Persistence:
    def __init__(self, opts: PersistenceOptions, server_id: str = "",
                 on_event: Callable[[dict[str, Any]], None] | None = None) -> None:
        self.opts = opts
        self.server_id = server_id
        self._on_event = on_event
        self.recorder: Recorder = NullRecorder()
        self.store = SnapshotStore(opts.snapshot_dir) if opts.snapshot_dir is not None else None
        self._periodic: Periodic | None = None
        self._snapshotted: dict[str, int] = {}  # robot -> published version last written
        self.snapshots_written = 0
        self.snapshot_errors = 0
        self.last_snapshot_error: str | None = None
        self.recovery: dict[str, Any] | None = None

    @classmethod
    def from_args(cls, args: argparse.Namespace, server_id: str = "", on_event=None) -> "Persistence":
        return cls(PersistenceOptions.from_args(args), server_id, on_event)

    # ------------------------------------------------------------------------ start
    def open_recorder(self) -> Recorder:
        """Create the recorder (its file is opened on the first message, after restore()).

        With --no-record this is the server's NullRecorder, so the server skips recording
        altogether; otherwise the MCAP recorder, whose stats() also reports snapshots and recovery
        (the server puts them in its stats reply)."""
        o = self.opts
        if o.log_dir is not None and isinstance(self.recorder, NullRecorder):
            self.recorder = _ReportingRecorder(McapRecorder(
                o.log_dir, flush_interval=o.flush_interval, compression=o.compression, rotate_bytes=o.rotate_bytes,
                rotate_seconds=o.rotate_seconds, server_id=self.server_id, on_event=self._on_recorder_event), self)
        return self.recorder

    def _on_recorder_event(self, event: dict[str, Any]) -> None:
        log.warning("recorder: %s", event)
        if self._on_event is not None:
            self._on_event(event)

    def restore(self, install: Callable[[str, Compensator, int], Any]) -> dict[str, Any]:
        """Recover the models (snapshots + logs) and install them; call before serving and before
        anything is recorded (the recovery reads the log directory)."""
        o = self.opts
        if not o.restore:
            self.recovery = {"robots": 0, "skipped": "--no-restore"}
            return self.recovery
        rec = recover(o.snapshot_dir, o.log_dir)
        for rid, r in sorted(rec.robots.items()):
            slot = install(rid, r.comp, r.n)
            self._record_config(slot, restored=True,
                                note={"snapshot_n": r.snapshot_n, "replayed": r.replayed, "exact": r.exact})
            if not r.exact:
                log.warning("robot %s recovered inexactly: %s", rid, "; ".join(r.notes) or "see the log")
        for path, why in rec.bad_snapshots.items():
            log.warning("snapshot %s not used: %s", path, why)
        self.recovery = rec.summary()
        self.recorder.record("event", None, {"v": 1, "event": "restore", "message":
                             f"restored {len(rec.robots)} robot(s)", "detail": self.recovery}, time.time_ns())
        log.info("recovery: %s", self.recovery)
        return self.recovery

    @property
    def snapshot_hook(self) -> Callable[[Any], dict[str, Any]] | None:
        """The server's SnapshotHook, or None when snapshots are off (admin snapshot → "unavailable")."""
        return self.snapshot if self.store is not None else None

    def attach(self, server: Any) -> dict[str, Any]:
        """Wire into a Server before it starts: restore its fleet, hook robot creation and
        shutdown, start periodic snapshots. Returns the recovery summary."""
        summary = self.restore(server.fleet.install)
        server.on_robot_created.append(self.robot_created)
        server.on_robot_adopted.append(self.robot_adopted)
        server.on_stop.append(self.on_stop)
        self.start_periodic(server.fleet.slots)
        return summary

    def start_periodic(self, slots: Callable[[], Iterable[Any]]) -> None:
        if self.store is not None and self.opts.snapshot_interval > 0:
            self._periodic = Periodic(self.opts.snapshot_interval, lambda: self.snapshot_all(slots(), changed_only=True),
                                      name="ffcomp-snapshots")

    # ------------------------------------------------------------------------ robot life
    def robot_created(self, slot: Any) -> None:
        self._record_config(slot, restored=False)

    def robot_adopted(self, slot: Any) -> None:
        """Taken over with another server's model (service/ownership.py): its log here starts at that n."""
        self._record_config(slot, restored=True, note={"adopted": True})

    def _record_config(self, slot: Any, *, restored: bool, note: dict[str, Any] | None = None) -> None:
        pub = slot.published
        msg = config_event(pub.n, robot_class=slot.cls.name, learner=pub.comp.learner.name,
                           params=pub.comp.learner.params, settings=pub.comp.settings.to_dict(),
                           tau=slot.cls.tau, tolerance=slot.cls.tolerance, restored=restored)
        if note:
            msg["detail"]["recovery"] = note
        self.recorder.record("event", slot.robot, msg, time.time_ns())

    # ------------------------------------------------------------------------ snapshots
    def snapshot(self, slot: Any) -> dict[str, Any]:
        """The server's SnapshotHook: write this robot's published model now (the server has just
        published it and records the "snapshot" event). OSError → the admin error reply."""
        if self.store is None:
            raise UnavailableError("snapshots are disabled on this server (--no-snapshots)")
        pub = slot.published
        try:
            path = self.store.write(slot.robot, pub.comp.get_state(), n=pub.n, taken_ns=pub.taken_ns,
                                    log_position=self._position(), robot_class=slot.cls.name,
                                    config=slot.cls.config_dict())
        except OSError as exc:
            self.snapshot_errors += 1
            self.last_snapshot_error = str(exc)
            raise
        self.snapshots_written += 1
        self._snapshotted[slot.robot] = pub.version
        return {"file": str(path), "n": pub.n}

    def snapshot_all(self, slots: Iterable[Any], *, changed_only: bool = False) -> dict[str, Any]:
        """Periodic and shutdown snapshots (robots whose published model changed since their last)."""
        done, failed = [], {}
        for slot in slots:
            if changed_only and self._snapshotted.get(slot.robot) == slot.published.version:
                continue
            try:
                detail = self.snapshot(slot)
                done.append(slot.robot)
                self.recorder.record("event", slot.robot, robot_event("snapshot", detail["n"], file=detail["file"]),
                                     time.time_ns())
            except Exception as exc:  # one robot's failure must not stop the others
                failed[slot.robot] = str(exc)
                self.recorder.record("event", slot.robot, robot_event("error", slot.published.n,
                                     message=f"snapshot failed: {exc}"), time.time_ns())
        if failed:
            log.warning("snapshots failed: %s", failed)
        return {"written": done, "failed": failed}

    def _position(self) -> dict[str, Any] | None:
        return self.recorder.position() if self.opts.log_dir is not None else None

    # ------------------------------------------------------------------------ reports, stop
    def stats(self) -> dict[str, Any]:
        return {"recording": self.opts.log_dir is not None, **self.recorder.stats()}

    def extra_stats(self) -> dict[str, Any]:
        return {
            "recovery": self.recovery,
            "snapshots": {
            "directory": str(self.opts.snapshot_dir) if self.opts.snapshot_dir else None,
            "interval": self.opts.snapshot_interval,
            "written": self.snapshots_written,
            "errors": self.snapshot_errors,
            "last_error": self.last_snapshot_error,
            },
        }

    def on_stop(self, server: Any) -> None:
        """Server.on_stop hook (learning has stopped and every model is published): the final
        snapshots. The server then records its "stop" event and closes the recorder."""
        if self._periodic is not None:
            self._periodic.stop()
        if self.store is not None:
            res = self.snapshot_all(server.fleet.slots(), changed_only=True)
            log.info("shutdown snapshots: %d written, %d failed", len(res["written"]), len(res["failed"]))


class _ReportingRecorder:
    """The MCAP recorder as the server sees it: the same record() (the bound method itself, no
    extra call on the hot path), and stats() that add the snapshot and recovery counters."""

    def __init__(self, inner: McapRecorder, persistence: Persistence) -> None:
        self.inner = inner
        self.record = inner.record
        self.record_pair = inner.record_pair
        self.record_samples = inner.record_samples
        self.position = inner.position
        self.drain = inner.drain
        self._persistence = persistence

    def stats(self) -> dict[str, Any]:
        return {**self.inner.stats(), **self._persistence.extra_stats()}

    def close(self) -> None:
        self.inner.close()
