"""What the server calls out to: the Recorder (docs/wire.md) and the snapshot hook.

The MCAP recorder (service.recording) implements :class:`Recorder`; :class:`NullRecorder` is the
"recording disabled" implementation. Both are called from the server's threads and must never
block (enqueue; drop and count when full).
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

if TYPE_CHECKING:
    from ffcomp.service.recording.records import LearnedSample
    from ffcomp.service.robot import RobotSlot


@runtime_checkable
class Recorder(Protocol):
    def record(self, kind: str, robot: str | None, message: dict[str, Any] | bytes, log_time_ns: int) -> None:
        """Never blocks (enqueue; drop + count when the queue is full). Owns ``message`` afterwards.
        The kinds, and which take robot None, are service.recording.layout's KINDS/RECORD_SHAPES.
        ``message`` may be the msgpack bytes of the wire payload (predict request/reply, observe,
        and the batch messages, which are recorded once, as they were, with robot None)."""

    def record_pair(self, kinds: tuple[str, str], robot: str | None, request: bytes, reply: bytes,
                    log_time_ns: int) -> None:
        """record(kinds[0], robot, request, t) then record(kinds[1], robot, reply, t), in one call
        (fewer calls on the server's busy threads)."""

    def record_samples(self, samples: list[LearnedSample], log_time_ns: int) -> None:
        """A "sample" record per LearnedSample of ``samples`` (the learning worker's, a batch per call)."""

    def position(self) -> dict[str, Any]:
        """{file, log_time_ns}: where the log is now (snapshots store it)."""

    def drain(self, timeout: float = 5.0) -> bool:
        """Wait until everything recorded so far is written; False on timeout."""

    def stats(self) -> dict[str, Any]:
        """{written, dropped, write_errors, files, current_file, ...}"""

    def close(self) -> None: ...


class NullRecorder:
    """Recording disabled: accepts everything, writes nothing."""

    def record(self, kind: str, robot: str | None, message: dict[str, Any] | bytes, log_time_ns: int) -> None:
        pass

    def record_pair(self, kinds: tuple[str, str], robot: str | None, request: bytes, reply: bytes,
                    log_time_ns: int) -> None:
        pass

    def record_samples(self, samples: list[LearnedSample], log_time_ns: int) -> None:
        pass

    def position(self) -> dict[str, Any]:
        return {"file": None, "log_time_ns": 0}

    def drain(self, timeout: float = 5.0) -> bool:
        return True

    def stats(self) -> dict[str, Any]:
        return {"enabled": False, "written": 0, "dropped": 0, "write_errors": 0, "files": 0, "current_file": None}

    def close(self) -> None:
        pass


class SnapshotHook(Protocol):
    """Writes one robot's snapshot; returns details for the AdminAck (e.g. {"file": ..., "n": ...}).

    ``slot.published`` is an immutable, consistent view (model + sample index n), safe to read from
    any thread. Raise OSError (or any exception) on failure: the admin reply becomes an error.
    """

    def __call__(self, slot: "RobotSlot") -> dict[str, Any]: ...
