"""The compensation server over Zenoh: predict and admin queryables, observe subscriber.

Threads: zenoh-python runs each declared entity's Python callback on its own thread (the
"indirect" callback mode, measured with zenoh-python 1.10), so predict, observe, admin and fleet never queue
behind each other in Python; the learning worker (service.worker) is one more thread, or with
``server.learning = "process"`` a process of its own (service.learning_process). Predict never
waits for it: it reads the robot's published immutable model, or that model's predict image
(service.robot, RobotSlot.serving).

Every callback catches everything: an exception escaping a queryable callback would finalize
the query with 0 replies (zenoh-python 1.10), so errors always become ``reply_err`` ErrorReplies.
"""
from __future__ import annotations

import logging
import os
import socket
import threading
import time
from typing import Any, Callable

import zenoh

from ffcomp.schemas import keys
from ffcomp.schemas.codec import (check_observe_item, check_predict_request_item, decode_observe, decode_observe_batch,
                           decode_predict_batch_request, decode_predict_request, encode, encode_json,
                           encode_predict_batch_reply, encode_predict_reply, error_of, error_reply)
from ffcomp.schemas.errors import MessageError
from ffcomp.service.config import FleetConfig
from ffcomp.service.hooks import NullRecorder, Recorder, SnapshotHook
from ffcomp.service.learning_process import LearningProcess
from ffcomp.service.ownership import Ownership
from ffcomp.service.robot import Fleet, RobotSlot, check_observe, jsonable, state_from
from ffcomp.service.timing import GcPauses, Tally
from ffcomp.service.worker import LearningWorker

log = logging.getLogger("ffcomp.server")

WATCH_SERVERS_S = 5  # s between looks at the other servers' tokens on this prefix
KEY_CACHE = 65_536  # distinct keys remembered; beyond that they are parsed on every message
ENC_MSGPACK = zenoh.Encoding(keys.ENC_MSGPACK)
ENC_JSON = zenoh.Encoding(keys.ENC_JSON)


def _internal(what: str, exc: Exception) -> MessageError:
    return MessageError("internal", f"{what} failed: {type(exc).__name__}: {exc}"[:300])


def _json(msg: dict[str, Any]) -> bytes:
    """JSON bytes of an admin/fleet/stats reply; a non-finite number in it becomes null rather than
    turning the whole reply into an "internal" error."""
    try:
        return encode_json(msg)
    except ValueError:
        return encode_json(jsonable(msg))


FLEET_PARAMETERS = ("offset", "limit")


def _fleet_page(parameters: Any) -> tuple[int, int | None]:
    """(offset, limit) from the selector's parameters, e.g. ``ffcomp/fleet?offset=200;limit=100``."""
    values: dict[str, int] = {}
    for name, value in parameters:
        if name not in FLEET_PARAMETERS:
            raise MessageError("bad_field", f"unknown fleet parameter {name!r:.40}; known: {', '.join(FLEET_PARAMETERS)}",
                               field=name[:64])
        if not (value.isascii() and value.isdigit() and len(value) <= 9):
            raise MessageError("bad_field", f"fleet parameter {name} must be an integer in 0..999999999, "
                               f"got {value!r:.40}", field=name)
        values[name] = int(value)
    return values.get("offset", 0), values.get("limit")


def default_server_id() -> str:
    host = "".join(c if c.isalnum() or c in "_-" else "-" for c in socket.gethostname())[:40] or "host"
    return f"{host}-{os.getpid()}"


class Server:
    """Usage: ``Server(fleet, zconf).start()`` ... ``stop()``; or ``run(stop_event)``."""

    def __init__(self, fleet: FleetConfig, zconf: zenoh.Config, *, prefix: str = keys.DEFAULT_PREFIX,
                 server_id: str | None = None, recorder: Recorder | None = None,
                 snapshot_hook: SnapshotHook | None = None) -> None:
        self.config = fleet
        self.zconf = zconf
        self.prefix = keys.check_prefix(prefix)
        self.server_id = keys.check_server_id(server_id or default_server_id())
        self.recorder: Recorder = recorder or NullRecorder()
        self._recording = not isinstance(self.recorder, NullRecorder)
        self._record_pair = self.recorder.record_pair  # a request and its reply in one call
        self.snapshot_hook = snapshot_hook
        self.on_stop: list[Callable[["Server"], None]] = []  # run after learning stops, before close
        self.on_robot_created: list[Callable[[RobotSlot], None]] = []  # on first contact (handler thread)
        self.on_robot_adopted: list[Callable[[RobotSlot], None]] = []  # taken over with another server's model
        self.fleet = Fleet(fleet)
        self.fleet.on_evict = self._evicted
        srv = fleet.server
        worker = dict(capacity=srv.queue_size, publish_interval=srv.publish_interval, publish_budget=srv.publish_budget,
                      summary_budget=srv.summary_budget, summary_interval=srv.summary_interval, recorder=self.recorder)
        self.worker: LearningWorker | LearningProcess = (
            LearningProcess(fleet=self.fleet, **worker) if srv.learning == "process"
            else LearningWorker(slots=self.fleet.slots, **worker))
        self.predict_time = Tally()  # wall time in the handler (includes waiting for the GIL / CPU)
        self.predict_cpu = Tally()  # CPU time of the handler thread: robust on a busy machine
        self.observe_time = Tally()
        self.gc_pauses = GcPauses()  # installed while serving
        self.errors_unattributed = 0  # malformed traffic with no valid robot id in its key
        self.session: zenoh.Session | None = None
        self._entities: list[Any] = []
        self._token: zenoh.LivelinessToken | None = None
        self._started_ns = 0
        self._stopped = False
        self._robot_of_key: dict[str, str] = {}  # valid predict/observe key -> robot id (parse once)
        self.other_servers: set[str] = set()
        """ids of the other servers on the same prefix: they share the fleet (service/ownership.py)"""
        self._watcher: threading.Thread | None = None
        self._servers_lock = threading.Lock()  # the subscriber's and the watcher's threads both report
        self.ownership = Ownership(self)
        self._serves = self.ownership.serves  # every predict and observe asks it: bound once
        self._stats_key = f"{keys.server_token_key(self.server_id, self.prefix)}/stats"

    # ------------------------------------------------------------------ lifecycle
    def start(self, warm_up: bool = True) -> "Server":
        if warm_up:
            self.fleet.warm_up()
        self._started_ns = time.time_ns()
        self.gc_pauses.install()
        self.worker.start()
        self.session = zenoh.open(self.zconf)
        p, s = self.prefix, self.session
        # The layout before any endpoint: which servers are up, who owns what, the latest models.
        for other in self._servers_now():
            self._other_server(other, present=True)
        self.ownership.start(s, set(self.other_servers))
        self._entities = [
            s.declare_queryable(keys.predict_wildcard(p), self._on_predict),
            s.declare_subscriber(keys.observe_wildcard(p), self._on_observe),
            s.declare_queryable(keys.batch_predict_key(p), self._on_predict_batch),
            s.declare_subscriber(keys.batch_observe_key(p), self._on_observe_batch),
            s.declare_queryable(keys.admin_wildcard(p), self._on_admin),
            s.declare_queryable(keys.fleet_key(p), lambda q: self._on_fleet(q, keys.fleet_key(p))),
            # and on a key of its own: a get on <prefix>/fleet/* has one reply per server whatever the
            # consolidation of the tool that asks (the REST plugin's, say)
            s.declare_queryable(keys.server_fleet_key(self.server_id, p),
                                lambda q: self._on_fleet(q, keys.server_fleet_key(self.server_id, p))),
            s.declare_queryable(self._stats_key, self._on_stats),
        ]
        self._event("start", f"server {self.server_id} started", {
            "server": self.server_id, "prefix": p, "pid": os.getpid(), "zid": str(s.zid()),
        })
        self._event("config", f"fleet from {self.config.source}", self.config.to_dict())
        # The servers on this prefix share its fleet: each sees the others' tokens (the subscriber
        # hears tokens that come and go; a look every few seconds finds the ones that were there
        # before this session's links were up) and owns the robots the hash gives it.
        self._entities.append(s.liveliness().declare_subscriber(keys.server_wildcard(p), self._on_server_token))
        self._watcher = threading.Thread(target=self._watch_servers, name="ffcomp-servers", daemon=True)
        self._watcher.start()
        # Announce last: once the token is visible every endpoint is declared.
        self._token = s.liveliness().declare_token(keys.server_token_key(self.server_id, p))
        self.ownership.begin()
        log.info("ffcomp server %s serving %s/** (fleet %s)", self.server_id, p, self.config.source)
        return self

    def stop(self) -> None:
        """Undeclare (token first), finish learning, run on_stop hooks, close session and recorder."""
        if self._stopped:
            return
        self._stopped = True
        self.gc_pauses.uninstall()
        if self._watcher is not None:
            self._watcher.join(timeout=2.0)  # it looks at _stopped every 0.1 s (a get lasts 1 s at most)
        if self.session is None:  # start() failed before the session opened
            self.worker.stop(timeout=5.0)
            self.recorder.close()
            return
        try:  # hand the robots over (final model records) while the worker still runs
            self.ownership.stop()
        except Exception:
            log.exception("handing the robots over failed")
        for ent in [self._token, *reversed(self._entities)]:
            try:
                if ent is not None:
                    ent.undeclare()
            except Exception:  # already gone with the session: nothing left to undo
                log.debug("undeclare failed", exc_info=True)
        self._token, self._entities = None, []
        self.worker.stop(timeout=5.0)
        for hook in self.on_stop:
            try:
                hook(self)
            except Exception:
                log.exception("shutdown hook %r failed", hook)
        self._event("stop", f"server {self.server_id} stopped", self.stats())
        try:
            self.session.close()
        finally:
            self.session = None
            self.recorder.close()
        log.info("predict handler time (us): wall %s, cpu %s", self.predict_time.summary_us(),
                 self.predict_cpu.summary_us())

    def run(self, stop: threading.Event, on_started: Callable[[], None] | None = None) -> None:
        """Serve until ``stop`` is set; ``on_started`` runs once everything is declared."""
        try:
            self.start()
            if on_started is not None:
                on_started()
            while not stop.wait(0.5):
                pass
        finally:
            self.stop()

    def __enter__(self) -> "Server":
        """``with Server(...) as srv:`` starts it (if not started) and stops it on the way out."""
        return self if self.session is not None else self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ helpers
    def _robot(self, robot: str) -> RobotSlot:
        slot, created = self.fleet.get_or_create(robot)
        if created:
            log.info("robot %s joined (class %s)", robot, slot.cls.name)
            for hook in self.on_robot_created:
                try:
                    hook(slot)
                except Exception:
                    log.exception("robot-created hook %r failed", hook)
        return slot

    def _evicted(self, slot: RobotSlot) -> None:
        log.info("robot %s evicted (never learned, silent; server.max_robots reached)", slot.robot)
        self.ownership.forget(slot.robot)
        self._event("evict", f"robot {slot.robot} evicted: untrained and silent, its place was needed",
                    {"evicted_total": self.fleet.evicted}, slot.robot)

    def _on_server_token(self, sample: zenoh.Sample) -> None:
        try:
            other = str(sample.key_expr).rsplit("/", 1)[-1]
            if sample.kind == zenoh.SampleKind.PUT:
                self._other_server(other, present=True)
            else:
                self._other_server(other, present=False)
        except Exception:  # diagnostics must never take the server down
            log.exception("liveliness sample")

    def _servers_now(self) -> set[str]:
        """The server ids whose tokens are visible now (one bounded liveliness get)."""
        return {str(r.ok.key_expr).rsplit("/", 1)[-1]
                for r in self.session.liveliness().get(keys.server_wildcard(self.prefix), timeout=1.0)
                if r.ok is not None} - {self.server_id}

    def _watch_servers(self) -> None:
        while not self._stopped:
            try:
                seen = self._servers_now()
                for other in seen - self.other_servers:
                    self._other_server(other, present=True)
            except Exception:  # the session is closing, or a passing fault: look again later
                pass
            for _ in range(WATCH_SERVERS_S * 10):
                if self._stopped:
                    return
                time.sleep(0.1)

    def _other_server(self, other: str, present: bool) -> None:
        with self._servers_lock:
            if other == self.server_id or present == (other in self.other_servers):
                return
            (self.other_servers.add if present else self.other_servers.discard)(other)
            self.ownership.members_changed(set(self.other_servers))
        if present:
            log.info("ffcomp server %s shares prefix %s/**: each serves the robots it owns", other, self.prefix)
            self._event("other_server", f"server {other} shares {self.prefix}/**", {"server": other})
        else:
            log.info("ffcomp server %s left prefix %s/**: its robots are taken over", other, self.prefix)
            self._event("other_server_gone", f"server {other} left {self.prefix}/**", {"server": other})

    def _event(self, event: str, message: str, detail: dict[str, Any] | None = None, robot: str | None = None) -> None:
        msg: dict[str, Any] = {"v": 1, "event": event, "message": message}
        if detail is not None:
            msg["detail"] = detail
        try:
            self.recorder.record("event", robot, msg, time.time_ns())
        except Exception:
            log.exception("recording event %s failed", event)

    def _count_error(self, robot: str | None, which: str, err: MessageError) -> None:
        slot = self.fleet.get(robot) if robot is not None else None
        if slot is not None:
            setattr(slot.counters, which, getattr(slot.counters, which) + 1)
        else:
            self.errors_unattributed += 1
        if self._recording:
            self._event("error", err.message, {"code": err.code, "field": err.field, "seq": err.seq,
                                               "source": which.split("_")[0]}, robot if slot is not None else None)

    def _robot_id(self, key: str) -> str:
        robot = self._robot_of_key.get(key)
        if robot is None:
            robot, _ = keys.split_robot_key(key, self.prefix)  # raises bad_robot_id
            if len(self._robot_of_key) < KEY_CACHE:
                self._robot_of_key[key] = robot
        return robot

    # ------------------------------------------------------------------ predict
    def _predict(self, robot: str, req: dict[str, Any]) -> tuple[RobotSlot, Any, list[float], bytes]:
        """One robot's prediction: (slot, state, Δv, reply bytes). Raises MessageError; changes nothing."""
        slot = self.fleet.get(robot)
        if slot is None:  # first contact: check against the class before creating the robot
            state = state_from(self.config.class_for(robot), robot, req)
            slot = self._robot(robot)
        else:
            state = slot.state_from(req)
        pub = slot.serving  # one read: an immutable, complete model (or its predict image)
        delta_v, v_cmd, compensating = pub.predict_lists(state)
        reply = encode_predict_reply(req["seq"], req["t"], delta_v, v_cmd, compensating, pub.n, pub.model_size,
                                     pub.frozen)
        return slot, state, delta_v, reply

    def _remember(self, slot: RobotSlot, req: dict[str, Any], state: Any, delta_v: list[float]) -> None:
        """After the reply left: count the predict, queue the command for pairing."""
        slot.counters.predicts += 1
        slot.last_contact = time.monotonic()  # admission: a robot in contact is never evicted
        # a tuple, not the list: the history then holds nothing the cyclic GC tracks (pairing.py)
        self.worker.push_command(slot, (req["t"], req["seq"], state, tuple(delta_v)))

    def _on_predict(self, query: zenoh.Query) -> None:
        t0 = time.perf_counter_ns()
        c0 = time.thread_time_ns()
        robot = None
        try:
            key = str(query.key_expr)
            robot = self._robot_id(key)
            if not self._serves(robot):  # another server owns it (or no one yet): its owner answers
                return
            payload = query.payload
            raw = payload.to_bytes() if payload is not None else None
            req = decode_predict_request(raw)
            slot, state, delta_v, reply = self._predict(robot, req)
            # every reply on its own concrete key: a query on a wildcard (ffcomp/**) gets one reply
            # per endpoint, which consolidation would otherwise merge as "the same key"
            query.reply(f"{self.prefix}/robot/{robot}/predict", reply, encoding=ENC_MSGPACK)
            self._remember(slot, req, state, delta_v)
            if self._recording:
                # the wire bytes as they were: the recorder need not encode them again
                self._record_pair(("predict_request", "predict_reply"), robot, raw, reply, time.time_ns())
        except MessageError as err:
            self._reply_err(query, self._refused(robot, err), ENC_MSGPACK)
        except Exception as exc:
            log.exception("predict failed")
            self._reply_err(query, self._refused(robot, _internal("predict", exc)), ENC_MSGPACK)
        finally:
            self.predict_cpu.add(time.thread_time_ns() - c0)
            self.predict_time.add(time.perf_counter_ns() - t0)

    def _on_predict_batch(self, query: zenoh.Query) -> None:
        """Many robots in one query: each robot is answered (or refused) on its own, one reply."""
        t0 = time.perf_counter_ns()
        c0 = time.thread_time_ns()
        try:
            payload = query.payload
            raw = payload.to_bytes() if payload is not None else None
            items = decode_predict_batch_request(raw)
            answers: list[tuple[str, bytes]] = []
            done: list[tuple[RobotSlot, dict[str, Any], Any, list[float]]] = []  # predicted, to remember
            for robot, item in items.items():
                if keys.is_robot_id(robot) and not self._serves(robot):
                    continue  # its owner answers it (every server sees the batch)
                try:
                    req = check_predict_request_item(robot, item)
                    slot, state, delta_v, reply = self._predict(robot, req)
                    answers.append((robot, reply))
                    done.append((slot, req, state, delta_v))
                # Nothing may keep the exception past its except block: its traceback holds this frame
                # and with it the query, and Zenoh delivers the reply only when the query is dropped.
                except MessageError as exc:
                    answers.append((robot, self._refused(robot, exc)))
                except Exception as exc:
                    log.exception("batch predict for %s failed", robot)
                    answers.append((robot, self._refused(robot, _internal("predict", exc))))
            if not answers:  # none of these robots is ours: no reply at all
                return
            reply = encode_predict_batch_reply(answers)
            query.reply(keys.batch_predict_key(self.prefix), reply, encoding=ENC_MSGPACK)
            for slot, req, state, delta_v in done:
                self._remember(slot, req, state, delta_v)
            if self._recording:  # the batch as it was on the wire, once (its items name the robots)
                self._record_pair(("predict_batch_request", "predict_batch_reply"), None, raw, reply, time.time_ns())
        except MessageError as err:  # the envelope itself is malformed: nothing was predicted
            self._reply_err(query, self._refused(None, err), ENC_MSGPACK)
        except Exception as exc:
            log.exception("batch predict failed")
            self._reply_err(query, self._refused(None, _internal("batch predict", exc)), ENC_MSGPACK)
        finally:
            self.predict_cpu.add(time.thread_time_ns() - c0)
            self.predict_time.add(time.perf_counter_ns() - t0)

    def _refused(self, robot: str | None, err: MessageError) -> bytes:
        """Count a refused predict; the ErrorReply bytes to answer it with."""
        self._count_error(robot, "predict_errors", err)
        return encode(error_of(err))

    @staticmethod
    def _reply_err(query: zenoh.Query, payload: bytes, encoding: zenoh.Encoding) -> None:
        try:
            query.reply_err(payload, encoding=encoding)
        except Exception:
            log.exception("reply_err failed")

    # ------------------------------------------------------------------ observe
    def _observe(self, robot: str, obs: dict[str, Any], raw: bytes | None) -> None:
        """Queue one robot's measurement for learning; record it unless raw is None (a batch item:
        the caller records the batch)."""
        slot = self.fleet.get(robot)
        if slot is None:
            check_observe(self.config.class_for(robot), robot, obs)
            slot = self._robot(robot)
        else:
            slot.check_observe(obs)
        slot.counters.observes += 1
        slot.last_contact = time.monotonic()
        self.worker.push_observe(slot, obs)
        if self._recording and raw is not None:
            self.recorder.record("observe", robot, raw, time.time_ns())

    def _on_observe(self, sample: zenoh.Sample) -> None:
        t0 = time.perf_counter_ns()
        robot = None
        try:
            robot = self._robot_id(str(sample.key_expr))
            if not self._serves(robot):
                return
            raw = sample.payload.to_bytes()
            self._observe(robot, decode_observe(raw), raw)
        except Exception as exc:
            self._observe_failed(robot, exc)
        finally:
            self.observe_time.add(time.perf_counter_ns() - t0)

    def _on_observe_batch(self, sample: zenoh.Sample) -> None:
        t0 = time.perf_counter_ns()
        try:
            raw = sample.payload.to_bytes()
            items = decode_observe_batch(raw)
            serves = self._serves
            items = {r: item for r, item in items.items() if not keys.is_robot_id(r) or serves(r)}
            if not items:  # every robot in it belongs to other servers
                return
            if self._recording:  # the batch as it was on the wire, once (a bad item in it is reported below)
                self.recorder.record("observe_batch", None, raw, time.time_ns())
            bad_ids: list[str] = []
            for robot, item in items.items():
                if not keys.is_robot_id(robot):  # refused alone: the other robots still learn
                    bad_ids.append(robot)
                    continue
                try:
                    self._observe(robot, check_observe_item(robot, item), None)
                except Exception as exc:  # this robot's measurement only; the others go on
                    self._observe_failed(robot, exc)
            if bad_ids:  # one error for them all: a put cannot make the server publish 64
                shown = ", ".join(repr(r)[:40] for r in bad_ids[:8]) + (", ..." if len(bad_ids) > 8 else "")
                self._observe_failed(None, MessageError(
                    "bad_robot_id", f"observe batch: {len(bad_ids)} robot id(s) not matching "
                    f"{keys.ROBOT_ID_PATTERN} refused ({shown}); the other robots' measurements were taken",
                    field=f"observations.{bad_ids[0][:64]}"))
        except Exception as exc:  # the envelope: no robot to address the error to
            self._observe_failed(None, exc)
        finally:
            self.observe_time.add(time.perf_counter_ns() - t0)

    def _observe_failed(self, robot: str | None, exc: Exception) -> None:
        if isinstance(exc, MessageError):
            err = exc
        else:
            log.exception("observe failed")
            err = _internal("observe", exc)
        self._count_error(robot, "observe_errors", err)
        self._publish_error(robot, err)

    def _publish_error(self, robot: str | None, err: MessageError) -> None:
        """Puts cannot be answered: a malformed Observe is reported on <prefix>/robot/<id>/errors,
        or on <prefix>/errors when it names no valid robot (schemas/keys.py)."""
        if self.session is None:
            return
        key = keys.errors_key(robot, self.prefix) if robot is not None else keys.global_errors_key(self.prefix)
        try:
            self.session.put(key, encode(error_of(err)), encoding=ENC_MSGPACK)
        except Exception:
            log.exception("publishing an error for %s failed", robot)

    # ------------------------------------------------------------------ admin (JSON)
    def _on_admin(self, query: zenoh.Query) -> None:
        robot = None
        try:
            key = str(query.key_expr)
            robot, rest = keys.split_robot_key(key, self.prefix)
            if not self.ownership.answers_admin(robot):  # its owner answers
                return
            op = rest.partition("/")[2]
            if op not in keys.ADMIN_OPS:
                raise MessageError("unknown_op", f"unknown admin op {op!r}; known: {', '.join(keys.ADMIN_OPS)}")
            reply = self._admin(robot, op)
            query.reply(keys.admin_key(robot, op, self.prefix), _json(reply), encoding=ENC_JSON)
        except MessageError as err:
            slot = self.fleet.get(robot) if robot is not None else None
            if slot is not None:
                slot.counters.admin_errors += 1
            self._reply_err(query, encode_json(error_of(err)), ENC_JSON)
        except Exception as exc:
            log.exception("admin failed")
            self._reply_err(query, encode_json(error_reply("internal", f"{type(exc).__name__}: {exc}"[:300])), ENC_JSON)

    def _admin(self, robot: str, op: str) -> dict[str, Any]:
        slot = self.fleet.get(robot)
        if op == "config":
            cls = slot.cls if slot is not None else self.config.class_for(robot)
            return {"v": 1, "robot": robot, "class": cls.name, "config": cls.config_dict()}
        if slot is None:
            raise MessageError("unknown_robot", f"robot {robot} has not contacted this server "
                               f"(admin {op} needs a robot that has sent predict or observe)")
        if op == "info":
            # Recording problems (drops, write errors) must be visible where users look first.
            return {**slot.info_message(self.worker.pairing_report(slot)), "recorder": self.recorder.stats()}
        if op == "snapshot":
            if self.snapshot_hook is None:
                raise MessageError("unavailable", "snapshots are not enabled on this server")
            self.worker.control(slot, "publish")  # snapshot what has been learned up to now
            detail = self.snapshot_hook(slot)
            self._event("snapshot", f"snapshot of {robot}", detail, robot)
            return {"v": 1, "robot": robot, "op": op, "ok": True, "detail": detail or {}}
        self.worker.control(slot, op)  # reset | freeze | unfreeze: applied (and recorded) by the worker
        log.info("admin %s %s", op, robot)
        return {"v": 1, "robot": robot, "op": op, "ok": True}

    def fleet_listing(self, offset: int = 0, limit: int | None = None) -> bytes:
        """The FleetListing JSON of robots [offset, offset + limit) by id (all from offset if limit
        is None). It joins the entries kept at each publication: no learner work, whatever the fleet."""
        slots = self.fleet.sorted_slots()  # the robots it owns (it forgets those it gives up)
        page = slots[offset:] if limit is None else slots[offset:offset + limit]
        own = self.ownership
        head = {"v": 1, "server": self.server_id, "total": len(slots), "offset": offset,
                "servers": sorted(own._members), "conflicts": sorted(own.conflicted)[:1024]}
        if limit is not None:
            head["limit"] = limit
        return b"".join((encode_json(head)[:-1], b',"robots":[', b",".join(s.published.fleet_json for s in page), b"]}"))

    def _on_fleet(self, query: zenoh.Query, key: str) -> None:
        """A FleetListing query on ``key`` (<prefix>/fleet or this server's own listing key)."""
        try:
            offset, limit = _fleet_page(query.parameters)
            query.reply(key, self.fleet_listing(offset, limit), encoding=ENC_JSON)
        except MessageError as err:
            self._reply_err(query, encode_json(error_of(err)), ENC_JSON)
        except Exception as exc:
            log.exception("fleet failed")
            self._reply_err(query, encode_json(error_reply("internal", f"{type(exc).__name__}: {exc}"[:300])), ENC_JSON)

    # ------------------------------------------------------------------ server stats (JSON)
    def stats(self) -> dict[str, Any]:
        w = self.worker
        return {
            "v": 1, "server": self.server_id,
            "uptime_s": round((time.time_ns() - self._started_ns) / 1e9, 3) if self._started_ns else 0.0,
            "robots": len(self.fleet),
            "robots_evicted": self.fleet.evicted,
            "predict_handler_us": self.predict_time.summary_us(),
            "predict_handler_cpu_us": self.predict_cpu.summary_us(),
            "observe_handler_us": self.observe_time.summary_us(),
            "gc_pause_us": self.gc_pauses.summary_us(),
            "gc_long_pauses": self.gc_pauses.long_pauses(),
            "learning": {"queued": w.queued(), "capacity": w.capacity, "dropped": w.dropped,
                         "processed": w.processed, "internal_errors": w.internal_errors, "last_error": w.last_error,
                         "publications_deferred": w.publications.deferred, "publications_waiting": w.publications.waiting,
                         **w.describe()},
            "errors_unattributed": self.errors_unattributed,
            "other_servers": sorted(self.other_servers),
            "ownership": self.ownership.stats(),
            "recorder": self.recorder.stats(),
        }

    def _on_stats(self, query: zenoh.Query) -> None:
        try:
            query.reply(self._stats_key, _json(self.stats()), encoding=ENC_JSON)
        except Exception as exc:
            log.exception("stats failed")
            self._reply_err(query, encode_json(error_reply("internal", f"{type(exc).__name__}: {exc}"[:300])), ENC_JSON)
