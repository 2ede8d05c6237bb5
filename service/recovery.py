"""Crash recovery: snapshots + the log written after them = every model as last recorded.

On start the server calls :func:`recover` with its snapshot and log directories. Each robot's
snapshot is restored, then the logged samples with n greater than the snapshot's position (and the
reset/freeze events among them) are applied in order, exactly as the live server applied them.
Robots with no snapshot are rebuilt from their ``config`` event and every sample since. The torn
tail of a file whose writer was killed is skipped (it holds at most one flush interval).

Cleanly closed log files that hold nothing after the snapshots (checked from their summary,
chunk index and, for robot events, a seeking read by topic and time) are not read at all, so a
restart after a clean stop costs the snapshots' size, not the log's.

The server must continue each robot's sample index from ``RecoveredRobot.n`` and record a
``config`` event with ``restored: true`` and that n, so a later recovery links the logs up.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ffcomp.service.compensator import Compensator
from ffcomp.service.recording.layout import log_files
from ffcomp.service.recording.reader import FileReport, covered_by
from ffcomp.service.replay import replay
from ffcomp.service.snapshots import SnapshotStore


@dataclass
class RecoveredRobot:
    robot: str
    comp: Compensator
    n: int
    """last sample index in the recovered model: the server continues from n + 1"""
    snapshot_n: int | None
    """position of the snapshot it started from (None: rebuilt from the log alone)"""
    replayed: int
    """logged samples applied on top of the snapshot"""
    exact: bool
    """False if samples were missing from the log (recorder drops) or events were out of order"""
    robot_class: str | None = None
    config: dict[str, Any] | None = None
    notes: list[str] = field(default_factory=list)


@dataclass
class Recovery:
    robots: dict[str, RecoveredRobot]
    files: list[FileReport]
    bad_snapshots: dict[str, str]
    seconds: float
    skipped_files: int = 0
    """cleanly closed log files whose every robot has a newer snapshot (not read)"""

    def summary(self) -> dict[str, Any]:
        return {
            "robots": len(self.robots),
            "from_snapshot": sum(1 for r in self.robots.values() if r.snapshot_n is not None),
            "samples_replayed": sum(r.replayed for r in self.robots.values()),
            "inexact": sorted(r.robot for r in self.robots.values() if not r.exact),
            "log_files": len(self.files),
            "log_files_skipped": self.skipped_files,
            "unclean_log_files": [f.path for f in self.files if not f.clean],
            "messages_read": sum(f.messages for f in self.files),
            "bad_snapshots": self.bad_snapshots,
            "seconds": round(self.seconds, 3),
        }


def recover(snapshot_dir: str | Path | None, log_dir: str | Path | None) -> Recovery:
    """Rebuild every model the snapshots and logs know of. Missing directories mean "nothing"."""
    t0 = time.perf_counter()
    snaps: dict = {}
    bad: dict[str, str] = {}
    if snapshot_dir is not None and Path(snapshot_dir).is_dir():
        snaps, bad = SnapshotStore(snapshot_dir).load_all()
    start: dict[str, tuple[Compensator, int, int]] = {}
    meta: dict[str, Any] = {}
    for rid, snap in snaps.items():
        try:
            start[rid] = (snap.compensator(), snap.n, snap.taken_ns)
            meta[rid] = snap
        except ValueError as exc:  # StateError: e.g. a learner format this version cannot read
            bad[str(snap.path)] = str(exc)
    paths = log_files([log_dir]) if log_dir is not None and Path(log_dir).is_dir() else []
    needed = [p for p in paths if not _covered(p, meta)]
    result = replay(needed, start=start)
    robots: dict[str, RecoveredRobot] = {}
    for rid, rb in result.robots.items():
        if rb.comp is None:
            continue
        snap = meta.get(rid)
        robots[rid] = RecoveredRobot(
            robot=rid,
            comp=rb.comp,
            n=rb.n,
            snapshot_n=snap.n if snap is not None and rb.lives == 0 else None,
            replayed=rb.applied,
            exact=rb.exact,
            robot_class=rb.robot_class or (snap.robot_class if snap else None),
            config=rb.config or (snap.config if snap else None),
            notes=list(rb.notes),
        )
    return Recovery(robots, list(result.logs.reports), bad, time.perf_counter() - t0, len(paths) - len(needed))


def _covered(path: Path, snaps: dict[str, Any]) -> bool:
    """Everything in this (cleanly closed) file is already in the snapshots: skip reading it."""
    return covered_by(path, {rid: snap.taken_ns for rid, snap in snaps.items()})
