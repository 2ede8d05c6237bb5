"""THE codec of the wire contract: the only module in the project that touches msgpack.

Robot traffic (predict, observe, errors) is msgpack; admin and fleet replies are JSON so that
generic Zenoh tools can read them. Every decode validates with the fast hand-written checks of
:mod:`ffcomp.schemas.checks` (which agree with the JSON Schemas) and raises
:class:`ffcomp.schemas.errors.MessageError` with a ``code`` and a message naming the field.

    >>> from schemas import codec
    >>> b = codec.encode_predict_request(t=1.0, seq=7, v_des=[0.5, 0.0, 0.0])
    >>> codec.decode_predict_request(b)["seq"]
    7
"""
from __future__ import annotations

import json
import threading
from typing import Any, Sequence, TypedDict

import msgpack

from ffcomp.schemas.checks import VALIDATORS, is_count, validate
from ffcomp.schemas.errors import ERROR_CODES, MessageError

VERSION = 1
MAX_PAYLOAD = 1 << 16  # bytes; a v1 message is ~100 B, anything this large is not one of ours

_check_predict_request = VALIDATORS["predict_request"]
_check_predict_reply = VALIDATORS["predict_reply"]
_check_observe = VALIDATORS["observe"]
_check_error_reply = VALIDATORS["error_reply"]


class PredictRequest(TypedDict, total=False):
    v: int
    t: float
    seq: int
    v_des: list[float]
    a_des: list[float] | None
    extra: list[float] | None


class ModelBrief(TypedDict):
    samples: int
    model_size: int
    frozen: bool


class PredictReply(TypedDict):
    v: int
    seq: int
    t: float
    delta_v: list[float]
    v_cmd: list[float]
    compensating: bool
    model: ModelBrief


class Observe(TypedDict, total=False):
    v: int
    t: float
    v_meas: list[float]
    seq: int | None
    fallbacks: list[int]
    held: list[list[int]]


class ErrorReply(TypedDict, total=False):
    v: int
    code: str
    message: str
    seq: int | None


# --------------------------------------------------------------------------- msgpack
def _default(obj: Any) -> Any:
    # numpy arrays and scalars (duck-typed: schemas does not depend on numpy)
    tolist = getattr(obj, "tolist", None)
    if tolist is not None:
        return tolist()
    raise TypeError(f"cannot encode {type(obj).__name__} on the wire")


_packer_opts = {"use_bin_type": True, "default": _default}


def encode(msg: dict[str, Any]) -> bytes:
    """msgpack bytes of a message dict (numpy arrays/scalars become lists/numbers)."""
    return msgpack.packb(msg, **_packer_opts)


def unpack(data: Any) -> Any:
    """msgpack bytes -> Python object; MessageError("bad_payload") if it is not one msgpack value."""
    if data is None:
        raise MessageError("bad_payload", "empty payload (expected a msgpack map)")
    if not isinstance(data, (bytes, bytearray, memoryview)):
        data = bytes(data)  # zenoh.ZBytes and the like
    if len(data) > MAX_PAYLOAD:
        raise MessageError("bad_payload", f"payload of {len(data)} bytes exceeds {MAX_PAYLOAD}")
    try:
        return msgpack.unpackb(data, raw=False)
    except Exception as exc:  # msgpack raises several unrelated types (ExtraData, ValueError, ...)
        raise MessageError("bad_payload", f"payload is not msgpack: {type(exc).__name__}: {exc}"[:200]) from None


def unpack_large(data: Any) -> Any:
    """Like :func:`unpack` without the wire size limit: for files (snapshots, logs), not for traffic."""
    if data is None:
        raise MessageError("bad_payload", "empty payload (expected msgpack)")
    try:
        return msgpack.unpackb(bytes(data) if not isinstance(data, (bytes, bytearray, memoryview)) else data,
                               raw=False)  # unpackb has no buffer limit (its max_*_len follow len(data))
    except Exception as exc:
        raise MessageError("bad_payload", f"data is not msgpack: {type(exc).__name__}: {exc}"[:200]) from None


def _seq_of(msg: Any) -> int | None:
    if type(msg) is dict:
        s = msg.get("seq")
        if is_count(s):
            return int(s)
    return None


def _int_seq(msg: dict[str, Any]) -> Any:
    """A checked message with its seq as an int: 7.0 is a JSON-Schema integer; hand out a real int."""
    s = msg.get("seq")
    if s is not None and type(s) is not int:
        msg["seq"] = int(s)
    return msg


def decode(kind: str, data: Any) -> dict[str, Any]:
    """msgpack bytes -> validated message of ``kind`` (a dict). Raises MessageError."""
    msg = unpack(data)
    try:
        validate(kind, msg)
    except MessageError as err:
        err.seq = _seq_of(msg)
        raise
    return msg


# --------------------------------------------------------------------------- hot-path decoders
def decode_predict_request(data: Any) -> PredictRequest:
    """Decode and check a PredictRequest (shape only; the server checks lengths per robot)."""
    msg = unpack(data)
    try:
        _check_predict_request(msg)
    except MessageError as err:
        err.seq = _seq_of(msg)
        raise
    return _int_seq(msg)


def decode_predict_reply(data: Any) -> PredictReply:
    msg = unpack(data)
    _check_predict_reply(msg)
    return _int_seq(msg)


def decode_observe(data: Any) -> Observe:
    msg = unpack(data)
    try:
        _check_observe(msg)
    except MessageError as err:
        err.seq = _seq_of(msg)
        raise
    return _int_seq(msg)


def decode_error_reply(data: Any) -> ErrorReply:
    """An ErrorReply in msgpack (predict, errors topic) or JSON (admin): told apart by the first byte.

    A JSON object starts with '{' (0x7b), which in msgpack is the integer 123, never a map.
    """
    if data is not None and not isinstance(data, (bytes, bytearray, memoryview)):
        data = bytes(data)
    if data and data[:1] in (b"{", b" ", b"\n", b"\t", b"\r"):
        return decode_json("error_reply", data)  # type: ignore[return-value]
    return decode("error_reply", data)  # type: ignore[return-value]


# --------------------------------------------------------------------------- builders
def _floats(v: Any) -> list[float]:
    tolist = getattr(v, "tolist", None)
    return [float(x) for x in (tolist() if tolist is not None else v)]


def predict_request(t: float, seq: int, v_des: Sequence[float], a_des: Sequence[float] | None = None,
                    extra: Sequence[float] | None = None) -> PredictRequest:
    msg: PredictRequest = {"v": VERSION, "t": float(t), "seq": int(seq), "v_des": _floats(v_des)}
    if a_des is not None:
        msg["a_des"] = _floats(a_des)
    if extra is not None:
        msg["extra"] = _floats(extra)
    return msg


def encode_predict_request(t: float, seq: int, v_des: Sequence[float], a_des: Sequence[float] | None = None,
                           extra: Sequence[float] | None = None) -> bytes:
    return encode(predict_request(t, seq, v_des, a_des, extra))  # type: ignore[arg-type]


def predict_reply(seq: int, t: float, delta_v: Sequence[float], v_cmd: Sequence[float], compensating: bool,
                  samples: int, model_size: int, frozen: bool) -> PredictReply:
    return {
        "v": VERSION, "seq": seq, "t": t, "delta_v": _floats(delta_v), "v_cmd": _floats(v_cmd),
        "compensating": bool(compensating),
        "model": {"samples": int(samples), "model_size": int(model_size), "frozen": bool(frozen)},
    }


_local = threading.local()  # one reusable Packer per thread (a Packer is not thread-safe)


def encode_predict_reply(seq: int, t: float, delta_v: list[float], v_cmd: list[float], compensating: bool,
                         samples: int, model_size: int, frozen: bool) -> bytes:
    """The PredictReply's msgpack bytes in one call (the server's hot path): the same bytes as
    ``encode(predict_reply(...))`` when given what that would hold (lists of floats, plain ints and
    bools), at about a third of the cost (the thread's Packer is reused, no ``default`` hook runs)."""
    return _packer()({
        "v": VERSION, "seq": seq, "t": t, "delta_v": delta_v, "v_cmd": v_cmd, "compensating": compensating,
        "model": {"samples": samples, "model_size": model_size, "frozen": frozen},
    })


def observe(t: float, v_meas: Sequence[float], seq: int | None = None,
            fallbacks: Sequence[int] | None = None, held: Sequence[Sequence[int]] | None = None) -> Observe:
    """``fallbacks``: seqs whose answer the robot did not get (it got v_des); ``held``: (seq,
    from_seq) pairs, the robot got the Δv answered for from_seq instead (docs/wire.md, "The applied Δv")."""
    msg: Observe = {"v": VERSION, "t": float(t), "v_meas": _floats(v_meas)}
    if seq is not None:
        msg["seq"] = int(seq)
    if fallbacks:
        msg["fallbacks"] = [int(s) for s in fallbacks]
    if held:
        msg["held"] = [[int(s), int(f)] for s, f in held]
    return msg


def encode_observe(t: float, v_meas: Sequence[float], seq: int | None = None,
                   fallbacks: Sequence[int] | None = None, held: Sequence[Sequence[int]] | None = None) -> bytes:
    return encode(observe(t, v_meas, seq, fallbacks, held))  # type: ignore[arg-type]


def error_reply(code: str, message: str, seq: int | None = None) -> ErrorReply:
    if code not in ERROR_CODES:
        raise ValueError(f"unknown error code {code!r}; known: {', '.join(ERROR_CODES)}")
    msg: ErrorReply = {"v": VERSION, "code": code, "message": str(message)}
    if seq is not None:
        msg["seq"] = seq
    return msg


def error_of(err: MessageError) -> ErrorReply:
    """The ErrorReply for a MessageError (its code, message and seq if known)."""
    return error_reply(err.code, err.message, err.seq)


def encode_error(code: str, message: str, seq: int | None = None) -> bytes:
    return encode(error_reply(code, message, seq))  # type: ignore[arg-type]


# --------------------------------------------------------------------------- batches (one AI host, many robots)
_check_predict_batch_request = VALIDATORS["predict_batch_request"]
_check_predict_batch_reply = VALIDATORS["predict_batch_reply"]
_check_observe_batch = VALIDATORS["observe_batch"]


def _decode_batch(data: Any, check: Any, field: str) -> dict[str, dict[str, Any]]:
    msg = unpack(data)
    check(msg)
    return msg[field]


def decode_predict_batch_request(data: Any) -> dict[str, dict[str, Any]]:
    """PredictBatchRequest bytes -> {robot id: item}. Only the envelope is checked here: check each
    item with :func:`check_predict_request_item` so that one bad robot does not fail the rest."""
    return _decode_batch(data, _check_predict_batch_request, "requests")


def decode_predict_batch_reply(data: Any) -> dict[str, dict[str, Any]]:
    """PredictBatchReply bytes -> {robot id: item}; check items with :func:`check_reply_item`."""
    return _decode_batch(data, _check_predict_batch_reply, "replies")


def decode_observe_batch(data: Any) -> dict[str, dict[str, Any]]:
    """ObserveBatch bytes -> {robot id: item}; check items with :func:`check_observe_item`."""
    return _decode_batch(data, _check_observe_batch, "observations")


def _item_error(err: MessageError, robot: str, msg: Any) -> MessageError:
    field = f"{robot}.{err.field}" if err.field else robot
    return MessageError(err.code, f"robot {robot}: {err.message}", field=field, seq=_seq_of(msg))


def _checked_item(check: Any, robot: str, item: Any) -> Any:
    """``item`` checked as its own message by ``check`` (a MessageError then names the robot)."""
    try:
        check(item)
    except MessageError as err:
        raise _item_error(err, robot, item) from None
    return _int_seq(item)


def check_predict_request_item(robot: str, item: Any) -> PredictRequest:
    """One robot's item of a PredictBatchRequest, checked as a PredictRequest."""
    return _checked_item(_check_predict_request, robot, item)


def check_observe_item(robot: str, item: Any) -> Observe:
    """One robot's item of an ObserveBatch, checked as an Observe."""
    return _checked_item(_check_observe, robot, item)


def check_reply_item(robot: str, item: Any) -> tuple[bool, dict[str, Any]]:
    """One robot's item of a PredictBatchReply: (True, PredictReply) or (False, ErrorReply)."""
    kind = "error_reply" if type(item) is dict and "code" in item else "predict_reply"
    return kind == "predict_reply", _checked_item(VALIDATORS[kind], robot, item)


def _packer() -> Any:
    pack = getattr(_local, "pack", None)
    if pack is None:
        pack = _local.pack = msgpack.Packer(use_bin_type=True).pack
    return pack


def _batch_bytes(field: str, items: list[tuple[str, bytes]]) -> bytes:
    # {"v": 1, field: {id: item, ...}}: a msgpack map is its header and then its keys and values
    # back to back, so per-robot bytes already encoded (and recorded) are joined, not re-encoded.
    pack = _packer()
    parts = [b"\x82", pack("v"), pack(VERSION), pack(field), _map_header(len(items))]
    for robot, item in items:
        parts.append(pack(robot))
        parts.append(item)
    return b"".join(parts)


def _map_header(n: int) -> bytes:
    if n < 16:
        return bytes((0x80 | n,))
    if n < 1 << 16:
        return b"\xde" + n.to_bytes(2, "big")
    return b"\xdf" + n.to_bytes(4, "big")


def encode_predict_batch_reply(items: list[tuple[str, bytes]]) -> bytes:
    """PredictBatchReply from (robot id, that robot's PredictReply or ErrorReply bytes) pairs."""
    return _batch_bytes("replies", items)


def encode_predict_batch_request(items: list[tuple[str, bytes]]) -> bytes:
    """PredictBatchRequest from (robot id, that robot's PredictRequest bytes) pairs."""
    return _batch_bytes("requests", items)


def encode_observe_batch(items: list[tuple[str, bytes]]) -> bytes:
    """ObserveBatch from (robot id, that robot's Observe bytes) pairs."""
    return _batch_bytes("observations", items)


# --------------------------------------------------------------------------- JSON (admin, fleet)
def _reject_constant(name: str) -> Any:
    raise MessageError("bad_payload", f"JSON payload contains {name}, which is not JSON")


def encode_json(msg: dict[str, Any]) -> bytes:
    """Compact UTF-8 JSON; NaN/Inf are refused (ValueError): they are not JSON."""
    return json.dumps(msg, separators=(",", ":"), allow_nan=False, default=_default).encode()


def decode_json(kind: str | None, data: Any) -> dict[str, Any]:
    """JSON bytes -> message; validated as ``kind`` unless kind is None."""
    if data is None:
        raise MessageError("bad_payload", "empty payload (expected a JSON object)")
    if not isinstance(data, (bytes, bytearray, memoryview)):
        data = bytes(data)
    try:
        msg = json.loads(bytes(data), parse_constant=_reject_constant)
    except MessageError:
        raise
    except (ValueError, UnicodeDecodeError) as exc:
        raise MessageError("bad_payload", f"payload is not JSON: {exc}"[:200]) from None
    if kind is not None:
        validate(kind, msg)
    return msg


__all__ = [
    "VERSION", "MessageError", "PredictRequest", "PredictReply", "Observe", "ErrorReply", "ModelBrief",
    "encode", "unpack", "unpack_large", "decode", "validate",
    "decode_predict_request", "decode_predict_reply", "decode_observe", "decode_error_reply",
    "predict_request", "encode_predict_request", "predict_reply", "encode_predict_reply", "observe", "encode_observe",
    "error_reply", "error_of", "encode_error", "encode_json", "decode_json",
    "decode_predict_batch_request", "decode_predict_batch_reply", "decode_observe_batch",
    "check_predict_request_item", "check_observe_item", "check_reply_item",
    "encode_predict_batch_request", "encode_predict_batch_reply", "encode_observe_batch",
]


# --------------------------------------------------------------------------- recorder (issue 5)
def encoder() -> Any:
    """A reusable msgpack encoder (same bytes as :func:`encode`) for ONE thread: a Packer is not
    thread-safe, and reusing it saves time per message (the MCAP recorder's writer thread)."""
    return msgpack.Packer(**_packer_opts).pack
