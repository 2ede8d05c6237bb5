"""The Python client of the compensation service: what a team AI imports.

    from ffcomp.clients import CompensationClient

    with CompensationClient("tcp/127.0.0.1:7447") as client:      # or a zenoh.Config / zenoh.Session
        bot = client.robot("ssl-3")
        while running:                                             # 100 Hz .. 1 kHz
            r = bot.predict(v_des)               # never raises; r.v_cmd is v_des if r.fallback
            send_to_robot(r.v_cmd)
            bot.observe(v_meas_from_vision)      # stamped with the same clock as predict
        print(client.stats())

    # one AI host driving a fleet: one query and one put per tick for all robots
    r = client.predict_batch({"ssl-1": v1, "ssl-2": v2})          # {robot id: PredictResult}
    client.observe_batch({"ssl-1": m1, "ssl-2": m2})

Control-loop guarantees
-----------------------
* ``predict`` and ``observe`` never raise. A predict that times out, gets an error reply, a reply
  it cannot read, or no reply at all (no server: Zenoh answers with 0 replies at once) returns
  ``v_cmd = v_des`` with ``fallback=True`` and a ``reason`` (see :class:`Fallback`), and counts it.
  Except a reply that is late or lost (a timeout, no reply, a backoff after timeouts; not a
  refusal or a bad reply): the robot keeps the compensation of its last reply,
  ``v_cmd = v_des + Δv_last``, for at most ``hold`` seconds of the predict stamps (default 0.1 s),
  and never while v_des is all zero. A compensation dropped for one tick is a step of the size of
  Δv that the robot's motors and the learning signal both feel; held, consecutive commands stay
  smooth.
  Only construction and configuration errors raise (:class:`ClientConfigError`).
* A reply that arrives after ``timeout`` is a timeout, even if Zenoh handed it over: the result never
  depends on how late the server was. ``predict`` returns after at most about ``timeout`` plus
  Zenoh's timer slack.
* Time stamps: ``t`` defaults to the client's clock (``time.monotonic`` unless another ``clock``
  is given) for predict *and* observe, so the server can pair a measurement with the command issued
  τ earlier by the sender's own stamps.
* The applied Δv: the server labels each command with the Δv the robot really received. When a
  predict falls back after its query went out (timeout, error, unreadable reply), the next observe
  of that robot (single or batch) lists the seq under ``fallbacks`` (the robot got v_des), or under
  ``held`` with the seq whose Δv it got instead (docs/wire.md, "The applied Δv"); nothing to do for
  the caller.
* ``a_des`` not given: derived from successive v_des and their stamps, (v_des − v_prev)/(t − t_prev).
  The first call, a call whose stamp does not advance, and a call more than ``acc_max_gap`` seconds
  after the previous one send zeros (a stale difference is not an acceleration).
* A server that stops answering (hung, overloaded) would cost every tick a full timeout: after
  ``backoff_after`` consecutive timeouts (default 3) a robot stops querying for ``backoff`` seconds
  (default 0.25) and falls back at once (reason ``backoff``), then tries again; one good reply ends
  it. A dead server needs none of this (Zenoh answers "no replies" at once). ``backoff_after=0``
  disables it.

Zenoh QoS (measured by bench service's ``qos`` section)
-------------------------------------------------------------------------------------------
* predict: one declared querier per robot, priority ``INTERACTIVE_HIGH``, ``express=False`` by
  default. INTERACTIVE_HIGH alone removes the batching tail of p99, like express; express gives
  the same single-robot latency but makes each ``get()`` a synchronous write that costs the
  caller's CPU, most of all with many robots pipelined (docs/measurements.md). ``express=True``
  is available. The reply inherits the query's QoS. Congestion control ``DROP``: a congested link
  never blocks the control loop; a dropped query is a timeout, i.e. a fallback.
* observe: one declared publisher per robot, priority ``DATA``, ``express=False`` by default (an
  observation is only learned from τ later, so batching costs nothing), congestion control
  ``DROP`` (a lost observation is one unpaired sample; blocking the loop would be worse).
  ``observe_express=True`` switches express on.
* Reply handlers are Zenoh's default FIFO channels: no Python thread per query.

Loop order: predict first, observe after the command went out. An observation sent just before
a predict competes with it for the server's CPU (docs/measurements.md).

Threading: one :class:`RobotClient` belongs to one control loop (its seq counter and a_des
derivation are not locked). The :class:`CompensationClient` may be shared between threads.
"""
from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import zenoh

from ffcomp.clients.errors import AdminError, ClientConfigError, ServerUnavailable
from ffcomp.schemas import codec, keys, zconf
from ffcomp.schemas.errors import MessageError

DEFAULT_TIMEOUT = 0.005  # s: a few 1 kHz periods, several times the round trip's p99 (bench service)
DEFAULT_ACC_MAX_GAP = 0.5  # s: v_des older than this gives no acceleration estimate
DEFAULT_ADMIN_TIMEOUT = 2.0  # s
DEFAULT_BACKOFF_AFTER = 3  # consecutive timeouts before a robot pauses querying
DEFAULT_BACKOFF = 0.25  # s of pause: a 1 kHz loop keeps its rate while the server does not answer
DEFAULT_HOLD = 0.1  # s of predict stamps a timed-out predict keeps the last Δv (ten 100 Hz ticks)

_ENC_MSGPACK = zenoh.Encoding(keys.ENC_MSGPACK)


class Fallback:
    """The ``reason`` values of a fallback PredictResult (``None`` when the reply was used)."""

    TIMEOUT = "timeout"  # no reply within the timeout (or a reply later than it)
    NO_SERVER = "no_server"  # Zenoh finalised the query with 0 replies: no queryable matched
    SERVER_ERROR = "server_error"  # an ErrorReply; its code is in PredictResult.error_code
    BAD_REPLY = "bad_reply"  # a reply that is not a valid PredictReply for this request
    BACKOFF = "backoff"  # not sent: the server timed out backoff_after times in a row, pausing
    BAD_INPUT = "bad_input"  # v_des/a_des/extra/t not finite numbers: nothing was sent
    CLOSED = "closed"  # the client was closed
    INTERNAL = "internal"  # an unexpected exception inside the client (details in `detail`)

    ALL = (TIMEOUT, NO_SERVER, SERVER_ERROR, BAD_REPLY, BACKOFF, BAD_INPUT, CLOSED, INTERNAL)


@dataclass(frozen=True, slots=True)
class PredictResult:
    v_cmd: np.ndarray
    """the command to send: v_des + Δv, or on fallback v_des (+ the last Δv held after a timeout)"""
    delta_v: np.ndarray
    """the compensation in v_cmd (on fallback zeros, or the Δv held after a timeout)"""
    fallback: bool
    """True when the server's answer was not used"""
    reason: str | None
    """one of :class:`Fallback`, None when not a fallback"""
    seq: int
    """the request's sequence number (per robot, from 0)"""
    t: float
    """the request's stamp (client clock)"""
    compensating: bool = False
    """the server applied a learned model (False before min_samples, when v_des is 0, on fallback)"""
    rtt: float | None = None
    """seconds from sending the query to its reply; None when no reply came"""
    error_code: str | None = None
    """the ErrorReply code when reason is SERVER_ERROR"""
    detail: str = ""
    """human-readable explanation of a fallback"""
    model: Mapping[str, Any] | None = None
    """the reply's model brief {samples, model_size, frozen}"""


@dataclass(slots=True)
class RobotStats:
    predicts: int = 0
    replies: int = 0
    """predicts answered in time with a valid reply (not fallbacks)"""
    fallbacks: int = 0
    reasons: dict[str, int] = field(default_factory=dict)
    error_codes: dict[str, int] = field(default_factory=dict)
    observes: int = 0
    observe_failures: int = 0
    """observations not sent (bad input, closed client, Zenoh refused the put)"""
    server_errors: int = 0
    """ErrorReplies the server published on this robot's errors topic (malformed Observe)"""
    rtt_sum: float = 0.0
    rtt_max: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return {
            "predicts": self.predicts,
            "replies": self.replies,
            "fallbacks": self.fallbacks,
            "reasons": dict(self.reasons),
            "error_codes": dict(self.error_codes),
            "observes": self.observes,
            "observe_failures": self.observe_failures,
            "server_errors": self.server_errors,
            "rtt_mean_us": 1e6 * self.rtt_sum / self.replies if self.replies else None,
            "rtt_max_us": 1e6 * self.rtt_max if self.replies else None,
        }


def _floats(v: Any, what: str) -> list[float]:
    """A list of finite floats, or ValueError naming ``what``."""
    tolist = getattr(v, "tolist", None)
    seq = tolist() if tolist is not None else v
    if isinstance(seq, (int, float)):
        seq = [seq]
    out = [float(x) for x in seq]
    for i, x in enumerate(out):
        if not math.isfinite(x):
            raise ValueError(f"{what}[{i}] must be finite, got {x!r}")
    return out


def _copy_array(v: Any) -> np.ndarray:
    try:
        return np.array(v, dtype=np.float64)
    except (TypeError, ValueError):
        return np.zeros(0)


@dataclass(frozen=True, slots=True)
class _Miss:
    """No usable reply: the fallback reason (or the ReplyError to judge) and the round trip."""

    reason: str
    detail: str
    rtt: float | None = None
    err: Any = None


def _read_reply(handler: zenoh.handlers.Handler[zenoh.Reply], sent: float, timeout: float, client: "CompensationClient",
                key_name: str) -> tuple[bytes, float] | _Miss:
    """Wait for a query's reply (GIL released): (payload, rtt) if a good one came in time."""
    try:
        reply = handler.recv()
    except zenoh.ZError:  # channel closed without any reply
        if client.closed:
            return _Miss(Fallback.CLOSED, "client is closed")
        return _Miss(Fallback.NO_SERVER, f"no server answers {key_name}")
    rtt = time.perf_counter() - sent
    if reply.ok is None:
        return _Miss(Fallback.SERVER_ERROR, "", rtt, reply.err)
    if rtt > timeout:
        return _Miss(Fallback.TIMEOUT, f"reply after {rtt * 1e3:.2f} ms > timeout {timeout * 1e3:.2f} ms", rtt)
    return reply.ok.payload.to_bytes(), rtt


def _read_batch_replies(handler: zenoh.handlers.Handler[zenoh.Reply], sent: float, client: "CompensationClient",
                        wanted: set[str]) -> tuple[dict[str, tuple[Any, float]], _Miss]:
    """Gather a batch query's replies: every server answers the robots it owns, in one reply each.

    Returns ({robot: (reply item, rtt)} for the robots answered in time, and why the others were not:
    the end of the query with robots unanswered is NO_SERVER, nobody owns them)."""
    answers: dict[str, tuple[Any, float]] = {}
    miss = _Miss(Fallback.NO_SERVER, "no server owns this robot")
    while len(answers) < len(wanted):
        got = _read_reply(handler, sent, client.timeout, client, "the batch predict key")
        if isinstance(got, _Miss):
            if got.reason != Fallback.NO_SERVER or not answers:
                miss = got
            break
        payload, rtt = got
        try:
            part = codec.decode_predict_batch_reply(payload)
        except MessageError as err:  # one server's reply: the others may still answer their robots
            miss = _Miss(Fallback.BAD_REPLY, f"{err.code}: {err.message}", rtt)
            continue
        for robot, item in part.items():
            if robot in wanted and robot not in answers:
                answers[robot] = (item, rtt)
    return answers, miss


def _observe_payload(v_meas: Any, t: Any, seq: Any, fallbacks: Any = None, held: Any = None) -> bytes:
    """An Observe's bytes from caller input; ValueError/TypeError when it is not valid."""
    t = float(t)
    vm = _floats(v_meas, "v_meas")
    if not math.isfinite(t) or (seq is not None and (int(seq) != seq or seq < 0)):
        raise ValueError("t must be finite and seq an integer >= 0")
    return codec.encode_observe(t, vm, None if seq is None else int(seq), fallbacks, held)


# fallbacks whose query never left: the server has no command to relabel
_NOT_SENT = frozenset((Fallback.BACKOFF, Fallback.BAD_INPUT, Fallback.CLOSED))
# fallbacks of a reply that is late or lost (not refused): the last Δv is held (CompensationClient's ``hold``)
_HOLDS = frozenset((Fallback.TIMEOUT, Fallback.NO_SERVER, Fallback.BACKOFF))
MAX_FALLBACK_NOTICES = 64  # seqs one observe reports at most (schemas/observe.json); older ones are dropped


class PendingPredict:
    """A predict that was sent and whose reply has not been read yet (see :meth:`RobotClient.predict_begin`).

    :meth:`result` blocks (GIL released) until the reply, the timeout or the end of the query, and
    never raises. Calling it again returns the same result. The deadline is ``sent + timeout`` at
    the moment the reply is *read*: call result() as soon as the command is needed (a reply read
    late is a timeout, which is what the loop experienced).
    """

    __slots__ = ("_robot", "_handler", "seq", "t", "_v_des", "sent", "_result")

    def __init__(self, robot: "RobotClient", seq: int, t: float, v_des: list[float], handler: zenoh.handlers.Handler[zenoh.Reply],
                 sent: float, result: PredictResult | None = None) -> None:
        self._robot = robot
        self._handler = handler
        self.seq = seq
        self.t = t
        self._v_des = v_des
        self.sent = sent
        """time.perf_counter() when the query left"""
        self._result = result

    def done(self) -> bool:
        """True when result() would not block (a reply or the end of the query is there)."""
        return self._result is not None

    def result(self) -> PredictResult:
        if self._result is None:
            try:
                self._result = self._robot._finish(self)
            except Exception as exc:  # the control loop must never see an exception
                self._result = self._robot._fallback(self.seq, self.t, self._v_des, Fallback.INTERNAL,
                                                     detail=f"{type(exc).__name__}: {exc}")
            self._handler = None
        return self._result


class RobotClient:
    """One robot's predict/observe endpoints. Get it from :meth:`CompensationClient.robot`."""

    def __init__(self, client: "CompensationClient", robot_id: str) -> None:
        try:
            keys.check_robot_id(robot_id)
        except MessageError as err:
            raise ClientConfigError(err.message) from None
        self.robot_id = robot_id
        self._client = client
        self._clock = client.clock
        self._timeout = client.timeout
        self._acc_max_gap = client.acc_max_gap
        self._backoff_after = client.backoff_after
        self._backoff = client.backoff
        self._hold = client.hold
        self._last: tuple[int, float, np.ndarray] | None = None  # (seq, t, Δv) of the last reply used
        self._timeouts_in_row = 0
        self._backoff_until = 0.0  # time.perf_counter()
        self.stats = RobotStats()
        self._seq = 0
        # seqs whose answer the robot did not get, reported with the next observe (docs/wire.md):
        # it got v_des, or v_des plus the Δv answered for another seq (held: (seq, that seq))
        self._not_applied: deque[int] = deque(maxlen=MAX_FALLBACK_NOTICES)
        self._held: deque[tuple[int, int]] = deque(maxlen=MAX_FALLBACK_NOTICES)
        self._prev_v: list[float] | None = None
        self._prev_t = 0.0
        self._closed = False
        self._querier = client._declare_querier(keys.predict_key(robot_id, client.prefix))
        self._publisher = client._declare_publisher(keys.observe_key(robot_id, client.prefix))

    # ------------------------------------------------------------------ predict
    def predict(self, v_des: Sequence[float], a_des: Sequence[float] | None = None,
                extra: Sequence[float] | None = None, t: float | None = None) -> PredictResult:
        """Δv and v_cmd for the desired velocity ``v_des`` at ``t`` (default: now). Never raises."""
        return self.predict_begin(v_des, a_des, extra, t).result()

    def predict_begin(self, v_des: Sequence[float], a_des: Sequence[float] | None = None,
                      extra: Sequence[float] | None = None, t: float | None = None) -> PendingPredict:
        """Send a predict without waiting for it; ``.result()`` later. Lets one thread keep queries
        for many robots in flight at once (:meth:`CompensationClient.predict_many`). Never raises."""
        prep = self._prepare(v_des, a_des, extra, t)
        if type(prep) is PredictResult:
            return PendingPredict(self, prep.seq, prep.t, [], None, time.perf_counter(), prep)
        seq, t, v, payload = prep
        try:
            sent = time.perf_counter()
            handler = self._querier.get(payload=payload, encoding=_ENC_MSGPACK)
            return PendingPredict(self, seq, t, v, handler, sent)
        except Exception as exc:
            return self._pending_fallback(seq, t, v_des, Fallback.INTERNAL, f"{type(exc).__name__}: {exc}")

    def _prepare(self, v_des: Any, a_des: Any, extra: Any, t: float | None
                 ) -> PredictResult | tuple[int, float, list[float], bytes]:
        """Next seq, checked inputs and the request bytes; or the fallback when nothing may be sent."""
        seq = self._seq
        try:
            self._seq = seq + 1
            self.stats.predicts += 1
            if t is None:
                t = self._clock()
            if self._closed:
                return self._fallback(seq, float(t), v_des, Fallback.CLOSED, "client is closed")
            if self._backoff_until and time.perf_counter() < self._backoff_until:
                return self._fallback(seq, float(t), v_des, Fallback.BACKOFF,
                                      f"{self._timeouts_in_row} timeouts in a row: pausing queries")
            try:
                t = float(t)
                if not math.isfinite(t):
                    raise ValueError(f"t must be finite, got {t!r}")
                v = _floats(v_des, "v_des")
                a = self._derive_acc(v, t) if a_des is None else _floats(a_des, "a_des")
                self._prev_v, self._prev_t = v, t
                ex = None if extra is None else _floats(extra, "extra")
            except (TypeError, ValueError) as exc:
                return self._fallback(seq, t if isinstance(t, float) else math.nan, v_des, Fallback.BAD_INPUT, str(exc))
            return seq, t, v, codec.encode_predict_request(t, seq, v, a, ex)
        except Exception as exc:
            return self._fallback(seq, t if isinstance(t, float) else math.nan, v_des,
                                  Fallback.INTERNAL, f"{type(exc).__name__}: {exc}")

    def _derive_acc(self, v: list[float], t: float) -> list[float]:
        prev = self._prev_v
        dt = t - self._prev_t
        if prev is None or len(prev) != len(v) or not (0.0 < dt <= self._acc_max_gap):
            return [0.0] * len(v)
        return [(x - p) / dt for x, p in zip(v, prev)]

    def _finish(self, pending: PendingPredict) -> PredictResult:
        """Read the reply of ``pending`` (blocking with the GIL released) and judge it."""
        seq, t, v = pending.seq, pending.t, pending._v_des
        got = _read_reply(pending._handler, pending.sent, self._timeout, self._client, "this robot's predict key")
        if isinstance(got, _Miss):
            return self._missed(seq, t, v, got)
        payload, rtt = got
        try:
            msg = codec.decode_predict_reply(payload)
        except MessageError as err:
            return self._fallback(seq, t, v, Fallback.BAD_REPLY, f"{err.code}: {err.message}", rtt=rtt)
        return self._accept(seq, t, v, msg, rtt)

    def _missed(self, seq: int, t: float, v: list[float], miss: "_Miss") -> PredictResult:
        if miss.err is not None:
            return self._error_fallback(seq, t, v, miss.err, miss.rtt)
        return self._fallback(seq, t, v, miss.reason, miss.detail, rtt=miss.rtt)

    def _accept(self, seq: int, t: float, v: list[float], msg: Mapping[str, Any], rtt: float) -> PredictResult:
        """A valid PredictReply that came in time: use it if it answers this request."""
        if msg["seq"] != seq or len(msg["v_cmd"]) != len(v):
            return self._fallback(seq, t, v, Fallback.BAD_REPLY,
                                  f"reply seq {msg['seq']} / {len(msg['v_cmd'])} axes does not answer "
                                  f"request seq {seq} / {len(v)} axes", rtt=rtt)
        self._timeouts_in_row = 0
        self._backoff_until = 0.0
        st = self.stats
        st.replies += 1
        st.rtt_sum += rtt
        if rtt > st.rtt_max:
            st.rtt_max = rtt
        dv = np.array(msg["delta_v"])
        self._last = (seq, t, dv)
        return PredictResult(np.array(msg["v_cmd"]), dv, False, None, seq, t,
                             msg["compensating"], rtt, None, "", msg["model"])

    def _error_fallback(self, seq: int, t: float, v: list[float], err: Any, rtt: float) -> PredictResult:
        raw = err.payload.to_bytes() if err is not None else b""
        if raw == b"Timeout":  # Zenoh's own ReplyError when the query's timeout expired
            return self._fallback(seq, t, v, Fallback.TIMEOUT, f"no reply within {self._timeout * 1e3:.2f} ms")
        try:
            e = codec.decode_error_reply(raw)
        except MessageError:
            return self._fallback(seq, t, v, Fallback.BAD_REPLY, f"unreadable error reply {raw[:60]!r}", rtt=rtt)
        return self._refuse(seq, t, v, e, rtt)

    def _refuse(self, seq: int, t: float, v: list[float], e: Mapping[str, Any], rtt: float) -> PredictResult:
        """The server answered with an ErrorReply: fall back, remember its code."""
        code = e["code"]
        self._timeouts_in_row = 0  # the server answers: no reason to back off
        self.stats.error_codes[code] = self.stats.error_codes.get(code, 0) + 1
        return self._fallback(seq, t, v, Fallback.SERVER_ERROR, e["message"], rtt=rtt, error_code=code)

    def _fallback(self, seq: int, t: float, v_des: Any, reason: str, detail: str = "", *,
                  rtt: float | None = None, error_code: str | None = None) -> PredictResult:
        st = self.stats
        st.fallbacks += 1
        st.reasons[reason] = st.reasons.get(reason, 0) + 1
        if reason == Fallback.TIMEOUT:
            self._timeouts_in_row += 1
            if self._backoff_after and self._timeouts_in_row >= self._backoff_after:
                self._backoff_until = time.perf_counter() + self._backoff
        v = _copy_array(v_des)
        held = self._held_dv(reason, t, v)
        if held is not None:
            if reason not in _NOT_SENT:
                self._held.append((seq, held[0]))
            return PredictResult(v + held[1], held[1].copy(), True, reason, seq, t, False, rtt, error_code, detail,
                                 None)
        if reason not in _NOT_SENT:
            self._not_applied.append(seq)
        return PredictResult(v, np.zeros_like(v), True, reason, seq, t, False, rtt, error_code, detail, None)

    def _held_dv(self, reason: str, t: float, v: np.ndarray) -> tuple[int, np.ndarray] | None:
        """(seq, Δv) of the last reply if this fallback keeps it: a late or lost reply, within ``hold``
        seconds of the predict stamps, same axes, and v_des not all zero (no creep at standstill)."""
        last = self._last
        if last is None or reason not in _HOLDS or not self._hold:
            return None
        seq, t_last, dv = last
        if not 0.0 <= t - t_last <= self._hold or v.shape != dv.shape or v.dtype.kind != "f" or not v.any():
            return None
        return seq, dv

    def _pending_fallback(self, seq: int, t: float, v_des: Any, reason: str, detail: str) -> PendingPredict:
        res = self._fallback(seq, t, v_des, reason, detail)
        return PendingPredict(self, seq, t, [], None, time.perf_counter(), res)

    # ------------------------------------------------------------------ observe
    def observe(self, v_meas: Sequence[float], t: float | None = None, seq: int | None = None) -> bool:
        """Publish the measured velocity at ``t`` (default: now, the predict clock). Never raises.

        ``seq`` optionally names the predict this measurement answers (pairing is by time otherwise).
        Returns False (and counts it) if the observation could not be sent.
        """
        st = self.stats
        st.observes += 1
        try:
            if self._closed:
                st.observe_failures += 1
                return False
            self._publisher.put(_observe_payload(v_meas, self._clock() if t is None else t, seq,
                                                 list(self._not_applied), list(self._held)))
            self._not_applied.clear()
            self._held.clear()
            return True
        except Exception:
            st.observe_failures += 1
            return False

    # ------------------------------------------------------------------ admin shortcuts
    def info(self) -> dict[str, Any]:
        return self._client.admin(self.robot_id, "info")

    def reset(self) -> dict[str, Any]:
        return self._client.admin(self.robot_id, "reset")

    def freeze(self) -> dict[str, Any]:
        return self._client.admin(self.robot_id, "freeze")

    def unfreeze(self) -> dict[str, Any]:
        return self._client.admin(self.robot_id, "unfreeze")

    def _close(self) -> None:
        self._closed = True
        for entity in (self._querier, self._publisher):
            try:
                entity.undeclare()
            except Exception:  # already undeclared with its session
                pass


class CompensationClient:
    """A Zenoh session plus one :class:`RobotClient` per robot id.

    ``config_or_session``: a ``zenoh.Session`` (used, not closed by :meth:`close`), a
    ``zenoh.Config`` (a session is opened and owned), an endpoint string such as
    ``"tcp/10.0.0.5:7447"`` (peer mode, connect there, no scouting), or None for the embedded
    default server endpoint ``tcp/127.0.0.1:7447``.

    Keyword arguments (all seconds unless said otherwise):

    * ``timeout`` (0.005): how long a predict waits for its reply; later is a fallback.
    * ``clock`` (time.monotonic): the stamp of predict and observe when ``t`` is not given.
    * ``acc_max_gap`` (0.5): longest gap between two predicts that still yields a derived a_des.
    * ``express`` (False) / ``observe_express`` (False): Zenoh express for predict / observe.
    * ``backoff_after`` (3, count; 0 = off) and ``backoff`` (0.25): pause querying after that many
      consecutive timeouts.
    * ``hold`` (0.1; 0 = off): after a late or lost reply (timeout, no reply, backoff) the robot
      keeps the Δv of its last reply if that reply's predict was stamped at most this long before
      (see the module doc).
    * ``admin_timeout`` (2.0): wait for admin replies (:meth:`admin`, :meth:`fleet`).
    """

    def __init__(self, config_or_session: zenoh.Session | zenoh.Config | str | None = None, prefix: str = keys.DEFAULT_PREFIX, *,
                 timeout: float = DEFAULT_TIMEOUT, clock: Callable[[], float] = time.monotonic,
                 acc_max_gap: float = DEFAULT_ACC_MAX_GAP, express: bool = False, observe_express: bool = False,
                 backoff_after: int = DEFAULT_BACKOFF_AFTER, backoff: float = DEFAULT_BACKOFF,
                 admin_timeout: float = DEFAULT_ADMIN_TIMEOUT, hold: float = DEFAULT_HOLD) -> None:
        try:
            keys.check_prefix(prefix)
        except ValueError as exc:
            raise ClientConfigError(str(exc)) from None
        for name, value in (("timeout", timeout), ("acc_max_gap", acc_max_gap), ("admin_timeout", admin_timeout),
                            ("backoff", backoff)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (0 < value < math.inf):
                raise ClientConfigError(f"{name} must be a finite number of seconds > 0, got {value!r}")
        if isinstance(hold, bool) or not isinstance(hold, (int, float)) or not (0 <= hold < math.inf):
            raise ClientConfigError(f"hold must be a finite number of seconds >= 0 (0: never hold), got {hold!r}")
        if isinstance(backoff_after, bool) or not isinstance(backoff_after, int) or backoff_after < 0:
            raise ClientConfigError(f"backoff_after must be an integer >= 0 (0: never back off), got {backoff_after!r}")
        if not callable(clock):
            raise ClientConfigError(f"clock must be a callable returning seconds, got {clock!r}")
        self.prefix = prefix
        self.timeout = float(timeout)
        self.clock = clock
        self.acc_max_gap = float(acc_max_gap)
        self.express = bool(express)
        self.backoff_after = backoff_after
        self.backoff = float(backoff)
        self.hold = float(hold)
        self.observe_express = bool(observe_express)
        self.admin_timeout = float(admin_timeout)
        self._owns_session, self.session = self._open(config_or_session)
        self._lock = threading.Lock()
        self._robots: dict[str, RobotClient] = {}
        self._batch: tuple[Any, Any] | None = None  # batch querier and publisher, declared on first use
        self._closed = False
        self._alive_servers: set[str] = set()
        # Channels, not callbacks: no Python thread; drained when asked (server_available, stats).
        self._liveliness = self.session.liveliness().declare_subscriber(
            keys.server_wildcard(prefix), zenoh.handlers.RingChannel(256), history=True)
        self._errors = self.session.declare_subscriber(keys.errors_wildcard(prefix), zenoh.handlers.RingChannel(1024))

    @staticmethod
    def _open(config_or_session: zenoh.Session | zenoh.Config | str | None) -> tuple[bool, zenoh.Session]:
        if isinstance(config_or_session, zenoh.Session):
            return False, config_or_session
        if config_or_session is None:
            conf = zconf.client_config()
        elif isinstance(config_or_session, str):
            try:
                conf = zconf.client_config(connect=[config_or_session])
            except ValueError as exc:
                raise ClientConfigError(str(exc)) from None
        elif isinstance(config_or_session, zenoh.Config):
            conf = config_or_session
        else:
            raise ClientConfigError(
                "expected a zenoh.Session, zenoh.Config, endpoint string or None, "
                f"got {type(config_or_session).__name__}")
        try:
            return True, zenoh.open(conf)
        except Exception as exc:  # zenoh raises ZError for bad endpoints
            raise ClientConfigError(f"cannot open a Zenoh session: {exc}") from None

    # ------------------------------------------------------------------ robots
    def robot(self, robot_id: str) -> RobotClient:
        """The RobotClient of ``robot_id`` (declared on first use, then cached). Raises ClientConfigError."""
        bot = self._robots.get(robot_id)
        if bot is not None:
            return bot
        with self._lock:
            if self._closed:
                raise ClientConfigError("client is closed")
            bot = self._robots.get(robot_id)
            if bot is None:
                bot = self._robots[robot_id] = RobotClient(self, robot_id)
        return bot

    def predict_many(self, v_des: Mapping[str, Sequence[float]], t: float | None = None) -> dict[str, PredictResult]:
        """Predict for several robots at once: all queries go out, then all replies are read, so the
        wait is one round trip, not one per robot. One stamp ``t`` (default: now) for all. Never
        raises for a robot id that is valid; an invalid id raises ClientConfigError (a config error)."""
        if t is None:
            t = self.clock()
        pending = [(rid, self.robot(rid).predict_begin(v, t=t)) for rid, v in v_des.items()]
        return {rid: p.result() for rid, p in pending}

    def predict_batch(self, v_des: Mapping[str, Sequence[float]], t: float | None = None, *,
                      a_des: Mapping[str, Sequence[float] | None] | None = None,
                      extra: Mapping[str, Sequence[float] | None] | None = None) -> dict[str, PredictResult]:
        """Predict for several robots in ONE query (``<prefix>/batch/predict``): one round trip and one
        server wake-up per tick, the cheapest way for one AI host to drive a fleet. Each robot keeps
        its own seq, a_des derivation, stats and fallbacks, exactly as with :meth:`RobotClient.predict`;
        a robot the server refuses falls back alone. One stamp ``t`` (default: now) for all.
        Never raises for valid robot ids (an invalid id raises ClientConfigError)."""
        if t is None:
            t = self.clock()
        a_des = a_des or {}
        extra = extra or {}
        results: dict[str, PredictResult] = {}
        sent_items: list[tuple[RobotClient, int, float, list[float]]] = []
        payloads: list[tuple[str, bytes]] = []
        for rid, v in v_des.items():
            bot = self.robot(rid)
            prep = bot._prepare(v, a_des.get(rid), extra.get(rid), t)
            if type(prep) is PredictResult:
                results[rid] = prep
                continue
            seq, tt, vv, payload = prep
            sent_items.append((bot, seq, tt, vv))
            payloads.append((rid, payload))
        if sent_items:
            results.update(self._send_batch(sent_items, payloads))
        return {rid: results[rid] for rid in v_des}

    def _send_batch(self, items: list[tuple["RobotClient", int, float, list[float]]],
                    payloads: list[tuple[str, bytes]]) -> dict[str, PredictResult]:
        def every(miss: _Miss) -> dict[str, PredictResult]:
            return {b.robot_id: b._missed(seq, t, v, miss) for b, seq, t, v in items}

        try:
            querier = self._batch_entities()[0]
            sent = time.perf_counter()
            handler = querier.get(payload=codec.encode_predict_batch_request(payloads), encoding=_ENC_MSGPACK)
            answers, miss = _read_batch_replies(handler, sent, self, {b.robot_id for b, *_ in items})
            if not answers and miss.reason != Fallback.NO_SERVER:
                return every(miss)
            out: dict[str, PredictResult] = {}
            for bot, seq, t, v in items:
                got = answers.get(bot.robot_id)
                if got is None:  # no server owns this robot (or its owner was late, or refused the batch)
                    out[bot.robot_id] = bot._missed(seq, t, v, miss)
                    continue
                item, rtt = got
                try:
                    ok, msg = codec.check_reply_item(bot.robot_id, item)
                except MessageError as err:
                    out[bot.robot_id] = bot._fallback(seq, t, v, Fallback.BAD_REPLY, f"{err.code}: {err.message}",
                                                      rtt=rtt)
                    continue
                out[bot.robot_id] = bot._accept(seq, t, v, msg, rtt) if ok else bot._refuse(seq, t, v, msg, rtt)
            return out
        except Exception as exc:  # the control loop must never see an exception
            return every(_Miss(Fallback.INTERNAL, f"{type(exc).__name__}: {exc}"))

    def observe_batch(self, v_meas: Mapping[str, Sequence[float]], t: float | Mapping[str, float] | None = None,
                      seq: Mapping[str, int] | None = None) -> int:
        """Publish several robots' measurements in ONE put (``<prefix>/batch/observe``). ``t``: one
        stamp for all, or one per robot (default: now). Returns how many robots' measurements were
        sent; a robot whose input is bad is left out and counted as an observe failure. Never raises
        for valid robot ids."""
        if t is None:
            t = self.clock()
        items: list[tuple[str, bytes]] = []
        bots: list[RobotClient] = []
        for rid, vm in v_meas.items():
            bot = self.robot(rid)
            bot.stats.observes += 1
            try:
                stamp = t[rid] if isinstance(t, Mapping) else t
                items.append((rid, _observe_payload(vm, stamp, None if seq is None else seq.get(rid),
                                                    list(bot._not_applied), list(bot._held))))
                bots.append(bot)
            except Exception:
                bot.stats.observe_failures += 1
        if not items:
            return 0
        try:
            if self._closed:
                raise ClientConfigError("client is closed")
            self._batch_entities()[1].put(codec.encode_observe_batch(items))
            for bot in bots:
                bot._not_applied.clear()
                bot._held.clear()
            return len(items)
        except Exception:
            for bot in bots:
                bot.stats.observe_failures += 1
            return 0

    def _batch_entities(self) -> tuple[Any, Any]:
        """The batch querier and publisher, declared on first use."""
        ents = self._batch
        if ents is None:
            with self._lock:
                if self._closed:
                    raise ClientConfigError("client is closed")
                if self._batch is None:
                    self._batch = (self._declare_querier(keys.batch_predict_key(self.prefix)),
                                   self._declare_publisher(keys.batch_observe_key(self.prefix)))
                ents = self._batch
        return ents

    def _declare_querier(self, key: str) -> zenoh.Querier:
        """A predict querier: the QoS of every predict, per robot or batched. Target ALL: servers
        that share a fleet all see the query and only a robot's owner answers it; consolidation
        NONE hands each reply over as it comes (LATEST would hold it until every server is done)."""
        return self.session.declare_querier(key, timeout=self.timeout, express=self.express,
                                            target=zenoh.QueryTarget.ALL,
                                            consolidation=zenoh.ConsolidationMode.NONE,
                                            priority=zenoh.Priority.INTERACTIVE_HIGH,
                                            congestion_control=zenoh.CongestionControl.DROP)

    def _declare_publisher(self, key: str) -> zenoh.Publisher:
        """An observe publisher: the QoS of every observe, per robot or batched."""
        return self.session.declare_publisher(key, encoding=_ENC_MSGPACK, express=self.observe_express,
                                              priority=zenoh.Priority.DATA,
                                              congestion_control=zenoh.CongestionControl.DROP)

    @property
    def robots(self) -> list[str]:
        return list(self._robots)

    # ------------------------------------------------------------------ server presence
    def server_available(self) -> bool:
        """True while at least one server's liveliness token is visible (non-blocking)."""
        self._drain_liveliness()
        return bool(self._alive_servers)

    def wait_for_server(self, timeout: float = 5.0) -> bool:
        """Bounded wait until a server is visible; returns server_available()."""
        deadline = time.monotonic() + timeout
        while not self.server_available():
            if time.monotonic() >= deadline or self._closed:
                return False
            time.sleep(0.01)
        return True

    def _drain_liveliness(self) -> None:
        if self._closed:
            self._alive_servers.clear()
            return
        while (sample := self._liveliness.try_recv()) is not None:
            key = str(sample.key_expr)
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive_servers.add(key)
            else:
                self._alive_servers.discard(key)

    # ------------------------------------------------------------------ stats
    def stats(self) -> dict[str, Any]:
        """Counters per robot and in total; ``fallback_reasons`` sums the reasons of all robots."""
        self._drain_errors()
        robots = {rid: bot.stats.as_dict() for rid, bot in list(self._robots.items())}
        total = {k: sum(r[k] for r in robots.values())
                 for k in ("predicts", "replies", "fallbacks", "observes", "observe_failures", "server_errors")}
        reasons: dict[str, int] = {}
        for r in robots.values():
            for k, n in r["reasons"].items():
                reasons[k] = reasons.get(k, 0) + n
        return {"robots": robots, "total": total, "fallback_reasons": reasons}

    def _drain_errors(self) -> None:
        if self._closed:
            return
        while (sample := self._errors.try_recv()) is not None:
            try:
                robot, _ = keys.split_robot_key(str(sample.key_expr), self.prefix)
            except MessageError:
                continue
            bot = self._robots.get(robot)
            if bot is not None:
                bot.stats.server_errors += 1

    # ------------------------------------------------------------------ admin (may raise: not for the control loop)
    def admin(self, robot_id: str, op: str, timeout: float | None = None) -> dict[str, Any]:
        """Run admin ``op`` (info, reset, freeze, unfreeze, snapshot, config) for one robot.

        Returns the server's JSON reply; raises AdminError on an error reply and ServerUnavailable
        when no server answers."""
        try:
            key = keys.admin_key(robot_id, op, self.prefix)
        except MessageError as err:
            raise ClientConfigError(err.message) from None
        return self._query_one(key, timeout)

    def fleet(self, timeout: float | None = None) -> list[dict[str, Any]]:
        """The FleetListing of every server that answers (servers sharing a fleet list the robots each
        owns). Raises ServerUnavailable if none."""
        listings = [codec.decode_json("fleet_listing", r) for r in self._query(keys.fleet_key(self.prefix), timeout,
                                                                               zenoh.QueryTarget.ALL)]
        return listings

    def _query_one(self, key: str, timeout: float | None) -> dict[str, Any]:
        return codec.decode_json(None, self._query(key, timeout)[0])

    def _query(self, key: str, timeout: float | None, target: zenoh.QueryTarget = zenoh.QueryTarget.ALL) -> list[bytes]:
        """Every server sees the query (target ALL): the one that owns the robot answers."""
        if self._closed:
            raise ClientConfigError("client is closed")
        wait = self.admin_timeout if timeout is None else timeout
        payloads: list[bytes] = []
        # consolidation NONE: servers sharing a fleet answer a fleet query on the same key, each its own
        for reply in self.session.get(key, timeout=wait, target=target, consolidation=zenoh.ConsolidationMode.NONE):
            if reply.ok is not None:
                payloads.append(reply.ok.payload.to_bytes())
                continue
            raw = reply.err.payload.to_bytes()
            if raw == b"Timeout":
                continue
            try:
                err = codec.decode_error_reply(raw)
            except MessageError:
                raise AdminError("bad_payload", f"unreadable error reply from the server: {raw[:100]!r}") from None
            raise AdminError(err["code"], err["message"])
        if not payloads:
            raise ServerUnavailable(f"no server answered {key} within {wait:g} s (prefix {self.prefix!r}); "
                                    "is `ffcomp serve` running and reachable?")
        return payloads

    # ------------------------------------------------------------------ life cycle
    def close(self) -> None:
        """Undeclare everything and close the session if this client opened it. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            robots = list(self._robots.values())
        for bot in robots:
            bot._close()
        for entity in (self._liveliness, self._errors, *(self._batch or ())):
            try:
                entity.undeclare()
            except Exception:
                pass
        if self._owns_session:
            self.session.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> "CompensationClient":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


__all__ = ["CompensationClient", "RobotClient", "PendingPredict", "PredictResult", "RobotStats", "Fallback",
           "DEFAULT_TIMEOUT"]
