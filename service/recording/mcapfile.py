"""One MCAP file written a whole chunk at a time, from message records framed elsewhere (the
recorder's writer thread frames them in bulk: writer.py, framing.py).

mcap's ``Writer`` takes one message per call and frames, indexes and counts it field by field in
Python: ~10 µs per message on this machine (mcap 1.6's add_message). Here a whole chunk is one
call: compress it (zstd releases the GIL), write it and its message indexes, count it. Everything
else is the MCAP spec's plain layout, written with the mcap package's own record classes: magic,
header, metadata, schema and channel records in the data section (each before the first chunk
that uses it, so a file cut short by a crash stays readable), then at :meth:`finish` the data
end, the summary (schemas, channels, statistics, chunk and metadata indexes, summary offsets) and
the footer: the groups mcap's Writer writes, with the same CRCs.
"""
from __future__ import annotations

import struct
import zlib
from typing import IO, Any, Callable

import numpy as np

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (Channel, ChunkIndex, DataEnd, Footer, Header, Metadata, MetadataIndex, Schema,
                          Statistics, SummaryOffset)

from ffcomp.service.recording._chunk_kernels import message_indexes

try:
    import zstandard
except ImportError:  # pragma: no cover - a dependency
    zstandard = None

MAGIC = b"\x89MCAP0\r\n"
COMPRESSIONS = ("zstd", "lz4", "none")
MESSAGE_HEAD = struct.Struct("<BQHIQQ")
"""opcode, record length, channel id, sequence, log time, publish time: the 31 bytes before a
message's data (record length = 22 + len(data))"""
MESSAGE_FIXED = 2 + 4 + 8 + 8
_CHUNK_HEAD = struct.Struct("<BQQQQII")  # opcode, record length, start, end, uncompressed size, crc, name length


class McapChunkFile:
    """Writes one MCAP file to ``stream`` (binary, positioned at its start). Not thread-safe: one
    writer thread owns it. Every method may raise OSError from the stream; the file is then unusable
    (what reached the stream before stays readable up to the last whole record)."""

    def __init__(self, stream: IO[bytes], *, compression: str = "zstd", zstd_level: int = 3,
                 profile: str = "", library: str = "") -> None:
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {', '.join(COMPRESSIONS)}, got {compression!r}")
        if compression == "zstd":
            if zstandard is None:  # pragma: no cover
                raise ValueError("compression zstd needs the zstandard package")
            # one context for the file's life: zstandard.compress sets up a new one per call
            self._compress = zstandard.ZstdCompressor(level=zstd_level).compress
        elif compression == "lz4":
            try:
                import lz4.frame
            except ImportError:
                raise ValueError("compression lz4 needs the lz4 package (pip install lz4)") from None
            self._compress = lz4.frame.compress
        else:
            self._compress = bytes
        self.compression = "" if compression == "none" else compression
        self._stream = stream
        self._pos = 0
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._counts: dict[int, int] = {}
        self._messages = 0
        self._start = 0
        self._end = 0
        self._finished = False
        self._write(MAGIC)
        self._write_records(Header(profile=profile, library=library))

    # ------------------------------------------------------------------ data section
    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        offset = self._pos
        length = self._write_records(Metadata(name=name, metadata=dict(data)))
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))

    def has_channel(self, channel_id: int) -> bool:
        return channel_id in self._channels

    def has_schema(self, schema_id: int) -> bool:
        return schema_id in self._schemas

    def add_schema(self, schema_id: int, name: str, encoding: str, data: bytes) -> None:
        schema = Schema(id=schema_id, name=name, encoding=encoding, data=data)
        self._write_records(schema)
        self._schemas[schema_id] = schema

    def add_channel(self, channel_id: int, topic: str, message_encoding: str, schema_id: int,
                    metadata: dict[str, str]) -> None:
        """Schema ``schema_id`` must be in the file already (0: no schema)."""
        if schema_id and schema_id not in self._schemas:
            raise ValueError(f"channel {channel_id} ({topic}) names schema {schema_id}, which this file lacks")
        channel = Channel(id=channel_id, topic=topic, message_encoding=message_encoding, schema_id=schema_id,
                          metadata=dict(metadata))
        self._write_records(channel)
        self._channels[channel_id] = channel

    def add_chunk(self, records: bytes | bytearray, channels: Any, times: Any, offsets: Any,
                  declare: Callable[[list[int]], None] | None = None) -> None:
        """One chunk: ``records`` = message records back to back (MESSAGE_HEAD + data each), and per
        message, in any order, its channel id, log time and offset in ``records`` (three
        equal-length integer arrays, or anything np.asarray takes). Every channel must be in the
        file, or be added by ``declare(ids)`` (called with the ids it lacks, before the chunk is
        written). The message indexes list each channel's messages in the order given."""
        if len(records) == 0:
            return
        cids = np.ascontiguousarray(channels, dtype=np.int64)
        t = np.ascontiguousarray(times, dtype=np.uint64)
        index, ids_found, sizes, heads = message_indexes(cids, t, np.ascontiguousarray(offsets, dtype=np.uint64))
        ids = ids_found.tolist()
        missing = [cid for cid in ids if cid not in self._channels]
        if missing and declare is not None:
            declare(missing)
            missing = [cid for cid in ids if cid not in self._channels]
        if missing:
            raise ValueError(f"chunk uses channels {missing} that this file has not declared")
        start, end = int(t.min()), int(t.max())
        crc = zlib.crc32(records)
        data = self._compress(records)
        name = self.compression.encode()
        chunk_start = self._pos
        body = 8 + 8 + 8 + 4 + 4 + len(name) + 8 + len(data)
        self._write(_CHUNK_HEAD.pack(Opcode.CHUNK, body, start, end, len(records), crc, len(name))
                    + name + struct.pack("<Q", len(data)))
        self._write(data)
        chunk_length = self._pos - chunk_start
        at = self._pos
        self._write(index)
        counts = self._counts
        for cid, k in zip(ids, sizes.tolist()):
            counts[cid] = counts.get(cid, 0) + k
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=start, message_end_time=end, chunk_start_offset=chunk_start, chunk_length=chunk_length,
            message_index_offsets=dict(zip(ids, (at + heads).tolist())), message_index_length=len(index),
            compression=self.compression, compressed_size=len(data), uncompressed_size=len(records)))
        if self._messages == 0 or start < self._start:
            self._start = start
        if end > self._end:
            self._end = end
        self._messages += len(cids)

    @property
    def message_end_time(self) -> int:
        """The newest log time in the file so far (0 before its first chunk)."""
        return self._end

    @property
    def size(self) -> int:
        """Bytes handed to the stream so far."""
        return self._pos

    # ------------------------------------------------------------------ summary
    def finish(self) -> None:
        """Data end, summary, footer, magic: a clean file. Does not close the stream."""
        if self._finished:
            return
        self._write_records(DataEnd(data_section_crc=0))
        summary_start = self._pos
        b = RecordBuilder()
        groups: list[SummaryOffset] = []

        def group(opcode: int, records: list) -> None:
            if not records:
                return
            start = b.count
            for r in records:
                r.write(b)
            groups.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start,
                                        group_length=b.count - start))

        group(Opcode.SCHEMA, list(self._schemas.values()))
        group(Opcode.CHANNEL, list(self._channels.values()))
        group(Opcode.STATISTICS, [Statistics(
            message_count=self._messages, schema_count=len(self._schemas), channel_count=len(self._channels),
            attachment_count=0, metadata_count=len(self._metadata_indexes), chunk_count=len(self._chunk_indexes),
            message_start_time=self._start, message_end_time=self._end,
            channel_message_counts=dict(sorted(self._counts.items())))])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        offsets_start = summary_start + b.count
        for g in groups:
            g.write(b)
        summary = b.end()
        # the footer's CRC covers the summary and the footer's own fields before the CRC
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, offsets_start),
                         zlib.crc32(summary))
        self._write(summary)
        self._write_records(Footer(summary_start=summary_start, summary_offset_start=offsets_start, summary_crc=crc))
        self._write(MAGIC)
        self._finished = True

    # ------------------------------------------------------------------ plumbing
    def _write(self, data: bytes | bytearray) -> None:
        self._stream.write(data)
        self._pos += len(data)

    def _write_records(self, *records: object) -> int:
        b = RecordBuilder()
        for r in records:
            r.write(b)  # type: ignore[attr-defined]
        data = b.end()
        self._write(data)
        return len(data)
