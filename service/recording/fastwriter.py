"""A faster ``add_message`` for the mcap package's Writer (same bytes, a quarter of the time).

``mcap.writer.Writer.add_message`` builds a Message dataclass and serialises it field by field
through several small Python calls: ~10 µs per message here, which at the SSL load (≈5 000
records/s) is most of what recording costs the server. :class:`FastWriter` writes the message
record with ONE struct.pack into the same chunk buffer and updates the same statistics and
message index (whose entries it also packs in one call), so the file is byte-for-byte what
``Writer.add_message`` would write (a test checks that).

It also ends chunks itself (the same records as Writer's chunk finalisation) with one zstd
compressor kept for the file's life, at a chosen level: Writer calls ``zstandard.compress``, which
sets up a new context per chunk at level 3. At the default level the bytes stay Writer's; the
recorder uses level 1 (see writer.py). It relies on the Writer's private attributes of mcap 1.6;
if they are not there (another mcap version), ``fast`` is False and Writer's own code is used.
"""
from __future__ import annotations

import struct
import zlib
from itertools import chain
from typing import Any

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import ChunkIndex, MessageIndex
from mcap.writer import CompressionType, IndexType, Writer

try:
    import zstandard
except ImportError:  # pragma: no cover - zstandard is a dependency; without it mcap refuses ZSTD too
    zstandard = None

_OPCODE_MESSAGE = 0x05
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel, sequence, log, publish time
_MESSAGE_FIXED = 2 + 4 + 8 + 8
_CHUNK_HEAD = struct.Struct("<BQQQQII")  # opcode, record length, start, end, uncompressed size, crc, name length
MCAP_ZSTD_LEVEL = 3  # mcap's (zstandard.compress's default): the same bytes as Writer


class _PackedMessageIndex(MessageIndex):
    """MessageIndex written with one struct.pack (MessageIndex.write makes two calls per entry:
    a third of the recorder's time)."""

    def write(self, stream: RecordBuilder) -> None:
        n = len(self.records)
        # the whole record (opcode, record length, channel, entries length, entries) in one pack
        stream.write(struct.pack(f"<BQHI{2 * n}Q", Opcode.MESSAGE_INDEX, 6 + 16 * n, self.channel_id, 16 * n,
                                 *chain.from_iterable(self.records)))


class FastWriter(Writer):
    def __init__(self, *args: Any, zstd_level: int = MCAP_ZSTD_LEVEL, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        # one compressor for the file's life: zstandard.compress (what Writer calls per chunk) sets
        # up a new context each time, ~10 % of the chunk's compression time at level 3
        self._zstd = zstandard.ZstdCompressor(level=zstd_level) if zstandard is not None else None
        cb = getattr(self, "_Writer__chunk_builder", None)
        self._stats = getattr(self, "_Writer__statistics", None)
        self._chunk_size = getattr(self, "_Writer__chunk_size", None)
        self._finalize = getattr(self, "_Writer__finalize_chunk", None)
        buffer = getattr(getattr(cb, "record_writer", None), "_buffer", None)
        self.fast = (
            cb is not None and self._stats is not None and self._chunk_size is not None
            and self._finalize is not None and buffer is not None
            and hasattr(cb, "message_indices") and hasattr(cb, "num_messages")
            and all(hasattr(self, f"_Writer__{a}") for a in _FINALIZE_STATE)
        )
        if self.fast:
            self._finalize = self._finalize_chunk
        self._cb = cb

    def add_message_fast(self, channel_id: int, log_time: int, data: bytes, sequence: int) -> None:
        """add_message(channel_id, log_time, data, publish_time=log_time, sequence)."""
        if not self.fast:
            self.add_message(channel_id, log_time=log_time, data=data, publish_time=log_time, sequence=sequence)
            return
        st = self._stats
        if st.message_count == 0 or log_time < st.message_start_time:
            st.message_start_time = log_time
        if log_time > st.message_end_time:
            st.message_end_time = log_time
        st.channel_message_counts[channel_id] += 1
        st.message_count += 1

        cb = self._cb
        if cb.num_messages == 0 or log_time < cb.message_start_time:
            cb.message_start_time = log_time
        if log_time > cb.message_end_time:
            cb.message_end_time = log_time
        buf = cb.record_writer._buffer  # replaced by a new BytesIO at every chunk end: look it up
        offset = buf.tell()
        index = cb.message_indices.get(channel_id)
        if index is None:
            index = cb.message_indices[channel_id] = _PackedMessageIndex(channel_id=channel_id, records=[])
        index.records.append((log_time, offset))
        cb.num_messages += 1
        buf.write(_MESSAGE_HEAD.pack(_OPCODE_MESSAGE, _MESSAGE_FIXED + len(data), channel_id, sequence, log_time, log_time))
        buf.write(data)
        if offset + 31 + len(data) > self._chunk_size:  # 31 = the message record's header bytes
            self._finalize()

    def add_messages_fast(self, batch: list[tuple[int, int, bytes, int]]) -> None:
        """add_message_fast for each (channel_id, log_time, data, sequence) of ``batch``, in order:
        the same bytes, with the per-message work done in one loop over local variables (the
        statistics and chunk fields are written back once per batch and before a chunk ends)."""
        if not self.fast:
            for cid, t, data, seq in batch:
                self.add_message_fast(cid, t, data, seq)
            return
        st, cb, limit, head = self._stats, self._cb, self._chunk_size, _MESSAGE_HEAD.pack
        counts = st.channel_message_counts
        s_count, s_start, s_end = st.message_count, st.message_start_time, st.message_end_time
        c_count, c_start, c_end = cb.num_messages, cb.message_start_time, cb.message_end_time
        buf = cb.record_writer._buffer
        write, offset, indices = buf.write, buf.tell(), cb.message_indices
        for cid, t, data, seq in batch:
            if s_count == 0 or t < s_start:
                s_start = t
            if t > s_end:
                s_end = t
            s_count += 1
            counts[cid] += 1
            if c_count == 0 or t < c_start:
                c_start = t
            if t > c_end:
                c_end = t
            c_count += 1
            index = indices.get(cid)
            if index is None:
                index = indices[cid] = _PackedMessageIndex(channel_id=cid, records=[])
            index.records.append((t, offset))
            size = len(data)
            write(head(_OPCODE_MESSAGE, _MESSAGE_FIXED + size, cid, seq, t, t))
            write(data)
            offset += 31 + size
            if offset > limit:  # the chunk is full: hand the state back, end it, pick up the new one
                st.message_count, st.message_start_time, st.message_end_time = s_count, s_start, s_end
                cb.num_messages, cb.message_start_time, cb.message_end_time = c_count, c_start, c_end
                self._finalize()
                c_count, c_start, c_end = cb.num_messages, cb.message_start_time, cb.message_end_time
                buf = cb.record_writer._buffer
                write, offset, indices = buf.write, buf.tell(), cb.message_indices
        st.message_count, st.message_start_time, st.message_end_time = s_count, s_start, s_end
        cb.num_messages, cb.message_start_time, cb.message_end_time = c_count, c_start, c_end

    def _finalize_chunk(self) -> None:
        """Writer's chunk finalisation (same records, same bytes) with the file's own compressor."""
        cb = self._cb
        if cb.num_messages == 0:
            return
        self._stats.chunk_count += 1
        raw = cb.end()
        compression = self._Writer__compression
        if compression == CompressionType.ZSTD and self._zstd is not None:
            name, data = b"zstd", self._zstd.compress(raw)
        elif compression == CompressionType.NONE:
            name, data = b"", raw
        else:  # LZ4: exactly as Writer does it
            import lz4.frame

            name, data = b"lz4", lz4.frame.compress(raw)
        crc = zlib.crc32(raw) if self._Writer__enable_crcs else 0
        flush = self._Writer__flush
        rb = self._Writer__record_builder
        flush()
        stream = self._Writer__stream
        chunk_start = stream.tell()
        length = 8 + 8 + 8 + 4 + 4 + len(name) + 8 + len(data)
        rb.write(_CHUNK_HEAD.pack(Opcode.CHUNK, length, cb.message_start_time, cb.message_end_time, len(raw), crc, len(name)))
        rb.write(name + struct.pack("<Q", len(data)))
        rb.write(data)
        index = ChunkIndex(
            message_start_time=cb.message_start_time, message_end_time=cb.message_end_time,
            chunk_start_offset=chunk_start, chunk_length=rb.count, message_index_offsets={},
            message_index_length=0, compression=name.decode(), compressed_size=len(data), uncompressed_size=len(raw),
        )
        flush()
        if self._Writer__index_types & IndexType.MESSAGE:
            start = stream.tell()
            offsets = index.message_index_offsets
            for cid, message_index in cb.message_indices.items():
                offsets[cid] = start + rb.count
                message_index.write(rb)
        index.message_index_length = rb.count
        flush()
        self._Writer__chunk_indices.append(index)
        cb.reset()

    # the Writer's own chunk finalisation: every path through Writer (flush, finish, add_message)
    # now ends chunks the same way as add_messages_fast does
    def _Writer__finalize_chunk(self) -> None:
        if getattr(self, "fast", False):
            self._finalize_chunk()
        else:
            Writer._Writer__finalize_chunk(self)  # type: ignore[attr-defined]


_FINALIZE_STATE = ("compression", "enable_crcs", "flush", "record_builder", "stream", "index_types", "chunk_indices")
