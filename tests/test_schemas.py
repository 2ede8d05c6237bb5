"""The hand-written checks of schemas.checks accept/reject exactly what the JSON Schemas do.

Hypothesis generates valid messages of every kind, then mutates them (replace a value anywhere by
something tricky: bool for number, NaN/Inf, 1.0 for an integer, huge ints, strings, nested
containers; delete a field; add an unknown field; grow or shrink an array; replace the whole
message), and asserts that ``jsonschema`` (Draft 2020-12) and the hand-written check agree, both on
the Python object and after a msgpack round trip through the codec.
"""
from __future__ import annotations

import copy
import math
import sys

import jsonschema
import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ffcomp.schemas import codec, json_schema, keys, schema_bytes, schema_names
from ffcomp.schemas.checks import validate
from ffcomp.schemas.errors import ERROR_CODES, MessageError

VALIDATORS = {name: jsonschema.Draft202012Validator(json_schema(name)) for name in schema_names()}

# ----------------------------------------------------------------------------- strategies
finite = st.floats(allow_nan=False, allow_infinity=False) | st.integers(-(10**6), 10**6)
count = st.integers(0, 2**63 - 1) | st.integers(0, 1000).map(float)
boolean = st.booleans()
text = st.text(max_size=12)
ID_CHARS = "abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-"
robot_id = st.text(alphabet=ID_CHARS, min_size=1, max_size=64)
json_leaf = st.none() | st.booleans() | st.integers(-100, 100) | st.floats(allow_nan=False, allow_infinity=False) | text
open_obj = st.dictionaries(text, st.recursive(json_leaf, lambda c: st.lists(c, max_size=3) | st.dictionaries(text, c, max_size=3), max_leaves=6), max_size=4)


def vec(lo: int, hi: int) -> st.SearchStrategy:
    # short lists; the "resize" mutation reaches the length limits (64, 192) and one past them
    return st.lists(finite, min_size=lo, max_size=min(hi, 8))


def msg(required: dict, optional: dict | None = None) -> st.SearchStrategy:
    return st.fixed_dictionaries({"v": st.just(1), **required}, optional=optional or {})


axes = vec(1, 64)
rms = vec(0, 64)
counters = st.fixed_dictionaries({k: count for k in ("predicts", "observes", "paired", "unpaired", "dropped", "errors")})

VALID = {
    "predict_request": msg({"t": finite, "seq": count, "v_des": axes},
                           {"a_des": st.none() | axes, "extra": st.none() | vec(0, 64)}),
    "predict_reply": msg({"seq": count, "t": finite, "delta_v": axes, "v_cmd": axes, "compensating": boolean,
                          "model": st.fixed_dictionaries({"samples": count, "model_size": count, "frozen": boolean})}),
    "error_reply": msg({"code": st.sampled_from(ERROR_CODES), "message": text}, {"seq": st.none() | count}),
    "observe": msg({"t": finite, "v_meas": axes}, {"seq": st.none() | count,
                                                   "fallbacks": st.lists(count, max_size=6),
                                                   "held": st.lists(st.lists(count, min_size=2, max_size=2), max_size=6)}),
    "admin_info": msg({"robot": robot_id, "class": text, "learner": text, "params": open_obj, "settings": open_obj,
                       "samples": count, "updates": count, "model_size": count, "frozen": boolean,
                       "error_rms": rms, "counters": counters, "learner_summary": open_obj},
                      {"compensating": boolean, "delay": open_obj, "pairing": open_obj}),
    "admin_ack": msg({"robot": robot_id, "op": st.sampled_from(["reset", "freeze", "unfreeze", "snapshot"]),
                      "ok": st.just(True)}, {"detail": open_obj}),
    "admin_config": msg({"robot": robot_id, "class": text,
                         "config": st.fixed_dictionaries(
                             {"learner": text, "params": open_obj, "settings": open_obj,
                              "tau": st.floats(0, 10), "tolerance": st.floats(0, 1)},
                             optional={"history": st.integers(1, 10**6), "tau_auto": boolean})}),
    "fleet_listing": msg({"server": text, "robots": st.lists(st.fixed_dictionaries({
        "robot": robot_id, "class": text, "learner": text, "samples": count, "model_size": count,
        "frozen": boolean, "error_rms": rms}), max_size=3)}, {"total": count, "offset": count, "limit": count}),
    "sample": msg({"n": st.integers(1, 2**40), "t_cmd": finite, "t_meas": finite, "seq": count,
                   "state": vec(1, 192), "delta_v": axes, "v_meas": axes, "label": axes, "error": axes,
                   "learned": boolean}),
    "summary": msg({"robot": robot_id, "samples": count, "updates": count, "model_size": count, "frozen": boolean,
                    "error_rms": rms, "counters": counters},
                   {"compensating": boolean, "learner_summary": open_obj}),
    "event": msg({"event": st.builds(lambda a, b: a + b, st.sampled_from("abcxyz"),
                                     st.text(alphabet="abz09_", max_size=31))},
                 {"message": text, "detail": open_obj}),
}
# batch envelopes: robot id -> any map (each item is checked later as its own message kind)
VALID |= {
    "predict_batch_request": msg({"requests": st.dictionaries(robot_id, VALID["predict_request"] | open_obj,
                                                              min_size=1, max_size=4)}),
    "predict_batch_reply": msg({"replies": st.dictionaries(robot_id, VALID["predict_reply"] | VALID["error_reply"],
                                                           min_size=1, max_size=4)}),
    "observe_batch": msg({"observations": st.dictionaries(robot_id, VALID["observe"], min_size=1, max_size=4)}),
}

TRICKY = st.sampled_from([
    None, True, False, 0, 1, -1, 1.0, 0.5, -0.0, 2.0, 7.5, float("nan"), float("inf"), float("-inf"),
    2**63, 2**63 - 1, 2.0**63, 2.0**64, 1e308, 2**64 + 1, 10**400, -(10**400), sys.float_info.max, -sys.float_info.max, 1e-320, "", "1", "x\n",
    "robot-1\n", "ab*", "a" * 65, b"bytes", [], [1.0], [float("nan")], [True], {}, {"v": 1}, [[1.0]],
])
anything = TRICKY | st.recursive(json_leaf | st.floats() | st.binary(max_size=4),
                                 lambda c: st.lists(c, max_size=4) | st.dictionaries(text, c, max_size=3),
                                 max_leaves=8)


def _containers(obj, path=()):
    """Every (path, container) inside obj, the root included."""
    out = [(path, obj)] if isinstance(obj, (dict, list)) else []
    items = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, list) else ()
    for k, v in items:
        out += _containers(v, path + (k,))
    return out


@st.composite
def mutated(draw, kind: str):
    m = copy.deepcopy(draw(VALID[kind]))
    op = draw(st.sampled_from(["replace", "replace", "replace", "delete", "add", "resize", "root", "none"]))
    if op == "root":
        return draw(anything)
    if op == "none":
        return m
    path, box = draw(st.sampled_from(_containers(m)))
    if op == "add":
        if isinstance(box, dict):
            box[draw(st.sampled_from(["typo", "v_dess", "V", "seq", "extra", "x"]))] = draw(anything)
        else:
            box.append(draw(anything))
        return m
    if op == "resize":
        if isinstance(box, list):
            n = draw(st.sampled_from([0, 1, 63, 64, 65, 191, 192, 193]) | st.integers(0, 10))
            fill = box[0] if box else draw(finite)
            box[:] = (box + [fill] * n)[:n]
        return m
    if not box:
        return m
    key = draw(st.sampled_from(sorted(box) if isinstance(box, dict) else range(len(box))))
    if op == "delete":
        del box[key]
    else:
        box[key] = draw(anything)
    return m


def _hand_ok(kind: str, m) -> bool:
    try:
        validate(kind, m)
        return True
    except MessageError as err:
        assert err.code in ERROR_CODES and err.message
        return False


def _msgpack_ok(kind: str, m) -> bool | None:
    """Decode through the codec; None if the object cannot be msgpack-encoded (e.g. ints >= 2**64)."""
    try:
        data = msgpack.packb(m, use_bin_type=True)
    except (OverflowError, TypeError, ValueError):
        return None
    try:
        codec.decode(kind, data)
        return True
    except MessageError:
        return False


@pytest.mark.parametrize("kind", schema_names())
def test_schema_files_are_valid_draft_2020_12(kind: str) -> None:
    schema = json_schema(kind)
    jsonschema.Draft202012Validator.check_schema(schema)
    assert schema["properties"]["v"]["const"] == 1 and "v" in schema["required"]
    assert schema["additionalProperties"] is False
    assert schema_bytes(kind).startswith(b"{")


@pytest.mark.parametrize("kind", schema_names())
@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(data=st.data())
def test_hand_checks_agree_with_json_schema(kind: str, data) -> None:
    m = data.draw(mutated(kind))
    want = VALIDATORS[kind].is_valid(m)
    assert _hand_ok(kind, m) == want, f"hand check disagrees with jsonschema ({want=}) on {m!r}"
    via_msgpack = _msgpack_ok(kind, m)
    if via_msgpack is not None:
        # msgpack turns bytes keys/values into bytes and keeps floats/ints/None: the verdict must hold
        assert via_msgpack == VALIDATORS[kind].is_valid(msgpack.unpackb(msgpack.packb(m, use_bin_type=True)))


@pytest.mark.parametrize("kind", schema_names())
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_generated_valid_messages_are_valid(kind: str, data) -> None:
    """Guards the generator: without valid inputs the agreement test would only see rejections."""
    m = data.draw(VALID[kind])
    assert VALIDATORS[kind].is_valid(m) and _hand_ok(kind, m)


# ----------------------------------------------------------------------------- targeted cases
GOOD_REQ = {"v": 1, "t": 12.5, "seq": 3, "v_des": [0.5, 0.0, 1.0], "a_des": [0.0, 0.0, 0.0]}


@pytest.mark.parametrize("change, code, names", [
    ({"v_des": [0.5, float("nan"), 1.0]}, "bad_field", "v_des[1]"),
    ({"v_des": [0.5, float("inf"), 1.0]}, "bad_field", "v_des[1]"),
    ({"v_des": [True, 0.0, 1.0]}, "bad_field", "v_des[0]"),
    ({"v_des": []}, "bad_field", "v_des"),
    ({"v_des": "fast"}, "bad_field", "v_des"),
    ({"t": None}, "bad_field", "t"),
    ({"t": False}, "bad_field", "t"),
    ({"seq": -1}, "bad_field", "seq"),
    ({"seq": 1.5}, "bad_field", "seq"),
    ({"a_des": [0.0, "x", 0.0]}, "bad_field", "a_des[1]"),
    ({"vdes": [1.0]}, "bad_field", "vdes"),
    ({"v": 2}, "bad_version", "v"),
    ({"v": "1"}, "bad_version", "v"),
    ({"v": True}, "bad_version", "v"),
])
def test_predict_request_errors_name_the_field(change: dict, code: str, names: str) -> None:
    m = {**GOOD_REQ, **change}
    assert not VALIDATORS["predict_request"].is_valid(m)
    with pytest.raises(MessageError) as exc:
        codec.decode_predict_request(codec.encode(m))
    assert exc.value.code == code
    assert names in str(exc.value)
    if code == "bad_field" and "seq" not in change:
        assert exc.value.seq == 3  # the seq is echoed so that the client can match the error


@pytest.mark.parametrize("seq", [1e308, 2.0**64, 2.0**63, 2**63])
@pytest.mark.parametrize("kind", ["predict_request", "observe"])
def test_integers_beyond_int64_are_bad_field(kind: str, seq: float) -> None:
    """An integral float is a JSON-Schema integer: 1e308 passed and then broke the reply (OverflowError)."""
    m = {**GOOD_REQ, "seq": seq} if kind == "predict_request" else {"v": 1, "t": 1.0, "v_meas": [0.0], "seq": seq}
    assert not VALIDATORS[kind].is_valid(m)
    with pytest.raises(MessageError) as exc:
        codec.decode(kind, codec.encode(m))
    assert exc.value.code == "bad_field" and exc.value.field == "seq" and exc.value.seq is None
    ok = {**m, "seq": 2**63 - 1}
    assert VALIDATORS[kind].is_valid(ok) and codec.decode(kind, codec.encode(ok))["seq"] == 2**63 - 1


@pytest.mark.parametrize("field", ["v_des", "a_des", "extra"])
def test_deeply_nested_values_are_bad_field(field: str) -> None:
    """~1000 levels fit msgpack's limit; the error message's repr of them raised RecursionError."""
    deep: list = [0.0]
    for _ in range(1000):
        deep = [deep]
    for value in (deep, [0.5, deep, 0.0], {"x": deep}):
        with pytest.raises(MessageError) as exc:
            codec.decode_predict_request(codec.encode({**GOOD_REQ, field: value}))
        assert exc.value.code == "bad_field" and exc.value.field.startswith(field)
        assert len(exc.value.message) < 300


def test_missing_fields_and_version_and_payload() -> None:
    for field in ("t", "seq", "v_des"):
        m = {k: v for k, v in GOOD_REQ.items() if k != field}
        with pytest.raises(MessageError, match=f"field {field} is missing") as exc:
            codec.decode_predict_request(codec.encode(m))
        assert exc.value.code == "bad_field"
    with pytest.raises(MessageError) as exc:
        codec.decode_predict_request(codec.encode({k: v for k, v in GOOD_REQ.items() if k != "v"}))
    assert exc.value.code == "bad_version"
    for payload in (b"", b"\xc1", b"\x93\x01\x02\x03", b"not msgpack at all", codec.encode([1, 2]) + b"x", None):
        with pytest.raises(MessageError) as exc:
            codec.decode_predict_request(payload)
        assert exc.value.code == "bad_payload"


def test_integral_float_seq_becomes_int_and_lists_stay_lists() -> None:
    out = codec.decode_predict_request(codec.encode({**GOOD_REQ, "seq": 9.0}))
    assert out["seq"] == 9 and type(out["seq"]) is int
    assert out["v_des"] == [0.5, 0.0, 1.0]


def test_builders_round_trip_and_numpy_arrays_encode() -> None:
    import numpy as np

    b = codec.encode_predict_request(1.0, 4, np.array([0.1, 0.2]), a_des=None, extra=np.array([0.3]))
    assert codec.decode_predict_request(b) == {"v": 1, "t": 1.0, "seq": 4, "v_des": [0.1, 0.2], "extra": [0.3]}
    rep = codec.predict_reply(4, 1.0, np.zeros(2), np.ones(2), True, 10, 3, False)
    assert codec.decode_predict_reply(codec.encode(rep)) == rep
    obs = codec.encode_observe(1.1, [0.1, 0.2], seq=4)
    assert codec.decode_observe(obs)["seq"] == 4
    assert codec.encode({"x": np.float64(1.5), "n": np.int64(3)}) == codec.encode({"x": 1.5, "n": 3})


def test_error_reply_decodes_from_msgpack_and_json() -> None:
    e = codec.error_reply("bad_field", "field v_des[0] must be a finite number", seq=5)
    assert codec.decode_error_reply(codec.encode(e)) == e
    assert codec.decode_error_reply(codec.encode_json(e)) == e
    with pytest.raises(MessageError):
        codec.decode_error_reply(b"Timeout")
    with pytest.raises(ValueError):
        codec.error_reply("no_such_code", "x")


def test_json_rejects_nan_both_ways() -> None:
    with pytest.raises(ValueError):
        codec.encode_json({"v": 1, "x": float("nan")})
    with pytest.raises(MessageError) as exc:
        codec.decode_json(None, b'{"v": 1, "x": NaN}')
    assert exc.value.code == "bad_payload"


def test_robot_ids_and_keys() -> None:
    assert keys.predict_key("bot_1-A") == "ffcomp/robot/bot_1-A/predict"
    assert keys.admin_key("r1", "info", prefix="lab/ffc") == "lab/ffc/robot/r1/admin/info"
    assert keys.fleet_key() == "ffcomp/fleet" and keys.server_token_key("s1") == "ffcomp/server/s1"
    assert keys.split_robot_key("ffcomp/robot/r1/admin/info") == ("r1", "admin/info")
    for bad in ("", "a" * 65, "r 1", "r/1", "*", "**", "r1\n", "é"):
        assert not keys.is_robot_id(bad)
        with pytest.raises(MessageError) as exc:
            keys.predict_key(bad)
        assert exc.value.code == "bad_robot_id"
        pattern_ok = VALIDATORS["admin_ack"].is_valid({"v": 1, "robot": bad, "op": "reset", "ok": True})
        assert pattern_ok is False
    with pytest.raises(MessageError) as exc:
        keys.split_robot_key("ffcomp/robot/*/predict")
    assert exc.value.code == "bad_robot_id"
    with pytest.raises(MessageError) as exc:
        keys.admin_key("r1", "explode")
    assert exc.value.code == "unknown_op"
    for bad_prefix in ("", "a//b", "a/*", "x$y"):
        with pytest.raises(ValueError):
            keys.check_prefix(bad_prefix)


def test_nan_is_rejected_by_the_schema_itself() -> None:
    """The schema trick (not {minimum 1, maximum 0}) rejects NaN in a standard validator."""
    assert not VALIDATORS["observe"].is_valid({"v": 1, "t": math.nan, "v_meas": [1.0]})
    assert not VALIDATORS["observe"].is_valid({"v": 1, "t": 1.0, "v_meas": [-math.inf]})
    assert VALIDATORS["observe"].is_valid({"v": 1, "t": 1.0, "v_meas": [1e308, -0.0]})
