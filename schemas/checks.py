"""Fast hand-written validators, one per message of the wire contract.

They accept and reject exactly what the JSON Schemas in this folder accept and reject
(tests/test_schemas.py proves it with hypothesis against ``jsonschema``), but cost a few µs: plain
``type(x) is ...`` tests, no schema interpreter. They run on decoded msgpack/JSON data, i.e. plain
dict/list/str/int/float/bool/None (numpy scalars and tuples are not wire types).

A validator raises :class:`MessageError` and names the offending field path (``v_des[2]``,
``model.samples``, ``robots[0].robot``). Codes: ``bad_payload`` when the message is not a map,
``bad_version`` when ``v`` is missing or not 1, ``bad_field`` otherwise.

Shape only: a message cannot know how many axes a robot has, so per-robot lengths are the
server's check.
"""
from __future__ import annotations

import re
import reprlib
import sys
from typing import Any, Callable

from ffcomp.schemas.errors import ERROR_CODES, MessageError

Check = Callable[[Any, str], None]
"""(value, field path) -> None; raises MessageError("bad_field")"""

_FMAX = sys.float_info.max
_MISSING = object()
MAX_AXES = 64
MAX_STATE = 192
INT_MAX = 2**63 - 1
"""the largest integer ("count", e.g. seq) the contract accepts: every side can hold it in an int64
(msgpack and numpy cannot carry 1e308 or 2.0**64 as an integer)"""

# A hostile message can nest lists ~1000 deep inside msgpack's limit: a plain repr() of that
# raises RecursionError. reprlib stops at a few levels and items, whatever the depth.
_repr = reprlib.Repr()
_repr.maxlevel, _repr.maxlist, _repr.maxdict, _repr.maxtuple = 3, 8, 8, 8
_repr.maxstring, _repr.maxother, _repr.maxlong = 60, 60, 60


def _show(value: Any) -> str:
    r = _repr.repr(value) if type(value) in (list, dict, tuple) else repr(value)
    return r if len(r) <= 60 else r[:57] + "..."


def fail(path: str, what: str, value: Any = _MISSING) -> None:
    got = "" if value is _MISSING else f", got {_show(value)}"
    raise MessageError("bad_field", f"field {path} {what}{got}", field=path)


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


# --------------------------------------------------------------------------- scalars
def is_finite_number(x: Any) -> bool:
    t = type(x)
    if t is float:
        return x - x == 0.0  # nan - nan and inf - inf are nan
    return t is int and -_FMAX <= x <= _FMAX


def finite(x: Any, path: str) -> None:
    if not is_finite_number(x):
        fail(path, "must be a finite number", x)


def nonneg_finite(x: Any, path: str) -> None:
    if not is_finite_number(x) or x < 0:
        fail(path, "must be a finite number >= 0", x)


def is_int(x: Any) -> bool:
    """JSON Schema "integer": an int (not bool) or a float with an integral value."""
    t = type(x)
    return t is int or (t is float and x.is_integer())


def is_count(x: Any) -> bool:
    """A "count" of the schemas: an integer in 0..INT_MAX (an integral float too, e.g. 7.0)."""
    return is_int(x) and 0 <= x <= INT_MAX


def count(x: Any, path: str) -> None:
    if not is_count(x):
        fail(path, f"must be an integer in 0..{INT_MAX}", x)


def positive_int(x: Any, path: str) -> None:
    if not (is_int(x) and x >= 1):
        fail(path, "must be an integer >= 1", x)


def boolean(x: Any, path: str) -> None:
    if type(x) is not bool:
        fail(path, "must be true or false", x)


def const_true(x: Any, path: str) -> None:
    if x is not True:
        fail(path, "must be true", x)


def string(x: Any, path: str) -> None:
    if type(x) is not str:
        fail(path, "must be a string", x)


def enum(values: tuple[str, ...]) -> Check:
    allowed = frozenset(values)

    def check(x: Any, path: str) -> None:
        if type(x) is not str or x not in allowed:
            fail(path, f"must be one of {', '.join(values)}", x)

    return check


def pattern(regex: str, described: str) -> Check:
    compiled = re.compile(regex)

    def check(x: Any, path: str) -> None:
        if type(x) is not str or compiled.fullmatch(x) is None:
            fail(path, f"must be a string matching {described}", x)

    return check


robot_id = pattern(r"[A-Za-z0-9_-]{1,64}", "^[A-Za-z0-9_-]{1,64}$")
event_name = pattern(r"[a-z][a-z0-9_]{0,31}", "^[a-z][a-z0-9_]{0,31}$")
error_code = enum(ERROR_CODES)


def open_object(x: Any, path: str) -> None:
    if type(x) is not dict:
        fail(path, "must be a map", x)


def nullable(check: Check) -> Check:
    def nullable_check(x: Any, path: str) -> None:
        if x is not None:
            check(x, path)

    return nullable_check


# --------------------------------------------------------------------------- arrays
def vector(lo: int, hi: int) -> Check:
    """A list of lo..hi finite numbers."""

    def check(v: Any, path: str) -> None:
        if type(v) is not list:
            fail(path, f"must be a list of {lo}..{hi} finite numbers", v)
        n = len(v)
        if n < lo or n > hi:
            fail(path, f"must have {lo}..{hi} values, has {n}")
        for x in v:
            t = type(x)
            if t is float:
                if x - x == 0.0:
                    continue
            elif t is int and -_FMAX <= x <= _FMAX:
                continue
            i = _index_of_bad(v)
            fail(f"{path}[{i}]", "must be a finite number", v[i])

    return check


def _index_of_bad(v: list) -> int:
    for i, x in enumerate(v):
        if not is_finite_number(x):
            return i
    return -1


def array_of(item: Check, lo: int = 0, hi: int | None = None) -> Check:
    def check(v: Any, path: str) -> None:
        if type(v) is not list:
            fail(path, "must be a list", v)
        if len(v) < lo or (hi is not None and len(v) > hi):
            fail(path, f"must have {lo}..{hi if hi is not None else 'any'} items, has {len(v)}")
        for i, x in enumerate(v):
            item(x, f"{path}[{i}]")

    return check


# --------------------------------------------------------------------------- objects
def _check_keys(m: dict, allowed: frozenset, path: str) -> None:
    unknown = [k for k in m if k not in allowed]
    if unknown:
        names = ", ".join(_show(_join(path, k) if type(k) is str else k) for k in unknown[:8])
        raise MessageError("bad_field", f"unknown field(s) {names}; allowed: {', '.join(sorted(allowed))}",
                           field=_join(path, str(unknown[0])))


def obj(required: dict[str, Check], optional: dict[str, Check] | None = None) -> Check:
    """A closed map (additionalProperties: false) with these required and optional fields."""
    optional = optional or {}
    allowed = frozenset(required) | frozenset(optional)
    req = tuple(required.items())
    opt = tuple(optional.items())

    def check(m: Any, path: str) -> None:
        if type(m) is not dict:
            fail(path, "must be a map", m)
        if not allowed.issuperset(m):
            _check_keys(m, allowed, path)
        for k, c in req:
            x = m.get(k, _MISSING)
            if x is _MISSING:
                fail(_join(path, k), "is missing")
            c(x, _join(path, k))
        for k, c in opt:
            x = m.get(k, _MISSING)
            if x is not _MISSING:
                c(x, _join(path, k))

    return check


def message(required: dict[str, Check], optional: dict[str, Check] | None = None) -> Callable[[Any], None]:
    """A top-level message: a map whose ``v`` is 1, then the fields (as :func:`obj`)."""
    optional = optional or {}
    allowed = frozenset(required) | frozenset(optional) | {"v"}
    req = tuple(required.items())
    opt = tuple(optional.items())

    def check(m: Any) -> None:
        if type(m) is not dict:
            raise MessageError("bad_payload", f"payload must be a map, got {type(m).__name__}")
        v = m.get("v", _MISSING)
        if v is _MISSING:
            raise MessageError("bad_version", "missing schema version field 'v' (this side speaks v=1)", field="v")
        if not ((type(v) is int or type(v) is float) and v == 1):
            raise MessageError("bad_version", f"unsupported schema version v={_show(v)} (this side speaks v=1)", field="v")
        if not allowed.issuperset(m):
            _check_keys(m, allowed, "")
        for k, c in req:
            x = m.get(k, _MISSING)
            if x is _MISSING:
                fail(k, "is missing")
            c(x, k)
        for k, c in opt:
            x = m.get(k, _MISSING)
            if x is not _MISSING:
                c(x, k)

    return check


# --------------------------------------------------------------------------- the messages
axes = vector(1, MAX_AXES)
extra_vec = vector(0, MAX_AXES)
state_vec = vector(1, MAX_STATE)
error_rms = vector(0, MAX_AXES)

COUNTERS = obj({k: count for k in ("predicts", "observes", "paired", "unpaired", "dropped", "errors")})
GUARD = nullable(obj({k: error_rms for k in ("gain", "rms_uncompensated", "rms_full_model", "evidence")},
                     {"changes": array_of(count, 0, MAX_AXES)}))
CLIPS = obj({"error_clipped": array_of(count, 0, MAX_AXES), "label_clipped": array_of(count, 0, MAX_AXES),
             "prediction_clipped": nullable(array_of(count, 0, MAX_AXES))})

# The two messages of the hot path get hand-inlined checks (faster than the combinators);
# the generic versions stay as their reference and the property test covers both.
_PREDICT_REQUEST_FIELDS = frozenset(("v", "t", "seq", "v_des", "a_des", "extra"))
_OBSERVE_FIELDS = frozenset(("v", "t", "v_meas", "seq", "fallbacks", "held"))
MAX_FALLBACKS = 64  # seqs one Observe may report as not applied, and pairs as held (docs/wire.md)
_generic_predict_request = message(
    {"t": finite, "seq": count, "v_des": axes},
    {"a_des": nullable(axes), "extra": nullable(extra_vec)},
)
_generic_observe = message({"t": finite, "v_meas": axes},
                           {"seq": nullable(count), "fallbacks": array_of(count, 0, MAX_FALLBACKS),
                            "held": array_of(array_of(count, 2, 2), 0, MAX_FALLBACKS)})


def _fast_vector(v: Any, lo: int) -> bool:
    """True if v is a list of lo..MAX_AXES finite numbers (the common all-float case inlined)."""
    if type(v) is not list or not lo <= len(v) <= MAX_AXES:
        return False
    for x in v:
        if type(x) is float:
            if x - x != 0.0:
                return False
        elif type(x) is not int or not -_FMAX <= x <= _FMAX:
            return False
    return True


def _fast_counts(v: Any) -> bool:
    """True if v is a list of at most MAX_FALLBACKS integers >= 0."""
    if type(v) is not list or len(v) > MAX_FALLBACKS:
        return False
    for x in v:
        if not is_count(x):
            return False
    return True


def _fast_pairs(v: Any) -> bool:
    """True if v is a list of at most MAX_FALLBACKS [count, count] pairs."""
    if type(v) is not list or len(v) > MAX_FALLBACKS:
        return False
    for x in v:
        if type(x) is not list or len(x) != 2 or not is_count(x[0]) or not is_count(x[1]):
            return False
    return True


def check_predict_request(m: Any) -> None:
    if (
        type(m) is dict
        and m.get("v") == 1 and type(m["v"]) in (int, float)
        and _PREDICT_REQUEST_FIELDS.issuperset(m)
        and is_finite_number(m.get("t", _MISSING))
        and is_count(m.get("seq", _MISSING))
        and _fast_vector(m.get("v_des"), 1)
        and ((a := m.get("a_des")) is None or _fast_vector(a, 1))
        and ((e := m.get("extra")) is None or _fast_vector(e, 0))
    ):
        return
    _generic_predict_request(m)  # rejects it with the precise error
    raise AssertionError("fast and generic predict_request checks disagree")  # pragma: no cover


def check_observe(m: Any) -> None:
    if (
        type(m) is dict
        and m.get("v") == 1 and type(m["v"]) in (int, float)
        and _OBSERVE_FIELDS.issuperset(m)
        and is_finite_number(m.get("t", _MISSING))
        and _fast_vector(m.get("v_meas"), 1)
        and ((s := m.get("seq")) is None or is_count(s))
        and ((f := m.get("fallbacks", _MISSING)) is _MISSING or _fast_counts(f))
        and ((h := m.get("held", _MISSING)) is _MISSING or _fast_pairs(h))
    ):
        return
    _generic_observe(m)
    raise AssertionError("fast and generic observe checks disagree")  # pragma: no cover


MAX_BATCH = 64  # robots per batch message


def robot_map(x: Any, path: str) -> None:
    """The envelope of a batch: 1..MAX_BATCH robot ids, each mapped to a map (the item is checked
    on its own, as its own message kind, so that one bad robot does not fail the others)."""
    if type(x) is not dict:
        fail(path, "must be a map of robot id to message", x)
    if not 1 <= len(x) <= MAX_BATCH:
        fail(path, f"must name 1 to {MAX_BATCH} robots", f"{len(x)} robots")
    for rid, item in x.items():
        robot_id(rid, f"{path} key")
        if type(item) is not dict:
            fail(f"{path}.{rid}", "must be a map", item)


def item_map(x: Any, path: str) -> None:
    """The envelope of an ObserveBatch: 1..MAX_BATCH string keys. Both the keys (robot ids) and the
    items are checked one by one by the server, so that one bad robot is refused alone (a put has
    no reply to carry a per-robot answer; the errors keys do)."""
    if type(x) is not dict:
        fail(path, "must be a map of robot id to message", x)
    if not 1 <= len(x) <= MAX_BATCH:
        fail(path, f"must name 1 to {MAX_BATCH} robots", f"{len(x)} robots")
    for rid in x:
        if type(rid) is not str:
            fail(f"{path} key", "must be a string", rid)


VALIDATORS: dict[str, Callable[[Any], None]] = {
    "predict_request": check_predict_request,
    "predict_reply": message(
        {
            "seq": count, "t": finite, "delta_v": axes, "v_cmd": axes, "compensating": boolean,
            "model": obj({"samples": count, "model_size": count, "frozen": boolean}),
        }
    ),
    "error_reply": message({"code": error_code, "message": string}, {"seq": nullable(count)}),
    "observe": check_observe,
    "admin_info": message(
        {
            "robot": robot_id, "class": string, "learner": string, "params": open_object,
            "settings": open_object, "samples": count, "updates": count, "model_size": count,
            "frozen": boolean, "error_rms": error_rms, "counters": COUNTERS, "learner_summary": open_object,
        },
        {"compensating": boolean, "recorder": open_object, "guard": GUARD, "clips": CLIPS, "delay": open_object,
         "pairing": open_object},
    ),
    "admin_ack": message(
        {"robot": robot_id, "op": enum(("reset", "freeze", "unfreeze", "snapshot")), "ok": const_true},
        {"detail": open_object},
    ),
    "admin_config": message(
        {
            "robot": robot_id, "class": string,
            "config": obj(
                {"learner": string, "params": open_object, "settings": open_object,
                 "tau": nonneg_finite, "tolerance": nonneg_finite},
                {"history": positive_int, "tau_auto": boolean},
            ),
        }
    ),
    "fleet_listing": message(
        {
            "server": string,
            "robots": array_of(obj({
                "robot": robot_id, "class": string, "learner": string, "samples": count,
                "model_size": count, "frozen": boolean, "error_rms": error_rms,
            })),
        },
        {"total": count, "offset": count, "limit": count, "servers": array_of(robot_id, 0, 1024),
         "conflicts": array_of(robot_id, 0, 1024)},
    ),
    "sample": message(
        {
            "n": positive_int, "t_cmd": finite, "t_meas": finite, "seq": count, "state": state_vec,
            "delta_v": axes, "v_meas": axes, "label": axes, "error": axes, "learned": boolean,
        }
    ),
    "summary": message(
        {
            "robot": robot_id, "samples": count, "updates": count, "model_size": count, "frozen": boolean,
            "error_rms": error_rms, "counters": COUNTERS,
        },
        {"compensating": boolean, "learner_summary": open_object, "guard": GUARD, "clips": CLIPS},
    ),
    "event": message({"event": event_name}, {"message": string, "detail": open_object}),
    "predict_batch_request": message({"requests": robot_map}),
    "predict_batch_reply": message({"replies": robot_map}),
    "observe_batch": message({"observations": item_map}),
}


def validate(kind: str, msg: Any) -> Any:
    """Check ``msg`` against message ``kind``; returns it unchanged or raises MessageError."""
    try:
        check = VALIDATORS[kind]
    except KeyError:
        raise KeyError(f"unknown message kind {kind!r}; known: {', '.join(VALIDATORS)}") from None
    check(msg)
    return msg
