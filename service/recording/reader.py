"""Reading recordings back with the mcap package's public readers, crashed files included.

A file whose writer was killed has no summary and no footer, and ends in the chunk that was being
written (Foxglove's SDK leaves its length field unfilled: 0xFFFF..., which mcap's StreamReader
refuses with RecordLengthLimitExceeded). So every file is read linearly in file order, the order
the single writer thread wrote, with ``StreamReader``: every complete chunk is recovered, and the
torn tail ends the read with an error that is reported, not raised. Clean files are also probed
with the seeking reader (``make_reader``): a summary means the writer finished the file.
"""
from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
import struct
from typing import Any, Iterable, Iterator

import zstandard
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from ffcomp.schemas import codec
from ffcomp.service.recording.errors import LogFormatError
from ffcomp.service.recording.layout import log_files, parse_topic

# What a torn or corrupt tail raises inside the mcap package: McapErrors (EndOfFile,
# RecordLengthLimitExceeded, InvalidMagic), a CRC mismatch (a ValueError), a short read inside a
# record (struct.error), or zstandard's error for a cut frame.
_TAIL_ERRORS: tuple[type[BaseException], ...] = (McapError, ValueError, struct.error, EOFError, OSError,
                                                 zstandard.ZstdError)


@dataclass(frozen=True, slots=True)
class LogRecord:
    kind: str
    robot: str | None
    topic: str
    log_time_ns: int
    sequence: int
    message: Any
    file: str


@dataclass
class FileReport:
    """What one file yielded; filled in while it is read."""

    path: str
    size: int = 0
    clean: bool = False  # summary and footer present: the writer finished the file
    messages: int = 0
    undecodable: int = 0
    foreign: int = 0  # messages on topics the recorder does not write
    error: str | None = None  # why reading stopped early (the torn tail of a crashed writer)
    per_topic: Counter = field(default_factory=Counter)
    first_ns: int | None = None
    last_ns: int | None = None
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    schemas: dict[str, dict[str, Any]] = field(default_factory=dict)  # topic -> JSON schema
    encodings: dict[str, str] = field(default_factory=dict)  # topic -> message encoding

    def as_dict(self) -> dict[str, Any]:
        return {
            "path": self.path,
            "size": self.size,
            "clean": self.clean,
            "messages": self.messages,
            "undecodable": self.undecodable,
            "foreign": self.foreign,
            "error": self.error,
            "per_topic": dict(sorted(self.per_topic.items())),
            "first_ns": self.first_ns,
            "last_ns": self.last_ns,
        }


def _has_summary(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            return make_reader(f).get_summary() is not None
    except _TAIL_ERRORS:
        return False


STATE_EVENTS = frozenset({"config", "reset", "freeze", "unfreeze"})  # events that change a rebuild
REPORT_KINDS = frozenset({"summary"})  # records that report on a model and are never replayed


def covered_by(path: str | Path, taken_ns: dict[str, int]) -> bool:
    """True if a cleanly closed file holds nothing a rebuild needs after snapshots taken at
    ``taken_ns`` (robot → wall time ns): for every robot in it, no sample, request, reply or
    observation after its snapshot and no state-changing event after it (read through the
    seeking reader, by topic and time). Summary records say nothing a rebuild reads: a robot's
    summaries after its snapshot (the worker writes them every summary interval) do not count.
    Files without a summary (a crashed writer) are never covered."""
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is None or not summary.chunk_indexes:
                return False
            topics: dict[str, list[str]] = {}  # robot -> its topics in this file
            for ch in summary.channels.values():
                parsed = parse_topic(ch.topic)
                if parsed is None or parsed[1] is None or parsed[0] in REPORT_KINDS:
                    continue  # server events, reports and foreign topics say nothing about a model
                if parsed[1] not in taken_ns:
                    return False  # a robot without a snapshot needs every file
                topics.setdefault(parsed[1], []).append(ch.topic)
            for robot, names in topics.items():
                # the seeking reader opens only the chunks that reach past the snapshot
                for _schema, ch, msg in reader.iter_messages(topics=names, starting_at=taken_ns[robot],
                                                             log_time_order=False):
                    if not ch.topic.endswith("/event"):
                        return False
                    ev = _decode(msg.data, ch.message_encoding)
                    if not isinstance(ev, dict) or ev.get("event") in STATE_EVENTS:
                        return False
    except _TAIL_ERRORS:
        return False
    return True


def _decode(data: bytes, encoding: str) -> Any:
    if encoding == "msgpack":
        return codec.unpack(data)
    if encoding == "json":
        return json.loads(data)
    raise LogFormatError(f"unsupported message encoding {encoding!r}")


def read_file(
    path: str | Path,
    report: FileReport | None = None,
    *,
    decode: bool = True,
    kinds: frozenset[str] | set[str] | None = None,
) -> Iterator[LogRecord]:
    """Records of one file in the order they were written; problems go to ``report``.

    ``kinds`` limits what is decoded and yielded (the report still counts every message)."""
    p = Path(path)
    rep = report if report is not None else FileReport(str(p))
    rep.size = p.stat().st_size
    summary_ok = _has_summary(p)
    footer = False
    schemas: dict[int, Schema] = {}
    # channel id -> (kind, robot, topic, encoding), or None for a foreign topic
    channels: dict[int, tuple[str, str | None, str, str] | None] = {}
    path_s = str(p)
    per_topic = rep.per_topic
    first = last = None
    with open(p, "rb") as f:
        try:
            for record in StreamReader(f, validate_crcs=True).records:
                if type(record) is Message:
                    if record.channel_id not in channels:
                        raise McapError(f"message on unknown channel {record.channel_id}")
                    ch = channels[record.channel_id]
                    if ch is None:
                        rep.foreign += 1
                        continue
                    kind, robot, topic, encoding = ch
                    t = record.log_time
                    rep.messages += 1
                    per_topic[topic] += 1
                    if first is None or t < first:
                        first = t
                    if last is None or t > last:
                        last = t
                    if kinds is not None and kind not in kinds:
                        continue
                    try:
                        msg = _decode(record.data, encoding) if decode else record.data
                    except Exception:  # noqa: BLE001 - any codec failure means "cannot read this one"
                        rep.undecodable += 1
                        continue
                    yield LogRecord(kind, robot, topic, t, record.sequence, msg, path_s)
                elif isinstance(record, Channel):
                    parsed = parse_topic(record.topic)
                    channels[record.id] = None if parsed is None else (parsed[0], parsed[1], record.topic,
                                                                       record.message_encoding)
                    rep.encodings[record.topic] = record.message_encoding
                    sch = schemas.get(record.schema_id)
                    if sch is not None and sch.encoding == "jsonschema":
                        try:
                            rep.schemas[record.topic] = json.loads(sch.data)
                        except ValueError:
                            pass
                elif isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Metadata):
                    rep.metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Footer):
                    footer = True
        except _TAIL_ERRORS as exc:
            rep.error = f"{type(exc).__name__}: {exc}".rstrip(": ") or type(exc).__name__
        finally:  # also when the consumer stops early
            rep.first_ns, rep.last_ns = first, last
    rep.clean = summary_ok and footer and rep.error is None


@dataclass
class LogSet:
    """Several files read as one log, in order; ``reports`` has one entry per file."""

    paths: list[Path]
    reports: list[FileReport] = field(default_factory=list)

    @classmethod
    def of(cls, paths: Iterable[str | Path]) -> "LogSet":
        return cls(log_files(paths))

    def records(self, *, decode: bool = True, kinds: frozenset[str] | set[str] | None = None) -> Iterator[LogRecord]:
        self.reports = []
        for p in self.paths:
            rep = FileReport(str(p))
            self.reports.append(rep)
            yield from read_file(p, rep, decode=decode, kinds=kinds)

    def recovered_text(self) -> str:
        """One line per file: messages recovered and why a file ended early."""
        lines = []
        for r in self.reports:
            state = "clean" if r.clean else f"NOT closed cleanly ({r.error or 'no footer'})"
            lines.append(f"{r.path}: {r.messages} messages recovered, {state}")
        return "\n".join(lines)
