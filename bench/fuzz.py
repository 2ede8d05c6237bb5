"""Hostile input against a real server, and the checks that nothing it did went wrong.

What an outsider can send, from the schemas alone, to every key the server serves: random and
truncated bytes, wrong types, NaN/±Inf/huge values, wrong lengths, multi-MB payloads, deep
nesting, unknown and missing fields, seq and time attacks, hostile robot ids (wildcards, `$`,
`..`, 10 k characters, unicode), floods of new ids and bursts. Cases are drawn with hypothesis
(``tests/test_fuzz.py``: a fixed budget on every test run; ``FFCOMP_FUZZ_EXAMPLES=11000`` for the
long run, see README). After each case a probe robot, trained and frozen beforehand, must answer
bit for bit as before and in time, and no reply may carry the code ``internal``.
"""
from __future__ import annotations

import math
import reprlib
import time
from dataclasses import dataclass, field
from typing import Any

import msgpack
from hypothesis import strategies as st

from ffcomp.schemas import codec, keys

PROBE = "fuzzprobe"
PROBE_V = ([0.4, 0.1, 0.5], [-0.3, 0.6, -1.0], [1.2, -0.8, 2.0])
PROBE_P99_LIMIT_S = 0.005

# ----------------------------------------------------------------------------- hostile values
_HUGE = st.sampled_from([1e154, 1.5e154, 1e200, 1e308, -1e308, 1.7976931348623157e308, 2.0 ** 64, -(2.0 ** 63) - 1e5])
_ODD_FLOATS = st.one_of(st.floats(allow_nan=True, allow_infinity=True), _HUGE, st.sampled_from([math.nan, math.inf, -math.inf, -0.0, 5e-324]))
_ODD_INTS = st.one_of(st.integers(min_value=-(2 ** 64), max_value=2 ** 64 - 1), st.sampled_from([2 ** 63, 2 ** 64 - 1, -(2 ** 63) - 1]))
_SCALAR = st.one_of(st.none(), st.booleans(), _ODD_INTS, _ODD_FLOATS, st.text(max_size=40), st.binary(max_size=40))
_ANY = st.recursive(_SCALAR, lambda inner: st.one_of(st.lists(inner, max_size=6),
                                                     st.dictionaries(st.text(max_size=12), inner, max_size=6)),
                    max_leaves=25)


def _vector(n_ok: int = 3) -> st.SearchStrategy:
    return st.one_of(st.lists(_ODD_FLOATS, min_size=n_ok, max_size=n_ok), st.lists(_ODD_FLOATS, max_size=70),
                     st.lists(_SCALAR, max_size=5), _SCALAR)


def _nested(depth: int) -> Any:
    v: Any = [0.1, 0.2, 0.3]
    for _ in range(depth):
        v = [v]
    return v


_FIELD_VALUES = {
    "v": st.one_of(st.just(1), _SCALAR), "t": st.one_of(_ODD_FLOATS, _SCALAR, st.just(1e9)),
    "seq": st.one_of(_ODD_INTS, _ODD_FLOATS, _SCALAR), "v_des": _vector(), "a_des": _vector(),
    "extra": _vector(2), "v_meas": _vector(),
}


@st.composite
def message(draw: Any, fields: tuple[str, ...]) -> dict[str, Any]:
    """A map built around a valid message's fields: some values hostile, some fields missing, some unknown."""
    base = {"v": 1, "t": 12.5, "seq": 7, "v_des": [0.3, 0.1, 0.2], "a_des": [0.0, 0.0, 0.0], "v_meas": [0.3, 0.1, 0.2]}
    out: dict[str, Any] = {}
    for name in fields:
        choice = draw(st.integers(0, 9))
        if choice <= 4:
            out[name] = base[name] if name in base else draw(_FIELD_VALUES[name])
        elif choice <= 8:
            out[name] = draw(_FIELD_VALUES.get(name, _ANY))
        # 9: missing
    if draw(st.booleans()):
        out.update(draw(st.dictionaries(st.text(min_size=1, max_size=10), _ANY, max_size=3)))
    if draw(st.integers(0, 19)) == 0:
        out[draw(st.sampled_from(("v_des", "v_meas")))] = _nested(draw(st.sampled_from((50, 500, 1000, 5000))))
    return out


def _packed(obj: Any) -> bytes:
    """msgpack of ``obj``; what msgpack cannot encode (ints beyond 64 bits, very deep nesting)
    becomes an invalid msgpack byte and a bounded repr: still a hostile payload."""
    try:
        return msgpack.packb(obj, use_bin_type=True)
    except (OverflowError, TypeError, ValueError, RecursionError):
        return b"\xc1" + reprlib.repr(obj).encode()


_ROBOT_IDS = st.one_of(
    st.sampled_from(["ok-robot", "*", "**", "$*", "a$*", "..", "a/b", "", " ", "x" * 65, "y" * 10_000, "ünï",
                     "robot\n", "fuzzprobe/..", "a?b", "#", "robot#1"]),
    st.text(max_size=80),
)


@dataclass(frozen=True)
class Case:
    kind: str
    """"get" or "put" """
    key: str
    payload: bytes

    def __repr__(self) -> str:  # short, for hypothesis' falsifying-example report
        return f"Case({self.kind} {self.key[:60]!r}, {len(self.payload)} bytes: {self.payload[:60]!r})"


@st.composite
def case(draw: Any, prefix: str = keys.DEFAULT_PREFIX) -> Case:
    target = draw(st.sampled_from(("predict", "observe", "batch_predict", "batch_observe", "admin", "fleet",
                                   "raw", "big")))
    rid = draw(st.one_of(st.just("fuzzbot"), st.from_regex(r"fz[0-9]{1,4}", fullmatch=True), _ROBOT_IDS))
    if target == "predict":
        body = draw(message(("v", "t", "seq", "v_des", "a_des", "extra")))
        return Case("get", f"{prefix}/robot/{rid}/predict", _packed(body))
    if target == "observe":
        body = draw(message(("v", "t", "seq", "v_meas")))
        return Case("put", f"{prefix}/robot/{rid}/observe", _packed(body))
    if target in ("batch_predict", "batch_observe"):
        field_name = "requests" if target == "batch_predict" else "observations"
        item_fields = ("v", "t", "seq", "v_des", "a_des") if target == "batch_predict" else ("v", "t", "seq", "v_meas")
        items = draw(st.dictionaries(st.one_of(st.from_regex(r"fb[0-9]{1,3}", fullmatch=True), _ROBOT_IDS),
                                     message(item_fields), max_size=draw(st.sampled_from((3, 70)))))
        body: Any = {"v": 1, field_name: items} if draw(st.booleans()) else draw(_ANY)
        key = keys.batch_predict_key(prefix) if target == "batch_predict" else keys.batch_observe_key(prefix)
        return Case("get" if target == "batch_predict" else "put", key, _packed(body))
    if target == "admin":
        op = draw(st.one_of(st.sampled_from(keys.ADMIN_OPS), st.text(max_size=20), st.just("info/extra")))
        payload = draw(st.one_of(st.just(b""), st.binary(max_size=64)))
        # never the probe: resetting or unfreezing it is allowed and would change it on purpose
        return Case("get", f"{prefix}/robot/{rid if rid != PROBE else 'fuzzbot'}/admin/{op}", payload)
    if target == "fleet":
        return Case("get", keys.fleet_key(prefix), draw(st.binary(max_size=32)))
    if target == "raw":
        key = draw(st.sampled_from((f"{prefix}/robot/fuzzbot/predict", f"{prefix}/robot/fuzzbot/observe",
                                    keys.batch_predict_key(prefix), keys.batch_observe_key(prefix))))
        valid = codec.encode_predict_request(1.0, 1, [0.1, 0.2, 0.3])
        raw = draw(st.one_of(st.binary(max_size=300), st.integers(0, len(valid) - 1).map(lambda n: valid[:n])))
        return Case("get" if key.endswith("predict") else "put", key, raw)
    size = draw(st.sampled_from((1 << 20, 4 << 20)))  # multi-MB payloads
    key = draw(st.sampled_from((f"{prefix}/robot/fuzzbot/predict", f"{prefix}/robot/fuzzbot/observe")))
    filler = draw(st.sampled_from(("bytes", "vector")))
    body = b"\x00" * size if filler == "bytes" else _packed({"v": 1, "t": 1.0, "seq": 1, "v_des": [0.1] * (size // 9)})
    return Case("get" if key.endswith("predict") else "put", key, body)


# ----------------------------------------------------------------------------- sending and checking
@dataclass
class Tally:
    sent: int = 0
    unsendable: int = 0
    """cases Zenoh itself refused to send (an invalid key expression)"""
    replies: int = 0
    error_codes: dict[str, int] = field(default_factory=dict)
    internal: list[str] = field(default_factory=list)
    probe_rtts: list[float] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        rtts = sorted(self.probe_rtts)
        p99 = rtts[min(len(rtts) - 1, int(0.99 * len(rtts)))] if rtts else math.nan
        return {"sent": self.sent, "unsendable": self.unsendable, "replies": self.replies,
                "error_codes": dict(sorted(self.error_codes.items())), "internal": len(self.internal),
                "probe_predicts": len(rtts), "probe_p99_ms": round(1e3 * p99, 3)}


def send(session: Any, c: Case, tally: Tally, timeout: float = 2.0) -> None:
    """One hostile message; error replies are tallied by code, ``internal`` ones kept."""
    try:
        if c.kind == "put":
            session.put(c.key, c.payload)
            tally.sent += 1
            return
        replies = list(session.get(c.key, payload=c.payload, timeout=timeout))
    except Exception:  # zenoh refuses the key expression: nothing reached the server
        tally.unsendable += 1
        return
    tally.sent += 1
    for r in replies:
        tally.replies += 1
        if r.err is None:
            continue
        raw = r.err.payload.to_bytes()
        try:
            err = codec.decode_error_reply(raw)
            code = err["code"]
        except Exception:
            try:
                code = codec.decode_json(None, raw).get("code", "?")
            except Exception:
                code = "undecodable"
        tally.error_codes[code] = tally.error_codes.get(code, 0) + 1
        if code == "internal":
            tally.internal.append(f"{c!r}: {raw[:200]!r}")


class Probe:
    """A robot trained on a known disturbance and then frozen: its answers must never change."""

    def __init__(self, client: Any) -> None:
        self.client = client
        self.bot = client.robot(PROBE)
        pending = []
        for k in range(400):
            t = 0.01 * k
            r = self.bot.predict([0.5 * math.sin(t), 0.4 * math.cos(t), 1.0 + math.sin(0.5 * t)], t=t)
            pending.append((t, [x + 0.05 for x in r.v_cmd.tolist()]))
            if k >= 10:
                t_cmd, v_meas = pending[k - 10]
                self.bot.observe(v_meas, t=t_cmd + 0.1)
        deadline = time.monotonic() + 20.0
        while self.bot.info()["samples"] < 380 and time.monotonic() < deadline:
            time.sleep(0.05)
        self.bot.freeze()
        time.sleep(0.2)  # the frozen model is published
        self.expected = self.answers()

    def answers(self, tally: Tally | None = None) -> list[list[float]]:
        out = []
        for v in PROBE_V:
            r = self.bot.predict(v, t=1000.0)
            if tally is not None and r.rtt is not None:
                tally.probe_rtts.append(r.rtt)
            out.append(None if r.fallback else r.delta_v.tolist())
        return out

    def check(self, tally: Tally) -> None:
        got = self.answers(tally)
        assert got == self.expected, f"the probe robot's answers changed: {got} != {self.expected}"
