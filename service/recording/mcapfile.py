"""One MCAP file written by Foxglove's SDK: its own logging context, channels declared on first use.

Each file needs its own ``foxglove.Context``: every sink on a context gets every message logged on
it. The SDK frames, indexes, counts and compresses; sequence numbers count per channel from the
file's start and publish time = log time. ``flush()`` ends the open chunk and hands it to the OS,
so a killed process loses at most what was logged since the last flush (the torn tail is a chunk
header whose length was never filled in: the reader stops there). Not thread-safe: the recorder's
writer thread owns it.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import foxglove
from foxglove.mcap import MCAPCompression, MCAPWriteOptions

from ffcomp.service.recording.errors import RecordingConfigError

COMPRESSIONS: dict[str, MCAPCompression | None] = {"zstd": MCAPCompression.Zstd, "lz4": MCAPCompression.Lz4,
                                                   "none": None}


def write_options(compression: str, level: int, chunk_size: int) -> MCAPWriteOptions:
    if compression not in COMPRESSIONS:
        raise RecordingConfigError(f"compression must be one of {', '.join(COMPRESSIONS)}, got {compression!r}")
    # compression_threads=0: compress on the writer thread, no extra threads on a busy server
    return MCAPWriteOptions(compression=COMPRESSIONS[compression], compression_level=level,
                            chunk_size=chunk_size, compression_threads=0)


class McapFile:
    """``path`` (which must not exist) opened for writing; raises OSError/RuntimeError if it cannot be."""

    def __init__(self, path: Path, options: MCAPWriteOptions, metadata: dict[str, str]) -> None:
        self.path = path
        self._context = foxglove.Context()
        self._writer = foxglove.open_mcap(path, context=self._context, writer_options=options)
        self._writer.write_metadata("ffcomp", metadata)
        self._writer.flush()
        self.channels: dict[int, foxglove.Channel] = {}  # the recorder's channel id -> this file's channel
        self.loggers: dict[int, Any] = {}
        """the recorder's channel id -> log(bytes, log_time) of this file's channel: the SDK's own
        call under Channel.log, whose Python checks (JSON, str) cost as much again per message"""
        self.size = path.stat().st_size

    def channel(self, key: int, topic: str, encoding: str, schema: tuple[str, str, bytes],
                metadata: dict[str, str]) -> foxglove.Channel:
        """The file's channel for ``key`` (the recorder's channel id), created on first use;
        ``schema`` = (name, encoding, data)."""
        ch = self.channels.get(key)
        if ch is None:
            name, schema_encoding, data = schema
            ch = self.channels[key] = foxglove.Channel(
                topic, message_encoding=encoding, context=self._context, metadata=metadata,
                schema=foxglove.Schema(name=name, encoding=schema_encoding, data=data))
            base = getattr(ch, "base", None)
            self.loggers[key] = base.log if encoding != "json" and hasattr(base, "log") else (
                lambda data, log_time, _ch=ch: _ch.log(data, log_time=log_time))
        return ch

    def flush(self, fsync: bool = False) -> None:
        """End the open chunk and write it out (RuntimeError from the SDK on an I/O error)."""
        self._writer.flush()
        if fsync:
            self.sync()
        self.size = self.path.stat().st_size

    def sync(self) -> None:
        fd = os.open(self.path, os.O_RDONLY)  # fsync through any descriptor flushes the file's pages
        try:
            os.fsync(fd)
        finally:
            os.close(fd)

    def close(self) -> None:
        """Summary and footer (a clean file); the channels are closed with it."""
        try:
            self._writer.close()
            self.size = self.path.stat().st_size
        finally:
            for ch in self.channels.values():
                ch.close()
            self.channels.clear()
            self.loggers.clear()
