"""The MCAP recorder: everything the server sees and does, on disk, without ever blocking it.

The producers (the server's threads) only queue what they record: ``record()`` appends the
message, its channel and its time to a deque (no lock, no encoding, no I/O); ``record_pair()`` does it once
for a request and its reply; ``record_samples()`` queues learning samples' values as they are.
One writer thread takes what is queued in slices and frames each slice in bulk: dict messages
are encoded with the schemas codec (msgpack), wire payloads are taken as they are, and a slice's
message records are framed in one compiled pass (_chunk_kernels.py); samples are encoded column
by column (framing.py). It keeps the open chunk in memory; a full chunk, and every
``flush_interval`` the open one, is compressed (zstd, outside the GIL) and written with its
message indexes to the current MCAP file (one channel per robot and kind, a ``jsonschema`` schema
per kind), and the file is flushed, so a crashed process loses at most the last interval. Files
rotate by size and age.

Why this split: the server's threads are busy with the network and the learners' kernels in
between, and there every Python operation costs several times what it costs in a hot loop. Built,
encoded and framed where it was learned, a sample cost the learning thread ~20 µs of CPU (measured
in the server at 11 robots x 100 Hz); queued as values and framed in bulk on the writer thread, the
whole recording costs the server about half what taking every record off a queue and encoding and
framing it one at a time on the writer thread did (``ffcomp bench service``, ``recording_overhead``).

When more than ``queue_size`` entries wait (records; a batch of samples counts one more for its
log time; disk too slow) or a write fails (disk full, I/O
error), messages are dropped and counted, never waited for; the first drop of a streak is reported
through ``on_event`` and, once writing works again, as a ``drop`` event in the log itself. After a
write error the broken file is abandoned (its complete chunks stay readable) and a new file is
tried every ``retry_interval``. Sequence numbers count per channel for the recorder's life, so a
reader sees the hole a lost chunk leaves.
"""
from __future__ import annotations

import io
import operator
import os
import threading
import time
import uuid
from collections import deque
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ffcomp.service.recording import codec_bridge
from ffcomp.service.recording.framing import frame_samples
from ffcomp.service.recording.layout import RECORD_SHAPES, bad_record, log_file_name, topic_for
from ffcomp.service.recording._chunk_kernels import MESSAGE_HEAD_SIZE, frame_messages, give_back_sequences, take_sequences
from ffcomp.service.recording.mcapfile import COMPRESSIONS, McapChunkFile
from ffcomp.service.recording.records import sample_record_of

MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "jsonschema"
LIBRARY = "ffcomp-recorder"
# zstd level of the live log: level 1 compresses our chunks ~30 % faster than mcap's default 3 for
# ~3 % larger files (measured on an SSL-load log: 116 against 158 µs per 44 KB chunk, ratio 3.28 against 3.38)
ZSTD_LEVEL = 1
SLICE = 128  # records framed per step of the writer, which yields the GIL between steps (p99 of predict)
SAMPLE_SLICE = 128  # samples framed per step: one call per flush at the SSL load (each call costs ~100 µs fixed)
WAKE_AT = 1024  # queued records that wake the writer before the next flush (at high rates; each wake costs)

EventSink = Callable[[dict[str, Any]], None]


_U64_MAX = 2**64 - 1


def _uint64(t: Any) -> int | None:
    """``t`` as a log time (an int, numpy's too, in 0 .. 2**64 - 1), or None (a bool is no time)."""
    if isinstance(t, bool):
        return None
    try:
        t = operator.index(t)
    except TypeError:
        return None
    return t if 0 <= t <= _U64_MAX else None


class _Channel:
    """A (kind, robot) stream: its channel id for the recorder's life (its last sequence is the
    writer's ``_sequences[id]``)."""

    __slots__ = ("id", "kind", "robot")

    def __init__(self, cid: int, kind: str, robot: str | None) -> None:
        self.id, self.kind, self.robot = cid, kind, robot


class _Chunk:
    """The open chunk: framed records (blobs), and per record its channel, log time and offset."""

    __slots__ = ("parts", "size", "cids", "times", "offsets", "count")

    def __init__(self) -> None:
        self.parts: list[bytes] = []
        self.size = 0
        self.cids: list[np.ndarray] = []
        self.times: list[np.ndarray] = []
        self.offsets: list[np.ndarray] = []
        self.count = 0

    def add(self, records: bytes, cids: np.ndarray, times: np.ndarray, offsets: np.ndarray) -> None:
        self.parts.append(records)
        self.cids.append(cids)
        self.times.append(times)
        self.offsets.append(offsets + np.uint64(self.size))
        self.size += len(records)
        self.count += len(cids)

    def index_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(channel ids, log times, offsets) of every record added, for McapChunkFile.add_chunk."""
        return np.concatenate(self.cids), np.concatenate(self.times), np.concatenate(self.offsets)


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
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1 byte, got {chunk_size!r}")
        if rotate_bytes < 1 or not rotate_seconds > 0:
            raise ValueError(f"rotate_bytes and rotate_seconds must be > 0, got {rotate_bytes!r}, {rotate_seconds!r}")
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression must be zstd, lz4 or none, got {compression!r}")
        if not 1 <= zstd_level <= 22:
            raise ValueError(f"zstd_level must be 1..22, got {zstd_level!r}")
        McapChunkFile(io.BytesIO(), compression=compression, zstd_level=zstd_level)  # lz4 installed? (ValueError)
        self.compression = compression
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

        # Producer side: deque.append/extend/popleft are atomic under the GIL; the length checks
        # before them can overshoot queue_size by at most one call per producer thread. A batch of
        # samples takes one entry more than it has samples (its log time), and counts so.
        self._queue: deque[tuple] = deque()  # (channel, message, log time)
        self._samples: deque[Any] = deque()  # a batch's log time, then its samples (tuples: framing.QueuedSample)
        # Channels: registered by the first producer that records one (under the lock), then read
        # lock-free; a channel's sequence is the writer thread's alone.
        self._lock = threading.Lock()
        self._channels: dict[tuple[str, str | None], _Channel] = {}
        self._sample_channels: dict[str, _Channel] = {}  # robot -> its "sample" channel
        self._by_id: list[_Channel] = []
        self._schema_ids: dict[str, int] = {}
        self._drop_lock = threading.Lock()
        self._dropped_queue_full = 0
        self._dropping = False  # set on the first drop of a streak, cleared when it is reported
        self._closed = False

        # Writer-thread state (read by stats() without a lock: plain ints/strs, torn reads harmless).
        self._chunk = _Chunk()
        self._sequences = np.zeros(0x10000, dtype=np.uint32)  # per channel id, its last sequence (MCAP: 32-bit)
        self._sample_time: Any = 0  # log time of the samples being taken off the queue
        self._encode = codec_bridge.record_encoder()
        self._written = 0  # handed to the OS (file flushed)
        self._pending = 0  # added to the current file since its last successful flush
        self._encode_errors = 0
        self._dropped_io = 0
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
        self._mcap: McapChunkFile | None = None
        self._opened_at = 0.0
        self._next_open_try = 0.0

        self._stop = threading.Event()
        self._wake = threading.Event()  # WAKE_AT records queued, or drain()/close(): write now
        self._flush_now = False
        self._busy = False  # the writer holds records that are neither queued nor in the open chunk
        self._idle = threading.Event()
        self._thread = threading.Thread(target=self._run, name="ffcomp-recorder", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------------------ producer API
    def record(self, kind: str, robot: str | None, message: dict[str, Any] | bytes, log_time_ns: int) -> None:
        """Queue one message; never blocks. The recorder owns ``message`` from now on.

        ``message`` may also be the msgpack bytes of the message as they went over the wire
        (the server passes the request and reply payloads it already has: no second encoding).
        A bad kind/robot pair is a ValueError here; a message the codec cannot encode (or a log
        time that is not a uint64) is counted and skipped by the writer."""
        ch = self._channels.get((kind, robot))
        if ch is None:
            ch = self._channel(kind, robot)
        q = self._queue
        if len(q) + len(self._samples) >= self.queue_size or self._closed:
            self._drop()
            return
        q.append((ch, message, log_time_ns))
        if len(q) >= WAKE_AT:
            self._wake.set()

    def record_pair(self, kinds: tuple[str, str], robot: str | None, request: bytes, reply: bytes,
                    log_time_ns: int) -> None:
        """record(kinds[0], robot, request, t) and record(kinds[1], robot, reply, t) in one call."""
        ch = self._channels.get((kinds[0], robot))
        ch2 = self._channels.get((kinds[1], robot))
        if ch is None or ch2 is None:
            ch, ch2 = self._channel(kinds[0], robot), self._channel(kinds[1], robot)
        q = self._queue
        if len(q) + len(self._samples) + 1 >= self.queue_size or self._closed:
            self._drop(2)
            return
        q.extend(((ch, request, log_time_ns), (ch2, reply, log_time_ns)))  # atomic: the pair stays whole
        if len(q) >= WAKE_AT:
            self._wake.set()

    def record_samples(self, samples: list[tuple], log_time_ns: int) -> None:
        """record("sample", robot, sample_record(n, ...), log_time_ns) for each (robot, n, t_cmd,
        t_meas, seq, state, delta_v, v_meas, label, error, learned) of ``samples``, from the values
        as they are (framing.py encodes them in bulk). The tuples and arrays must not change
        afterwards (the learning worker's are fresh per sample)."""
        if type(log_time_ns) is not int:  # the writer tells a batch's log time from its samples by type
            raise TypeError(f"log_time_ns must be an int, got {type(log_time_ns).__name__}")
        if not samples:
            return
        q = self._samples
        if len(q) + len(self._queue) + len(samples) + 1 > self.queue_size or self._closed:
            self._drop(len(samples))
            return
        channels = self._sample_channels
        for s in samples:  # every channel first: a bad robot id refuses the whole batch, queues none of it
            if type(s) is not tuple:  # the writer tells samples from log times by it
                raise TypeError(f"a sample is a tuple, got {type(s).__name__}")
            if s[0] not in channels:
                self._channel("sample", s[0])
        # the batch's log time, then its samples, in one extend (atomic: nothing gets in between)
        q.extend((log_time_ns, *samples))
        if len(q) >= WAKE_AT:
            self._wake.set()

    def stats(self) -> dict[str, Any]:
        current = self._mcap  # one read: the writer thread may close it meanwhile
        return {
            "written": self._written,
            "dropped": self._dropped_queue_full + self._dropped_io + self._encode_errors,
            "dropped_queue_full": self._dropped_queue_full,
            "dropped_io": self._dropped_io,
            "encode_errors": self._encode_errors,
            "write_errors": self._write_errors,
            "files": self._files,
            "current_file": str(self._current) if self._current else None,
            "bytes": self._bytes_closed + (current.size if current is not None else 0),
            "queued": len(self._queue) + len(self._samples) + self._chunk.count,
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
                return not self._queue and not self._samples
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
            raise ValueError(bad_record(kind, robot))
        topic_for(kind, robot)  # a robot id the topic cannot hold is refused here, not in the writer
        with self._lock:
            ch = self._channels.get((kind, robot))
            if ch is None:
                if len(self._by_id) >= 0xFFFF:
                    raise ValueError("too many recorder channels (MCAP channel ids are 16-bit)")
                ch = _Channel(len(self._by_id) + 1, kind, robot)
                self._by_id.append(ch)  # before the dict: whoever finds it there finds it here too
                self._schema_ids.setdefault(kind, len(self._schema_ids) + 1)
                self._channels[(kind, robot)] = ch
                if kind == "sample":
                    self._sample_channels[robot] = ch  # type: ignore[index]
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
        return (not self._busy and not self._queue and not self._samples and self._chunk.count == 0
                and self._pending == 0)

    # ------------------------------------------------------------------------------ writer thread
    def _run(self) -> None:
        next_flush = time.monotonic() + self.flush_interval
        cpu0 = time.thread_time()
        while True:
            self._cpu_s = time.thread_time() - cpu0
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
            if stopping and not self._queue and not self._samples:
                break
            if self._empty():
                self._idle.set()
            # Sleep until the next flush, or until WAKE_AT records are queued.
            self._wake.wait(max(0.0, next_flush - time.monotonic()))
            self._wake.clear()
        try:
            self._write_open_chunk()
            self._finish_file()
        finally:
            self._idle.set()

    def _step(self, flush: bool, stopping: bool, now: float) -> None:
        self._frame_queued()
        if flush:
            self._flush_now = False
            self._write_open_chunk()
            self._flush()
            self._maybe_rotate()
            if stopping or (self._dropping and self._mcap is not None and now >= self._next_drop_report):
                self._next_drop_report = now + 1.0  # at most one drop event per second
                self._report_drops()

    def _frame_queued(self) -> None:
        """Frame what was queued when called into the open chunk, a slice at a time (what
        comes meanwhile waits for the next call: the flush comes first); write full chunks.

        Records first, then samples: a robot's config event (a record) is queued before its first
        sample, and so it stays before it in the file (replay builds the model from it). The
        samples are counted before the records, so no sample is framed before a record that was
        queued ahead of it."""
        n_samples = len(self._samples)  # first: every record queued before these samples is counted next
        left = len(self._queue)
        while left > 0:
            n = min(left, SLICE)
            self._frame_slice(self._queue, n)
            left -= n
            self._end_step()
        left = n_samples
        while left > 0:
            left -= self._frame_sample_slice(self._samples, left)
            self._end_step()

    def _end_step(self) -> None:
        if self._chunk.size >= self.chunk_size:
            self._write_open_chunk()
        time.sleep(0)  # a predict waiting for the GIL gets it now, not after the switch interval

    def _frame_slice(self, q: deque, n: int) -> None:
        """The next ``n`` queued records into the open chunk: dicts encoded, wire payloads as
        they are, then all framed in one compiled pass."""
        datas: list[bytes] = []
        cids: list[int] = []
        times: list[Any] = []
        popleft = q.popleft
        for _ in range(n):
            ch, message, t = popleft()
            if type(message) is not bytes:
                message = self._encoded(ch, message)
            if message is not None:
                datas.append(message)
                cids.append(ch.id)
                times.append(t)
        if datas:
            self._add_messages(datas, cids, times)

    def _encoded(self, ch: _Channel, message: Any) -> bytes | None:
        try:
            return self._encode(message)
        except Exception as exc:  # a server bug: count it, go on
            self._encode_error(f"cannot encode {ch.kind} for {ch.robot}: {exc}")
            return None

    def _add_messages(self, datas: list[bytes], cids: list[int], times: list[Any]) -> None:
        """Messages (encoded) into the open chunk, with their channels' next sequences."""
        if set(map(type, times)) == {int} and min(times) >= 0 and max(times) <= _U64_MAX:
            log_times = np.array(times, dtype=np.uint64)
        else:  # a log time that is not a uint64 (checked here: numpy < 2 wraps negatives): count it, keep the rest
            keep = [i for i, t in enumerate(times) if _uint64(t) is not None]
            for i in sorted(set(range(len(times))) - set(keep)):
                ch = self._by_id[cids[i] - 1]
                self._encode_error(f"bad log time {times[i]!r} for {ch.kind} of {ch.robot}")
            if not keep:
                return
            datas, cids = [datas[i] for i in keep], [cids[i] for i in keep]
            log_times = np.array([_uint64(times[i]) for i in keep], dtype=np.uint64)
        data = b"".join(datas)
        channels = np.array(cids, dtype=np.int64)
        records = np.empty(len(data) + MESSAGE_HEAD_SIZE * len(datas), dtype=np.uint8)
        offsets = np.empty(len(datas), dtype=np.uint64)
        frame_messages(np.frombuffer(data, np.uint8), np.fromiter(map(len, datas), np.int64, len(datas)), channels,
                       log_times, self._sequences, records, offsets)
        self._chunk.add(records, channels, log_times, offsets)

    def _frame_sample_slice(self, q: deque, n: int) -> int:
        """Of the next ``n`` queued entries (batch log times and samples), those up to the
        SAMPLE_SLICE-th sample into the open chunk, the samples framed in bulk (if that fails, as
        records, one by one). Returns how many entries it took."""
        batch: list[tuple] = []
        cids: list[int] = []
        times: list[Any] = []
        t = self._sample_time  # a slice may start inside a batch
        channel_of, popleft = self._sample_channels, q.popleft
        taken = 0
        while taken < n and len(batch) < SAMPLE_SLICE:
            s = popleft()
            taken += 1
            if type(s) is not tuple:  # a batch's log time (record_samples)
                t = s
                continue
            batch.append(s)
            cids.append(channel_of[s[0]].id)
            times.append(t)
        self._sample_time = t
        if not batch:
            return taken
        channels = np.array(cids, dtype=np.int64)
        sequences = np.empty(len(batch), dtype=np.uint32)
        take_sequences(channels, self._sequences, sequences)
        try:
            groups = frame_samples(batch, channels, times, sequences)
        except Exception:  # a value outside the fixed layout (not seen from the server): through msgpack
            give_back_sequences(channels, sequences, self._sequences)
            self._frame_samples_as_records(batch, cids, times)
            return taken
        for group in groups:
            self._chunk.add(*group)
        return taken

    def _frame_samples_as_records(self, batch: list[tuple], cids: list[int], times: list[Any]) -> None:
        records: deque = deque()
        for s, cid, t in zip(batch, cids, times):
            ch = self._by_id[cid - 1]
            try:
                records.append((ch, sample_record_of(s[1:]), t))
            except Exception as exc:
                self._encode_error(f"cannot encode sample for {ch.robot}: {exc}")
        self._frame_slice(records, len(records))

    def _encode_error(self, why: str) -> None:
        self._encode_errors += 1
        self._last_error = why
        self._dropping = True

    def _write_open_chunk(self) -> None:
        chunk = self._chunk
        if chunk.count == 0:
            return
        self._chunk = _Chunk()
        cids, times, offsets = chunk.index_arrays()
        try:
            if self._mcap is None and not self._open():
                self._dropped_io += chunk.count
                return
            self._mcap.add_chunk(b"".join(chunk.parts), cids, times, offsets,  # type: ignore[union-attr]
                                 declare=self._declare)
        except Exception as exc:  # OSError (disk full, I/O), or a compressor error: the file is done for
            self._pending += chunk.count
            self._fail(exc)
            return
        self._pending += chunk.count
        end = self._mcap.message_end_time  # type: ignore[union-attr]
        if end > self._last_log_time_ns:
            self._last_log_time_ns = end

    def _declare(self, channel_ids: list[int]) -> None:
        """Schema and channel records of the chunk's channels that this file has not declared yet."""
        f = self._mcap
        assert f is not None
        for cid in channel_ids:
            if f.has_channel(cid):
                continue
            ch = self._by_id[cid - 1]
            sid = self._schema_ids[ch.kind]
            if not f.has_schema(sid):
                name, schema = codec_bridge.schema_for(ch.kind)
                f.add_schema(sid, name, SCHEMA_ENCODING, schema)
            meta = {"kind": ch.kind}
            if ch.robot is not None:
                meta["robot"] = ch.robot
            f.add_channel(cid, topic_for(ch.kind, ch.robot), MESSAGE_ENCODING, sid, meta)

    def _open(self) -> bool:
        now = time.monotonic()
        if now < self._next_open_try:
            return False
        self._files += 1
        path = self.directory / log_file_name(self.file_prefix, self.session, self._files)
        f = None
        try:
            f = open(path, "wb")
            m = McapChunkFile(f, compression=self.compression, zstd_level=self.zstd_level, library=LIBRARY)
            m.add_metadata(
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
            f.flush()
        except OSError as exc:
            self._write_errors += 1
            self._last_error = f"cannot open {path}: {exc}"
            self._next_open_try = now + self.retry_interval
            self._emit({"event": "error", "reason": "write_error", "file": str(path), "error": str(exc)})
            if f is not None:
                try:
                    f.close()
                except Exception:
                    pass
            return False
        self._file, self._mcap, self._current, self._opened_at = f, m, path, now
        return True

    def _flush(self) -> None:
        if self._mcap is None or self._pending == 0:
            return
        try:
            self._file.flush()
            if self.fsync:
                os.fsync(self._file.fileno())
        except OSError as exc:
            self._fail(exc)
            return
        self._written += self._pending
        self._pending = 0

    def _fail(self, exc: Exception) -> None:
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
        if self._mcap is not None:
            self._bytes_closed += self._mcap.size
        try:
            self._file.close()
        except Exception:  # closing flushes a buffer that may fail again; the file is gone anyway
            pass
        self._file = self._mcap = self._current = None

    def _maybe_rotate(self) -> None:
        if self._mcap is None:
            return
        if self._mcap.size >= self.rotate_bytes or time.monotonic() - self._opened_at >= self.rotate_seconds:
            self._finish_file()

    def _finish_file(self) -> None:
        if self._mcap is None:
            return
        try:
            self._mcap.finish()  # summary + footer
            self._file.flush()
            if self.fsync or self._stop.is_set():
                os.fsync(self._file.fileno())
            self._written += self._pending
            self._pending = 0
            self._bytes_closed += self._mcap.size
            self._file.close()
            self._file = self._mcap = self._current = None
        except OSError as exc:
            self._fail(exc)

    def _report_drops(self) -> None:
        """Writing works (again): put the drop count into the log so a reader sees the hole."""
        self._dropping = False  # first: a drop from now on sets it again
        total = self._dropped_queue_full + self._dropped_io + self._encode_errors
        new = total - self._reported_drops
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
        # written past the queue limit on purpose: this one record says what the limit cost
        self._frame_slice(deque([(self._channel("event", None), event, time.time_ns())]), 1)
        self._write_open_chunk()
        self._flush()

    def _emit(self, event: dict[str, Any]) -> None:
        if self._on_event is None:
            return
        try:
            self._on_event(event)
        except Exception:  # a broken sink must not break recording or the caller's hot path
            pass
