"""What the server calls out to: the Recorder (WIRE.md) and the snapshot hook.

The MCAP recorder (service.recording) implements :class:`Recorder`; :class:`NullRecorder` is the
"recording disabled" implementation. Both are called from the server's threads and must never
block (enqueue; drop and count when full).
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

if TYPE_CHECKING:
    from ffcomp.service.robot import RobotSlot


@runtime_checkable
class Recorder(Protocol):
    def record(self, kind: str, robot: str | None, message: dict[str, Any] | bytes, log_time_ns: int) -> None:
        """Never blocks (enqueue; drop + count when the queue is full). Owns ``message`` afterwards.
        The kinds, and which take robot None, are service.recording.layout's KINDS/RECORD_SHAPES.
        ``message`` may be the msgpack bytes of the wire payload (predict request/reply, observe,
        and the batch messages, which are recorded once, as they were, with robot None)."""

    # Optional, for fewer calls on the server's busy threads (McapRecorder has both):
    # record_pair((kind, kind2), robot, request, reply, log_time_ns), a request and its reply;
    # record_samples([(robot, *values), ...], log_time_ns), "sample" records as the values
    # records.sample_record_of takes. A Recorder without them gets record() calls (each sample as
    # sample_record_of(values)).

    def stats(self) -> dict[str, Any]:
        """{written, dropped, write_errors, files, current_file, ...}"""

    def close(self) -> None: ...


class NullRecorder:
    """Recording disabled: accepts everything, writes nothing."""

    def record(self, kind: str, robot: str | None, message: dict[str, Any] | bytes, log_time_ns: int) -> None:
        pass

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
