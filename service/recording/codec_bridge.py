"""The recorder's only link to the wire contract: the codec (msgpack) and the JSON Schemas.

Record kinds are named like the schema files (``schemas/<kind>.json``); events carry their
details in ``detail`` (what recovery needs: ``detail.n``, the robot's last sample index).
"""
from __future__ import annotations

from functools import lru_cache
from typing import Any

from ffcomp import schemas
from ffcomp.schemas import codec


def encode_record(message: dict[str, Any]) -> bytes:
    """msgpack bytes of one record (floats stay float64: replay is bit-exact)."""
    return codec.encode(message)


def record_encoder() -> Any:
    """A faster encode_record for one thread (the writer thread owns it)."""
    return codec.encoder()


def decode_record(data: bytes) -> Any:
    return codec.unpack(data)


def decode_large(data: bytes) -> Any:
    """Like decode_record, for snapshots, which exceed the wire's payload limit."""
    return codec.unpack_large(data)


@lru_cache(maxsize=None)
def schema_for(kind: str) -> tuple[str, bytes]:
    """(schema name, exact JSON Schema file bytes) for a record kind."""
    return schemas.schema_title(kind), schemas.schema_bytes(kind)


def server_event(event: str, detail: dict[str, Any] | None = None, message: str | None = None) -> dict[str, Any]:
    out: dict[str, Any] = {"v": 1, "event": event}
    if message is not None:
        out["message"] = message
    if detail is not None:
        out["detail"] = detail
    return out
