"""Every robot's latest model in the Zenoh key space: what a server takes over a robot with.

The owner of a robot puts a ModelRecord on ``<prefix>/robot/<id>/model`` (service/ownership.py):
periodically while other servers are up, and a final one when it hands the robot over. Every
server keeps the latest record of every robot it hears of (this class) and answers gets on those
keys from it, so a server that joins later fills its copy with one get, and whichever server takes
a robot over restores the model from its own copy without asking the dead owner. In a deployment
with zenohd, a storage on ``<prefix>/robot/*/model`` holds the same records (README, "Sharing a
fleet").

A record is one payload in two parts, so that a storage keeps it whole: the length of the header
(4 bytes, big-endian), the header (msgpack {v, robot, server, epoch, seq, n, taken_ns, final,
class}), decoded on arrival, and the compensator state (Compensator.get_state, msgpack), decoded
only by a server that restores it. "Latest" is the
largest (epoch, seq): each claim of a robot starts a new epoch (the previous one + 1), each put in
it a new seq, so records of a robot that changed hands are ordered however they arrive.
"""
from __future__ import annotations

import logging
import struct
import threading
from dataclasses import dataclass
from typing import Any, Callable

import zenoh

from ffcomp.schemas import codec, keys
from ffcomp.schemas.errors import MessageError
from ffcomp.service.compensator import Compensator

log = logging.getLogger("ffcomp.replica")

RECORD_VERSION = 1
_HEADER_LEN = struct.Struct(">I")
ENC_MSGPACK = zenoh.Encoding(keys.ENC_MSGPACK)


@dataclass(frozen=True, slots=True)
class ModelRecord:
    robot: str
    server: str
    """the server that learned this model (its owner when it was put)"""
    epoch: int
    seq: int
    n: int
    """per-robot index of the last sample the model holds"""
    taken_ns: int
    final: bool
    """put by an owner that was handing the robot over: it learns nothing after this"""
    robot_class: str
    state: bytes
    """msgpack of the compensator state"""

    @property
    def order(self) -> tuple[int, int]:
        return self.epoch, self.seq

    def header(self) -> dict[str, Any]:
        return {"v": RECORD_VERSION, "robot": self.robot, "server": self.server, "epoch": self.epoch,
                "seq": self.seq, "n": self.n, "taken_ns": self.taken_ns, "final": self.final,
                "class": self.robot_class}

    def compensator(self) -> Compensator:
        """The model itself; StateError / MessageError if the payload is not a compensator state."""
        return Compensator.from_state(codec.unpack_large(self.state))

    def payload(self) -> bytes:
        header = codec.encode(self.header())
        return b"".join((_HEADER_LEN.pack(len(header)), header, self.state))


def record_of(payload: bytes) -> ModelRecord:
    """A ModelRecord from its payload; MessageError("bad_payload") naming the problem."""
    if len(payload) < _HEADER_LEN.size:
        raise MessageError("bad_payload", f"model record of {len(payload)} bytes has no header")
    (size,) = _HEADER_LEN.unpack_from(payload)
    if size > len(payload) - _HEADER_LEN.size:
        raise MessageError("bad_payload", f"model record header of {size} bytes overruns the {len(payload)}-byte record")
    h = codec.unpack(payload[_HEADER_LEN.size:_HEADER_LEN.size + size])
    if type(h) is not dict or h.get("v") != RECORD_VERSION:
        raise MessageError("bad_payload", f"model record header must be a map with v = {RECORD_VERSION}")
    try:
        rec = ModelRecord(robot=keys.check_robot_id(h["robot"]), server=str(h["server"]), epoch=int(h["epoch"]),
                          seq=int(h["seq"]), n=int(h["n"]), taken_ns=int(h["taken_ns"]), final=bool(h["final"]),
                          robot_class=str(h["class"]), state=payload[_HEADER_LEN.size + size:])
    except (KeyError, TypeError, ValueError) as exc:
        raise MessageError("bad_payload", f"model record header: missing or bad field {exc}"[:200]) from None
    return rec


def undeclare_all(entities: list[Any]) -> None:
    """Undeclare Zenoh entities, last declared first; one already gone with its session is skipped."""
    for ent in reversed(entities):
        try:
            ent.undeclare()
        except Exception:  # the session is closing: nothing left to undo
            pass


class ModelReplica:
    """The latest ModelRecord of every robot heard of on a prefix (subscriber + queryable)."""

    def __init__(self, session: zenoh.Session, prefix: str) -> None:
        self.session = session
        self.prefix = prefix
        self._records: dict[str, ModelRecord] = {}
        self._lock = threading.Lock()
        self.received = 0
        self.rejected = 0
        self._entities: list[Any] = []
        self.on_final: Callable[[], None] | None = None
        """called when a final record (a robot handed over) is kept"""

    def start(self, fill_timeout: float = 2.0) -> None:
        """Subscribe, answer gets, and fill from the other servers' copies (one bounded get)."""
        s, wild = self.session, keys.model_wildcard(self.prefix)
        self._entities = [s.declare_subscriber(wild, self._on_sample),
                          s.declare_queryable(wild, self._on_query, complete=False)]
        for reply in s.get(wild, target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
                           timeout=fill_timeout):
            if reply.ok is not None:
                self._take(reply.ok)

    def stop(self) -> None:
        undeclare_all(self._entities)
        self._entities = []

    def latest(self, robot: str) -> ModelRecord | None:
        return self._records.get(robot)

    def robots(self) -> list[str]:
        return list(self._records)

    def keep(self, rec: ModelRecord) -> bool:
        """Keep ``rec`` if it is newer than the one held; True if kept."""
        with self._lock:
            old = self._records.get(rec.robot)
            if old is not None and old.order >= rec.order:
                return False
            self._records[rec.robot] = rec
            return True

    def put(self, rec: ModelRecord) -> None:
        """Publish a record of this server's (and keep it: a session's own puts are not relied on)."""
        self.keep(rec)
        self.session.put(keys.model_key(rec.robot, self.prefix), rec.payload(), encoding=ENC_MSGPACK,
                         priority=zenoh.Priority.DATA_LOW,
                         congestion_control=zenoh.CongestionControl.BLOCK)

    def _take(self, sample: zenoh.Sample) -> None:
        try:
            rec = record_of(sample.payload.to_bytes())
            if str(sample.key_expr) != keys.model_key(rec.robot, self.prefix):
                raise MessageError("bad_payload", f"model record of {rec.robot} on key {sample.key_expr}")
            self.received += 1
            if self.keep(rec) and rec.final and self.on_final is not None:
                self.on_final()
        except MessageError as err:
            self.rejected += 1
            log.warning("model record on %s refused: %s", sample.key_expr, err.message)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            self._take(sample)
        except Exception:  # a callback must never raise into Zenoh
            log.exception("model record")

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            wanted = zenoh.KeyExpr(str(query.key_expr))
            for rec in list(self._records.values()):
                key = keys.model_key(rec.robot, self.prefix)
                if wanted.intersects(zenoh.KeyExpr(key)):
                    query.reply(key, rec.payload(), encoding=ENC_MSGPACK)
        except Exception:
            log.exception("model query")

    def stats(self) -> dict[str, Any]:
        return {"robots": len(self._records), "received": self.received, "rejected": self.rejected}
