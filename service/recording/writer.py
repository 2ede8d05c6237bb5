"""The MCAP recorder: everything the server sees and does, on disk, without ever blocking it.

``record()`` only appends to a bounded in-memory queue (a few hundred ns, no lock, no I/O). One
writer thread drains it: encodes each message with the schemas codec (msgpack), adds it to the
current MCAP file (one channel per robot and kind, a ``jsonschema`` schema per kind, zstd chunks),
and every ``flush_interval`` closes the open chunk and hands it to the OS, so a crashed process
loses at most the last interval. Files rotate by size and age.

When the queue is full (disk too slow) or a write fails (disk full, I/O error), messages are
dropped and counted, never waited for; the first drop of a streak is reported through
``on_event`` and, once writing works again, as a ``drop`` event in the log itself. After a write
error the broken file is abandoned (its complete chunks stay readable) and a new file is tried
every ``retry_interval``.
"""
from __future__ import annotations

import os
import threading
import time
import uuid
from collections import deque
from pathlib import Path
from typing import Any, Callable

from mcap.writer import CompressionType

from service.recording import codec_bridge
from service.recording.fastwriter import FastWriter
from service.recording.layout import RECORD_SHAPES, bad_record, log_file_name, topic_for

MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "jsonschema"
LIBRARY = "ffcomp-recorder"
WRITE_BATCH = 256  # records per FastWriter.add_messages_fast call
WRITE_SLICE = 64  # queued records that wake the writer before the next flush (see _run)
# zstd level of the live log: level 1 compresses our chunks ~30 % faster than mcap's default 3 for
# ~3 % larger files (measured on an SSL-load log: 116 against 158 µs per 44 KB chunk, ratio 3.28 against 3.38)
ZSTD_LEVEL = 1

EventSink = Callable[[dict[str, Any]], None]


class McapRecorder:
    """Implements the server's Recorder protocol (WIRE.md) on MCAP files in ``directory``."""

    def __init__(
        self,
        directory: str | Path,
        *,
        flush_interval: float = 0.1,
        rotate_bytes: int = 256 * 2**20,
        rotate_seconds: float = 3600.0,
        queue_size: int = 100_000,
        chunk_size: int = 64 * 1024,
        compression: str = "zstd",
        zstd_level: int = ZSTD_LEVEL,
        retry_interval: float = 1.0,
        fsync: bool = False,
        file_prefix: str = "ffcomp",
        server_id: str = "",
        on_event: EventSink | None = None,
    ) -> None:
        if not flush_interval > 0:
            raise ValueError(f"flush_interval must be > 0 s, got {flush_interval!r}")
        if queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size!r}")
        if rotate_bytes < 1 or not rotate_seconds > 0:
            raise ValueError(f"rotate_bytes and rotate_seconds must be > 0, got {rotate_bytes!r}, {rotate_seconds!r}")
        try:
            self._compression = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
        except KeyError:
            raise ValueError(f"compression must be zstd, lz4 or none, got {compression!r}") from None
        if not 1 <= zstd_level <= 22:
            raise ValueError(f"zstd_level must be 1..22, got {zstd_level!r}")
        self.zstd_level = int(zstd_level)
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.flush_interval = float(flush_interval)
        self.rotate_bytes = int(rotate_bytes)
        self.rotate_seconds = float(rotate_seconds)
        self.queue_size = int(queue_size)
        self.chunk_size = int(chunk_size)
        self.retry_interval = float(retry_interval)
        self.fsync = fsync
        self.file_prefix = file_prefix
        self.server_id = server_id
        self.session = uuid.uuid4().hex[:8]
        self._on_event = on_event
        self._shapes = RECORD_SHAPES

        # Producer side: deque.append/popleft are atomic under the GIL; the length check before the
        # append can overshoot queue_size by at most the number of producer threads.
        self._queue: deque[tuple[str, str | None, dict[str, Any], int]] = deque()
        self._dropped_queue_full = 0
        self._dropping = False  # set by producers on the first drop, cleared by the writer

        # Writer-thread state (read by stats() without a lock: plain ints/strs, torn reads harmless).
        self._written = 0  # handed to the OS (file flushed)
        self._pending = 0  # added to the current file since its last successful flush
        self._dropped_io = 0
        self._encode_errors = 0
        self._write_errors = 0
        self._files = 0
        self._bytes_closed = 0  # bytes of files already closed
        self._current: Path | None = None
        self._last_error: str | None = None
        self._last_log_time_ns = 0
        self._reported_drops = 0
        self._next_drop_report = 0.0
        self._cpu_s = 0.0  # CPU time of the writer thread so far (what recording costs, besides record())

        self._file: Any = None
        self._writer: FastWriter | None = None
        self._encode = codec_bridge.record_encoder()  # used by the writer thread only
        self._opened_at = 0.0
        self._channels: dict[tuple[str, str | None], list[int]] = {}
        self._schemas: dict[str, int] = {}
        self._next_open_try = 0.0

        self._stop = threading.Event()
        self._wake = threading.Event()  # drain() and close(): write and flush now
        self._flush_now = False
        self._idle = threading.Event()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="ffcomp-recorder", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------------------ producer API
    def record(self, kind: str, robot: str | None, message: dict[str, Any] | bytes, log_time_ns: int) -> None:
        """Enqueue one message; never blocks. The recorder owns ``message`` from now on.

        ``message`` may also be the msgpack bytes of the message as they went over the wire
        (the server passes the request and reply payloads it already has: no second encoding)."""
        if (kind, robot is None) not in self._shapes:
            raise ValueError(bad_record(kind, robot))
        q = self._queue
        if len(q) >= self.queue_size or self._closed:
            self._dropped_queue_full += 1
            if not self._dropping:
                self._dropping = True
                self._emit({"event": "drop", "reason": "queue_full", "queue_size": self.queue_size})
            return
        q.append((kind, robot, message, log_time_ns))
        if len(q) % WRITE_SLICE == 0:
            self._wake.set()

    def stats(self) -> dict[str, Any]:
        size = self._current_size()
        return {
            "written": self._written,
            "dropped": self._dropped_queue_full + self._dropped_io + self._encode_errors,
            "dropped_queue_full": self._dropped_queue_full,
            "dropped_io": self._dropped_io,
            "encode_errors": self._encode_errors,
            "write_errors": self._write_errors,
            "files": self._files,
            "current_file": str(self._current) if self._current else None,
            "bytes": self._bytes_closed + size,
            "queued": len(self._queue),
            "queue_size": self.queue_size,
            "flush_interval": self.flush_interval,
            "directory": str(self.directory),
            "last_error": self._last_error,
            "writer_cpu_s": round(self._cpu_s, 3),
        }

    def position(self) -> dict[str, Any]:
        """Where the log is now: the file being written and the newest log time handed to it."""
        return {"file": self._current.name if self._current else None, "log_time_ns": self._last_log_time_ns}

    def drain(self, timeout: float = 5.0) -> bool:
        """Wait until everything queued so far is written and flushed (tests, snapshots, shutdown)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self._idle.clear()
            self._flush_now = True
            self._wake.set()
            if not self._queue and self._pending == 0 and self._idle.wait(min(0.05, self.flush_interval)):
                if not self._queue and self._pending == 0:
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

    # ------------------------------------------------------------------------------ writer thread
    def _run(self) -> None:
        next_flush = time.monotonic() + self.flush_interval
        cpu0 = time.thread_time()
        while True:
            self._cpu_s = time.thread_time() - cpu0
            stopping = self._stop.is_set()
            self._write_queued()
            now = time.monotonic()
            if now >= next_flush or stopping or self._flush_now:
                self._flush_now = False
                self._flush()
                next_flush = now + self.flush_interval
                self._maybe_rotate()
            if stopping and not self._queue:
                self._report_drops()  # the last streak, so that the file's drop events add up
                break
            if not self._queue:
                self._idle.set()
            # Sleep until the next flush, or until record() says WRITE_SLICE records are waiting.
            # Writing a whole interval at once held the GIL for ~1 ms bursts that predicts queued
            # behind (11 x 100 Hz, batched: p99 1.9-2.1 ms against 1.2-1.4 ms unrecorded); slices
            # of a few hundred µs do not (1.56-1.58 ms). The extra wake-ups cost at most a few % of
            # server CPU in our A/B runs, within their noise. Either way what is not flushed is in
            # memory: the crash exposure stays one flush interval.
            self._wake.wait(max(0.0, next_flush - time.monotonic()))
            self._wake.clear()
        self._finish_file()
        self._idle.set()

    def _write_queued(self) -> None:
        q = self._queue
        popleft = q.popleft
        encode = self._encode
        while q:
            w = self._writer
            if w is None:  # no file (first message, or after a write error): the slow path opens one
                self._write_one(*popleft())
                continue
            # The hot loop: _write_one inlined, counters kept in locals, the messages handed to the
            # writer in batches (one add_messages_fast call per batch: a third less CPU per record).
            channels = self._channels
            add = w.add_messages_fast
            batch: list[tuple[int, int, bytes, int]] = []
            n = 0
            last = self._last_log_time_ns
            try:
                while q:
                    kind, robot, message, t = popleft()
                    if type(message) is bytes:
                        data = message
                    else:
                        try:
                            data = encode(message)
                        except Exception as exc:  # a server bug: count it, go on
                            self._encode_errors += 1
                            self._last_error = f"cannot encode {kind} for {robot}: {exc}"
                            continue
                    n += 1
                    ch = channels.get((kind, robot))  # [channel id, last sequence] in this file
                    if ch is None:
                        add(batch)  # a new channel's record goes into the chunk after what came before
                        batch = []
                        ch = self._register(kind, robot)
                    ch[1] += 1
                    batch.append((ch[0], t, data, ch[1]))
                    if t > last:
                        last = t
                    if n % WRITE_BATCH == 0:
                        add(batch)
                        batch = []
                add(batch)
            except OSError as exc:
                self._pending += n
                self._last_log_time_ns = last
                self._fail(exc)
                continue
            self._pending += n
            self._last_log_time_ns = last
        if self._dropping and self._writer is not None and time.monotonic() >= self._next_drop_report:
            self._next_drop_report = time.monotonic() + 1.0  # at most one drop event per second
            self._report_drops()

    def _write_one(self, kind: str, robot: str | None, message: Any, log_time_ns: int) -> None:
        try:
            # bytes: the wire payload itself (msgpack the codec already checked or produced)
            data = message if type(message) is bytes else self._encode(message)
        except Exception as exc:  # a message the codec cannot encode is a server bug: count it, go on
            self._encode_errors += 1
            self._last_error = f"cannot encode {kind} for {robot}: {exc}"
            return
        if self._writer is None and not self._open():
            self._dropped_io += 1
            return
        try:
            ch = self._channels.get((kind, robot))  # [channel id, last sequence] in this file
            if ch is None:
                ch = self._register(kind, robot)
            ch[1] += 1
            self._writer.add_message_fast(ch[0], log_time_ns, data, ch[1])
            self._pending += 1
            if log_time_ns > self._last_log_time_ns:
                self._last_log_time_ns = log_time_ns
        except OSError as exc:
            self._pending += 1
            self._fail(exc)

    def _register(self, kind: str, robot: str | None) -> list[int]:
        assert self._writer is not None
        sid = self._schemas.get(kind)
        if sid is None:
            name, schema = codec_bridge.schema_for(kind)
            sid = self._writer.register_schema(name=name, encoding=SCHEMA_ENCODING, data=schema)
            self._schemas[kind] = sid
        meta = {"kind": kind}
        if robot is not None:
            meta["robot"] = robot
        cid = self._writer.register_channel(topic=topic_for(kind, robot), message_encoding=MESSAGE_ENCODING,
                                            schema_id=sid, metadata=meta)
        ch = self._channels[(kind, robot)] = [cid, 0]
        return ch

    def _open(self) -> bool:
        now = time.monotonic()
        if now < self._next_open_try:
            return False
        self._files += 1
        path = self.directory / log_file_name(self.file_prefix, self.session, self._files)
        try:
            f = open(path, "wb")
            w = FastWriter(f, chunk_size=self.chunk_size, compression=self._compression, zstd_level=self.zstd_level)
            w.start(profile="", library=LIBRARY)
            w.add_metadata(
                "ffcomp",
                {
                    "format": "ffcomp-log",
                    "format_version": "1",
                    "session": self.session,
                    "file_index": str(self._files),
                    "server_id": self.server_id,
                    "started_ns": str(time.time_ns()),
                    "message_encoding": MESSAGE_ENCODING,
                },
            )
            w.flush()
        except OSError as exc:
            self._write_errors += 1
            self._last_error = f"cannot open {path}: {exc}"
            self._next_open_try = now + self.retry_interval
            self._emit({"event": "error", "reason": "write_error", "file": str(path), "error": str(exc)})
            try:
                f.close()  # type: ignore[possibly-undefined]
            except Exception:
                pass
            return False
        self._file, self._writer, self._current, self._opened_at = f, w, path, now
        self._channels, self._schemas = {}, {}
        return True

    def _flush(self) -> None:
        if self._writer is None or self._pending == 0:
            return
        try:
            self._writer.flush()
            if self.fsync:
                os.fsync(self._file.fileno())
        except OSError as exc:
            self._fail(exc)
            return
        self._written += self._pending
        self._pending = 0

    def _fail(self, exc: OSError) -> None:
        """A write failed: what the file had not flushed is lost; abandon the file, retry later."""
        self._write_errors += 1
        self._dropped_io += self._pending
        self._pending = 0
        self._last_error = f"write to {self._current} failed: {exc}"
        self._emit({"event": "error", "reason": "write_error", "file": str(self._current), "error": str(exc)})
        self._dropping = True
        self._abandon()
        self._next_open_try = time.monotonic() + self.retry_interval

    def _abandon(self) -> None:
        self._bytes_closed += self._current_size()
        try:
            self._file.close()
        except Exception:  # closing flushes a buffer that may fail again; the file is gone anyway
            pass
        self._file = self._writer = self._current = None

    def _maybe_rotate(self) -> None:
        if self._writer is None:
            return
        if self._current_size() >= self.rotate_bytes or time.monotonic() - self._opened_at >= self.rotate_seconds:
            self._finish_file()

    def _finish_file(self) -> None:
        if self._writer is None:
            return
        try:
            self._writer.finish()  # closes the open chunk, writes summary + footer
            self._file.flush()
            if self.fsync or self._stop.is_set():
                os.fsync(self._file.fileno())
            self._written += self._pending
            self._pending = 0
            self._bytes_closed += self._current_size()
            self._file.close()
            self._file = self._writer = self._current = None
        except OSError as exc:
            self._fail(exc)

    def _current_size(self) -> int:
        f = self._file
        if f is None:
            return 0
        try:
            return f.tell()
        except (OSError, ValueError):
            return 0

    def _report_drops(self) -> None:
        """Writing works (again): put the drop count into the log so a reader sees the hole."""
        total = self._dropped_queue_full + self._dropped_io + self._encode_errors
        new = total - self._reported_drops
        self._dropping = False
        if new <= 0:
            return
        self._reported_drops = total
        event = codec_bridge.server_event(
            "drop",
            message=f"recorder dropped {new} message(s): {self._last_error or 'queue full (disk too slow)'}",
            detail={
                "source": "recorder",
                "dropped": new,
                "dropped_total": total,
                "dropped_queue_full": self._dropped_queue_full,
                "dropped_io": self._dropped_io,
                "encode_errors": self._encode_errors,
                "last_error": self._last_error,
            },
        )
        self._write_one("event", None, event, time.time_ns())

    def _emit(self, event: dict[str, Any]) -> None:
        if self._on_event is None:
            return
        try:
            self._on_event(event)
        except Exception:  # a broken sink must not break recording or the caller's hot path
            pass
