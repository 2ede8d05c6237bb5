"""Where things go in a recording: topics per robot and kind, and log file names.

    /robot/<id>/<kind>    kind ∈ predict_request, predict_reply, observe, sample, summary, event
    /server/events        server events (robot None): start, config, error, drop, snapshot, stop
    /batch/<kind>         batch messages as they were on the wire (robot None; their items name the
                          robots): kind ∈ predict_batch_request, predict_batch_reply, observe_batch

Log files are ``<prefix>-<UTC start, ms>-<session>-<index>.mcap``: sorting the names sorts the files
by the time they were opened, across restarts of the server, which is the order replay needs.
"""
from __future__ import annotations

import re
import time
from pathlib import Path
from typing import Iterable

from ffcomp.service.recording.errors import BadRecordError, LogNotFoundError

BATCH_KINDS: tuple[str, ...] = ("predict_batch_request", "predict_batch_reply", "observe_batch")
KINDS: tuple[str, ...] = ("predict_request", "predict_reply", "observe", "sample", "summary", "event", *BATCH_KINDS)
RECORD_SHAPES: frozenset[tuple[str, bool]] = frozenset(
    {(k, False) for k in KINDS if k not in BATCH_KINDS} | {(k, True) for k in ("event", *BATCH_KINDS)})
"""(kind, robot is None) of every record the recorder takes: per-robot kinds name a robot, batches
name none (their items do), events either (a robot's or the server's)"""
SERVER_EVENTS_TOPIC = "/server/events"
BATCH_TOPIC_HEAD = "/batch/"
LOG_SUFFIX = ".mcap"

_ROBOT_TOPIC = re.compile(r"/robot/(?P<robot>[A-Za-z0-9_-]{1,64})/(?P<kind>[a-z_]+)")


def topic_for(kind: str, robot: str | None) -> str:
    """The MCAP topic of one (robot, kind); robot None for server events and batch kinds only."""
    if (kind, robot is None) not in RECORD_SHAPES:
        raise BadRecordError(bad_record(kind, robot))
    if kind in BATCH_KINDS:
        return BATCH_TOPIC_HEAD + kind
    if robot is None:
        return SERVER_EVENTS_TOPIC
    return f"/robot/{robot}/{kind}"


def bad_record(kind: str, robot: str | None) -> str:
    """Why (kind, robot) is not a record (the message of the ValueError)."""
    if kind not in KINDS:
        return f"unknown record kind {kind!r}; known: {', '.join(KINDS)}"
    if robot is None:
        return f"kind {kind!r} needs a robot id (robot None: events and {', '.join(BATCH_KINDS)} only)"
    return f"kind {kind!r} is fleet-wide: robot must be None, got {robot!r}"


def parse_topic(topic: str) -> tuple[str, str | None] | None:
    """(kind, robot) of a topic written by the recorder, or None for a foreign topic."""
    if topic == SERVER_EVENTS_TOPIC:
        return "event", None
    if topic.startswith(BATCH_TOPIC_HEAD) and topic[len(BATCH_TOPIC_HEAD):] in BATCH_KINDS:
        return topic[len(BATCH_TOPIC_HEAD):], None
    m = _ROBOT_TOPIC.fullmatch(topic)
    if m is None or m["kind"] not in KINDS:
        return None
    return m["kind"], m["robot"]


def log_file_name(prefix: str, session: str, index: int, now_ns: int | None = None) -> str:
    ns = time.time_ns() if now_ns is None else now_ns
    stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime(ns // 1_000_000_000))
    return f"{prefix}-{stamp}.{(ns // 1_000_000) % 1000:03d}Z-{session}-{index:04d}{LOG_SUFFIX}"


def log_files(paths: Iterable[str | Path]) -> list[Path]:
    """Expand files and directories (their *.mcap, sorted by name = by start time), keeping the
    order of the arguments; a path that does not exist is a FileNotFoundError naming it."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            out.extend(sorted(q for q in p.glob(f"*{LOG_SUFFIX}") if q.is_file()))
        elif p.is_file():
            out.append(p)
        else:
            raise LogNotFoundError(f"no such log file or directory: {p}")
    return out
