"""Exceptions of the recording. Each also subclasses the builtin it replaced, so callers catch either."""
from __future__ import annotations

from ffcomp.schemas.errors import FfcompError


class RecordingError(FfcompError):
    """The root of the recording's errors."""


class RecordingConfigError(RecordingError, ValueError):
    """A recorder setting out of range (flush interval, queue size, chunk size, rotation, compression)."""


class BadRecordError(RecordingError, ValueError, TypeError):
    """What a recorder was handed is not a record it writes: a (kind, robot) pair it has no topic
    for, a log time that is not an int, a sample that is not a tuple."""


class LogNotFoundError(RecordingError, FileNotFoundError):
    """A log file or directory named to the reader does not exist."""


class LogFormatError(RecordingError, ValueError):
    """A log holds something the reader cannot decode (an unknown message encoding)."""
