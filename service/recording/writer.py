"""The MCAP recorder: everything the server sees and does, on disk, without ever blocking it.

The producers (the server's threads) only queue what they record: ``record()`` appends the
message, its channel and its time to a deque (no lock, no encoding, no I/O); ``record_pair()`` does
it once for a request and its reply; ``record_samples()`` queues learning samples' values as they
are. One writer thread takes what is queued, encodes dicts with the schemas codec (msgpack; a
sample's values through records.encode_sample), takes wire payloads as they are, and logs each
to the current file (mcapfile.py: Foxglove's SDK frames, indexes and compresses). Every
``flush_interval`` the open chunk is written out, so a crashed process loses at most the last
interval. Files rotate by size and age: the next file is opened, then the old one closed.

When more than ``queue_size`` entries wait (disk too slow) or a write fails (disk full, I/O
error), messages are dropped and counted, never waited for; the first drop of a streak is reported
through ``on_event`` and, once writing works again, as a ``drop`` event in the log itself. After a
write error the broken file is abandoned (its complete chunks stay readable) and a new file is
tried every ``retry_interval``.
"""
from __future__ import annotations

import operator
import threading
import time
import uuid
from collections import deque
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable

from ffcomp import schemas
from ffcomp.schemas import codec
from ffcomp.service.recording.errors import BadRecordError, RecordingConfigError
from ffcomp.service.recording.layout import RECORD_SHAPES, bad_record, log_file_name, topic_for
from ffcomp.service.recording.mcapfile import McapFile, write_options
from ffcomp.service.recording.records import LearnedSample, encode_sample

MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "jsonschema"
# zstd level of the live log: level 1 compresses our chunks faster than the default 3, for
# slightly larger files
ZSTD_LEVEL = 1
DEFAULT_COMPRESSION = "zstd"
SLICE = 128  # records logged per step of the writer, which yields the GIL between steps (p99 of predict)
WAKE_AT = 1024  # queued records that wake the writer before the next flush (at high rates; each wake costs)
_U64_MAX = 2**64 - 1

EventSink = Callable[[dict[str, Any]], None]


class _Channel:
    """A (kind, robot) stream, with its id for the recorder's life."""

    __slots__ = ("id", "kind", "robot", "topic", "metadata")

    def __init__(self, cid: int, kind: str, robot: str | None) -> None:
        self.id, self.kind, self.robot = cid, kind, robot
        self.topic = topic_for(kind, robot)
        self.metadata = {"kind": kind} if robot is None else {"kind": kind, "robot": robot}


_Entry = tuple[_Channel, "bytes | dict[str, Any] | LearnedSample", Any]
"""One queued record: (channel, message, log time). The message: wire bytes, a record dict, or a
LearnedSample the writer thread turns into its record; the log time: an int from the server
(anything else is counted and skipped by the writer). A plain tuple, not a NamedTuple: the
producers build one or two per message on the server's hot threads, where a NamedTuple's
constructor costs several times a tuple's."""


@lru_cache(maxsize=None)
def _schema(kind: str) -> tuple[str, str, bytes]:
    """(name, encoding, exact JSON Schema file bytes) of a record kind's schema."""
    return schemas.schema_title(kind), SCHEMA_ENCODING, schemas.schema_bytes(kind)


def _log_time(t: Any) -> int | None:
    """``t`` as a log time (an int, numpy's too, in 0 .. 2**64 - 1), or None (a bool is no time)."""
    if type(t) is int:
        return t if 0 <= t <= _U64_MAX else None
    if isinstance(t, bool):
        return None
    try:
        t = operator.index(t)
    except TypeError:
        return None
    return t if 0 <= t <= _U64_MAX else None


class McapRecorder:
    """Implements the server's Recorder protocol (service/hooks.py) on MCAP files in ``directory``."""

    def __init__(
        self,
        directory: str | Path,
        *,
        flush_interval: float = 0.1,
        rotate_bytes: int = 256 * 2**20,
        rotate_seconds: float = 3600.0,
        queue_size: int = 100_000,
        chunk_size: int = 1024 * 1024,
        compression: str = DEFAULT_COMPRESSION,
        zstd_level: int = ZSTD_LEVEL,
        retry_interval: float = 1.0,
        fsync: bool = False,
        file_prefix: str = "ffcomp",
        server_id: str = "",
        on_event: EventSink | None = None,
    ) -> None:
        if not flush_interval > 0:
            raise RecordingConfigError(f"flush_interval must be > 0 s, got {flush_interval!r}")
        if queue_size < 1:
            raise RecordingConfigError(f"queue_size must be >= 1, got {queue_size!r}")
        if chunk_size < 1:
            raise RecordingConfigError(f"chunk_size must be >= 1 byte, got {chunk_size!r}")
        if rotate_bytes < 1 or not rotate_seconds > 0:
            raise RecordingConfigError(f"rotate_bytes and rotate_seconds must be > 0, got {rotate_bytes!r}, {rotate_seconds!r}")
        if not 1 <= zstd_level <= 22:
            raise RecordingConfigError(f"zstd_level must be 1..22, got {zstd_level!r}")
        self._options = write_options(compression, zstd_level if compression == "zstd" else 0, chunk_size)
        self.compression = compression
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.flush_interval = float(flush_interval)
        self.rotate_bytes = int(rotate_bytes)
        self.rotate_seconds = float(rotate_seconds)
        self.queue_size = int(queue_size)
        self.retry_interval = float(retry_interval)
        self.fsync = fsync
        self.file_prefix = file_prefix
        self.server_id = server_id
        self.session = uuid.uuid4().hex[:8]
        self._on_event = on_event

        # Producer side: deque.append/extend/popleft are atomic under the GIL; the length check
        # before them can overshoot queue_size by at most one call per producer thread.
        self._queue: deque[_Entry] = deque()
        # Channels: registered by the first producer that records one (under the lock), then read lock-free.
        self._lock = threading.Lock()
        self._channels: dict[tuple[str, str | None], _Channel] = {}
        self._drop_lock = threading.Lock()
        self._dropped_queue_full = 0
        self._dropping = False  # set on the first drop of a streak, cleared when it is reported
        self._closed = False

        # Writer-thread state (read by stats() without a lock: plain ints/strs, torn reads harmless).
        self._encode = codec.encoder()
        self._file: McapFile | None = None
        self._opened_at = 0.0
        self._next_open_try = 0.0
        self._written = 0  # handed to the OS (file flushed)
        self._pending = 0  # logged to the current file since its last successful flush
        self._encode_errors = 0
        self._dropped_io = 0
        self._write_errors = 0
        self._files = 0
        self._bytes_closed = 0
        self._last_error: str | None = None
        self._last_log_time_ns = 0
        self._reported_drops = 0
        self._next_drop_report = 0.0
        self._cpu_s = 0.0  # CPU time of the writer thread so far (what recording costs, besides record())

        self._stop = threading.Event()
        self._wake = threading.Event()  # WAKE_AT records queued, or drain()/close(): write now
        self._flush_now = False
        self._busy = False  # the writer holds records that are neither queued nor logged
        self._idle = threading.Event()
        self._thread = threading.Thread(target=self._run, name="ffcomp-recorder", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------------------ producer API
    def record(self, kind: str, robot: str | None, message: dict[str, Any] | bytes, log_time_ns: int) -> None:
        """Queue one message; never blocks. The recorder owns ``message`` from now on.

        ``message`` may also be the msgpack bytes of the message as they went over the wire (the
        server passes the request and reply payloads it already has: no second encoding). A bad
        kind/robot pair is a ValueError here; a message the codec cannot encode (or a log time
        that is not a uint64) is counted and skipped by the writer."""
        ch = self._channels.get((kind, robot)) or self._channel(kind, robot)
        q = self._queue
        if len(q) >= self.queue_size or self._closed:
            self._drop()
            return
        q.append((ch, message, log_time_ns))
        if len(q) >= WAKE_AT:
            self._wake.set()

    def record_pair(self, kinds: tuple[str, str], robot: str | None, request: bytes, reply: bytes,
                    log_time_ns: int) -> None:
        """record(kinds[0], robot, request, t) and record(kinds[1], robot, reply, t) in one call."""
        ch = self._channels.get((kinds[0], robot)) or self._channel(kinds[0], robot)
        ch2 = self._channels.get((kinds[1], robot)) or self._channel(kinds[1], robot)
        q = self._queue
        if len(q) + 1 >= self.queue_size or self._closed:
            self._drop(2)
            return
        q.extend(((ch, request, log_time_ns), (ch2, reply, log_time_ns)))  # atomic: the pair stays whole
        if len(q) >= WAKE_AT:
            self._wake.set()

    def record_samples(self, samples: list[LearnedSample], log_time_ns: int) -> None:
        """record("sample", robot, sample_record_of(values), log_time_ns) for each (robot, *values)
        of ``samples`` (LearnedSamples, or plain tuples of the same fields), encoded by the writer
        thread. The samples and their arrays must not change afterwards (the learning worker's are
        fresh per sample)."""
        if type(log_time_ns) is not int:
            raise BadRecordError(f"log_time_ns must be an int, got {type(log_time_ns).__name__}")
        if not samples:
            return
        q = self._queue
        if len(q) + len(samples) > self.queue_size or self._closed:
            self._drop(len(samples))
            return
        channels = self._channels
        entries: list[_Entry] = []
        for s in samples:  # every channel first: a bad robot id refuses the whole batch, queues none of it
            if not isinstance(s, tuple):
                raise BadRecordError(f"a sample is a tuple, got {type(s).__name__}")
            ch = channels.get(("sample", s[0])) or self._channel("sample", s[0])
            entries.append((ch, s, log_time_ns))
        q.extend(entries)  # atomic: nothing gets in between
        if len(q) >= WAKE_AT:
            self._wake.set()

    def stats(self) -> dict[str, Any]:
        f = self._file  # one read: the writer thread may close it meanwhile
        return {
            "written": self._written,
            "dropped": self._dropped_queue_full + self._dropped_io + self._encode_errors,
            "dropped_queue_full": self._dropped_queue_full,
            "dropped_io": self._dropped_io,
            "encode_errors": self._encode_errors,
            "write_errors": self._write_errors,
            "files": self._files,
            "current_file": str(f.path) if f is not None else None,
            "bytes": self._bytes_closed + (f.size if f is not None else 0),
            "queued": len(self._queue) + self._pending,
            "queue_size": self.queue_size,
            "flush_interval": self.flush_interval,
            "directory": str(self.directory),
            "last_error": self._last_error,
            "writer_cpu_s": round(self._cpu_s, 3),
        }

    def position(self) -> dict[str, Any]:
        """Where the log is now: the file being written and the newest log time handed to it."""
        f = self._file
        return {"file": f.path.name if f is not None else None, "log_time_ns": self._last_log_time_ns}

    def drain(self, timeout: float = 5.0) -> bool:
        """Wait until everything recorded so far is written and flushed (tests, snapshots, shutdown)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self._idle.clear()
            self._flush_now = True
            self._wake.set()
            if self._empty() and self._idle.wait(min(0.05, self.flush_interval)):
                if self._empty():
                    return True
            elif not self._thread.is_alive():
                return not self._queue
            else:
                self._idle.wait(0.01)
        return False

    def close(self) -> None:
        """Write what is queued, finish the file (summary + footer: a clean file), stop the thread."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=30.0)

    def __enter__(self) -> "McapRecorder":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------------------ producer side
    def _channel(self, kind: str, robot: str | None) -> _Channel:
        """The channel of (kind, robot), registered on first use; ValueError for a bad pair."""
        if (kind, robot is None) not in RECORD_SHAPES:
            raise BadRecordError(bad_record(kind, robot))
        with self._lock:
            ch = self._channels.get((kind, robot))
            if ch is None:
                ch = self._channels[(kind, robot)] = _Channel(len(self._channels) + 1, kind, robot)
            return ch

    def _drop(self, n: int = 1) -> None:
        with self._drop_lock:
            self._dropped_queue_full += n
            first = not self._dropping
            self._dropping = True
        self._wake.set()
        if first:
            self._emit({"event": "drop", "reason": "queue_full", "queue_size": self.queue_size})

    def _empty(self) -> bool:
        return not self._busy and not self._queue and self._pending == 0

    # ------------------------------------------------------------------------------ writer thread
    def _run(self) -> None:
        next_flush = time.monotonic() + self.flush_interval
        cpu0 = time.thread_time()
        while True:
            stopping = self._stop.is_set()
            now = time.monotonic()
            flush = now >= next_flush or stopping or self._flush_now
            self._busy = True
            try:
                self._step(flush, stopping, now)
            except Exception as exc:  # a bug here must not end recording for the server's life
                self._write_errors += 1
                self._last_error = f"recorder: {type(exc).__name__}: {exc}"
                self._dropping = True
            finally:
                self._busy = False
                self._cpu_s = time.thread_time() - cpu0
            if flush:
                next_flush = now + self.flush_interval
            if stopping and not self._queue:
                break
            if self._empty():
                self._idle.set()
            self._wake.wait(max(0.0, next_flush - time.monotonic()))  # the next flush, or WAKE_AT records
            self._wake.clear()
        try:
            self._close_file()
        finally:
            self._idle.set()

    def _step(self, flush: bool, stopping: bool, now: float) -> None:
        left = len(self._queue)  # what comes meanwhile waits for the next step: the flush comes first
        while left > 0:
            n = min(left, SLICE)
            self._log_queued(n)
            left -= n
            time.sleep(0)  # a predict waiting for the GIL gets it now, not after the switch interval
        if flush:
            self._flush_now = False
            self._flush()
            self._maybe_rotate(now)
            if stopping or (self._dropping and self._file is not None and now >= self._next_drop_report):
                self._next_drop_report = now + 1.0  # at most one drop event per second
                self._report_drops()

    def _log_queued(self, n: int) -> None:
        popleft, encode = self._queue.popleft, self._encode
        # the open file's loggers, read once: only this thread opens, fails or rotates files
        loggers = self._file.loggers if self._file is not None else {}
        for _ in range(n):
            ch, message, t = popleft()
            try:
                if type(message) is not bytes:
                    message = encode_sample(message, encode) if isinstance(message, tuple) else encode(message)
            except Exception as exc:  # a server bug: count it, go on
                self._encode_error(f"cannot encode {ch.kind} for {ch.robot}: {exc}")
                continue
            if type(t) is not int or not 0 <= t <= _U64_MAX:
                t = _log_time(t)
                if t is None:
                    self._encode_error(f"bad log time for {ch.kind} of {ch.robot}")
                    continue
            log = loggers.get(ch.id)
            if log is None:  # no file, or a channel new to it: the general path opens and declares
                self._log(ch, message, t)
                loggers = self._file.loggers if self._file is not None else {}
                continue
            try:  # the common case, inline: one call less per record
                log(message, t)
            except Exception as exc:  # the SDK refused it: the file is done for
                self._pending += 1
                self._fail(exc)
                loggers = {}
                continue
            self._pending += 1
            if t > self._last_log_time_ns:
                self._last_log_time_ns = t

    def _log(self, ch: _Channel, data: bytes, t: int) -> None:
        f = self._file
        if f is None:
            f = self._open()
            if f is None:
                self._dropped_io += 1
                return
        try:
            log = f.loggers.get(ch.id)
            if log is None:
                f.channel(ch.id, ch.topic, MESSAGE_ENCODING, _schema(ch.kind), ch.metadata)
                log = f.loggers[ch.id]
            log(data, t)
        except Exception as exc:  # the SDK refused it: the file is done for
            self._pending += 1
            self._fail(exc)
            return
        self._pending += 1
        if t > self._last_log_time_ns:
            self._last_log_time_ns = t

    def _encode_error(self, why: str) -> None:
        self._encode_errors += 1
        self._last_error = why
        self._dropping = True

    def _open(self) -> McapFile | None:
        now = time.monotonic()
        if now < self._next_open_try:
            return None
        self._files += 1
        path = self.directory / log_file_name(self.file_prefix, self.session, self._files)
        try:
            f = McapFile(path, self._options, {
                "format": "ffcomp-log", "format_version": "1", "session": self.session,
                "file_index": str(self._files), "server_id": self.server_id, "started_ns": str(time.time_ns()),
                "message_encoding": MESSAGE_ENCODING})
        except (OSError, RuntimeError) as exc:
            self._write_errors += 1
            self._last_error = f"cannot open {path}: {exc}"
            self._next_open_try = now + self.retry_interval
            self._emit({"event": "error", "reason": "write_error", "file": str(path), "error": str(exc)})
            return None
        self._file, self._opened_at = f, now
        return f

    def _flush(self) -> None:
        f = self._file
        if f is None or self._pending == 0:
            return
        try:
            f.flush(self.fsync)
        except (OSError, RuntimeError) as exc:
            self._fail(exc)
            return
        self._written += self._pending
        self._pending = 0

    def _fail(self, exc: Exception) -> None:
        """A write failed: what the file had not flushed is lost; abandon the file, retry later."""
        f = self._file
        self._write_errors += 1
        self._dropped_io += self._pending
        self._pending = 0
        self._last_error = f"write to {f.path if f else None} failed: {exc}"
        self._emit({"event": "error", "reason": "write_error", "file": str(f.path if f else None), "error": str(exc)})
        self._dropping = True
        self._file = None
        if f is not None:
            self._bytes_closed += f.size
            try:
                f.close()
            except Exception:  # closing writes the summary, which fails again; the file is gone anyway
                pass
        self._next_open_try = time.monotonic() + self.retry_interval

    def _maybe_rotate(self, now: float) -> None:
        old = self._file
        if old is None or (old.size < self.rotate_bytes and now - self._opened_at < self.rotate_seconds):
            return
        self._file = None
        self._open()  # the next file first, then the old one closed: nothing lost or doubled
        self._finish(old)

    def _close_file(self) -> None:
        f, self._file = self._file, None
        if f is not None:
            self._finish(f)

    def _finish(self, f: McapFile) -> None:
        """Summary and footer; everything logged to ``f`` is then written."""
        try:
            f.close()
            if self.fsync or self._stop.is_set():
                f.sync()
        except (OSError, RuntimeError) as exc:
            self._write_errors += 1
            self._dropped_io += self._pending
            self._last_error = f"closing {f.path} failed: {exc}"
            self._dropping = True
        else:
            self._written += self._pending
        self._pending = 0
        self._bytes_closed += f.size

    def _report_drops(self) -> None:
        """Writing works (again): put the drop count into the log so a reader sees the hole."""
        self._dropping = False  # first: a drop from now on sets it again
        total = self._dropped_queue_full + self._dropped_io + self._encode_errors
        new = total - self._reported_drops
        if new <= 0:
            return
        self._reported_drops = total
        event = {"v": 1, "event": "drop",
                 "message": f"recorder dropped {new} message(s): {self._last_error or 'queue full (disk too slow)'}",
                 "detail": {"source": "recorder", "dropped": new, "dropped_total": total,
                            "dropped_queue_full": self._dropped_queue_full, "dropped_io": self._dropped_io,
                            "encode_errors": self._encode_errors, "last_error": self._last_error}}
        # written past the queue limit on purpose: this one record says what the limit cost
        self._log(self._channel("event", None), self._encode(event), time.time_ns())
        self._flush()

    def _emit(self, event: dict[str, Any]) -> None:
        if self._on_event is None:
            return
        try:
            self._on_event(event)
        except Exception:  # a broken sink must not break recording or the caller's hot path
            pass
