"""Sharing one fleet between the servers on a prefix: every robot has one owner, which alone
answers and learns it; when the owner goes, another takes the robot over with its model.

Who owns what: rendezvous hashing over the live servers. Each server sees the others' liveliness
tokens ``<prefix>/server/<id>``; the owner a robot should have is the live server with the highest
``score(server, robot)`` (a 64-bit hash of both ids). Every server computes the same answer from
the same set with nothing exchanged; when a server leaves, only its robots move (spread over the
others by the same hash), and when it comes back, only those move back. No fleet file needs to
name a server, and a standby is simply one more server.

Ownership is claimed, not assumed: the owner holds a liveliness token ``<prefix>/owner/<robot>/<server>``
for each robot it serves, so ``liveliness get <prefix>/owner/**`` lists the whole layout, and Zenoh
itself removes a dead server's tokens. A server claims a robot only when the hash picks it AND no
other server holds the robot's token; it gives a robot up (a final model record, then the token)
when the hash picks another live server. A robot claimed by two servers at once (two servers that
started together, each not yet seeing the other) is detected by both through the other's token,
counted and reported on both (stats, a warning, an ``ownership_conflict`` event); the one with the
lower score for the robot gives it up.

Models move through the key space (service/replica.py): while other servers are up, the owner puts
each changed model every ``model_interval`` seconds on ``<prefix>/robot/<id>/model``; every server
keeps the latest; the new owner restores from its copy and goes on learning. A robot handed over
by a live (or cleanly stopping) server is claimed once that server's final record is there, or
after ``handover_wait`` at most; one whose owner was killed is claimed at once with the latest record.
"""
from __future__ import annotations

import hashlib
import logging
import threading
import time
from typing import TYPE_CHECKING, Any

import zenoh

from ffcomp.schemas import codec, keys
from ffcomp.service.replica import ModelRecord, ModelReplica, undeclare_all

if TYPE_CHECKING:
    from ffcomp.service.robot import RobotSlot
    from ffcomp.service.server import Server

log = logging.getLogger("ffcomp.ownership")

MODEL_INTERVAL_S = 0.5  # s between puts of a changed model (what a takeover can lose, at most, plus the queue)
SETTLE_S = 0.5  # s a server that joins others waits before claiming new robots: they see its token first
HANDOVER_WAIT_S = 1.0  # s to wait for the final record of a robot its live owner gave up
RECONCILE_S = 0.2  # s between looks at who should own what (also woken by every change)


def score(server_id: str, robot: str) -> int:
    """The rendezvous score of ``server_id`` for ``robot``: the same on every host and Python run."""
    return int.from_bytes(hashlib.blake2b(f"{server_id}/{robot}".encode(), digest_size=8).digest(), "big")


def owner_of(robot: str, servers: Any) -> str:
    """The server that should own ``robot`` among ``servers`` (highest score; ids break ties)."""
    return max(servers, key=lambda s: (score(s, robot), s))


class Ownership:
    """One server's side of the shared fleet; the server calls :meth:`serves` on every message."""

    def __init__(self, server: "Server", *, model_interval: float = MODEL_INTERVAL_S, settle: float = SETTLE_S,
                 handover_wait: float = HANDOVER_WAIT_S) -> None:
        self.server = server
        self.me = server.server_id
        self.prefix = server.prefix
        self.model_interval = model_interval
        self.settle = settle
        self.handover_wait = handover_wait
        self.replica: ModelReplica | None = None
        self._owned: dict[str, Any] = {}  # robot -> its owner token (read without the lock: one dict lookup)
        self._members: frozenset[str] = frozenset({self.me})
        self._desired: dict[str, bool] = {}  # robot -> the hash picks me (for the current members)
        self._claimants: dict[str, set[str]] = {}  # robot -> other servers holding its owner token
        self._gone: dict[str, tuple[str, float]] = {}  # robot -> (server whose token went, monotonic time)
        self._yield: set[str] = set()  # robots to give up after a conflict
        self._epoch: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self._put_version: dict[str, int] = {}  # robot -> published version last put
        self._put_at: dict[str, float] = {}  # robot -> monotonic time of its last periodic put
        self._lock = threading.RLock()  # claims and releases (handler threads and the ownership thread)
        self._wake = threading.Event()
        self._stopping = False
        self._settled_at = float("inf")  # no claim of a new robot before start() has seen the others
        self._thread: threading.Thread | None = None
        self._entities: list[Any] = []
        self._session: zenoh.Session | None = None
        self._look_tokens = False  # a server joined: read every owner token before rebalancing
        self.claims = 0
        self.takeovers = 0
        """claims whose model came from another server's record"""
        self.releases = 0
        self.conflicts = 0
        self.conflicted: dict[str, str] = {}  # robot -> the other server that claimed it (latest)
        self.model_puts = 0
        self.put_errors = 0

    # ------------------------------------------------------------------ life cycle
    def start(self, session: zenoh.Session, others: set[str]) -> None:
        """Before the endpoints are declared: learn the layout (owner tokens, models) synchronously."""
        self._members = frozenset({self.me, *others})
        self._session = session
        liveliness = session.liveliness()
        self._entities.append(liveliness.declare_subscriber(keys.owner_wildcard(self.prefix), self._on_owner_token,
                                                            history=True))
        self._read_owner_tokens(timeout=2.0)
        self.replica = ModelReplica(session, self.prefix)
        self.replica.on_final = self._wake.set  # a robot handed over: claim it without waiting for the next look
        self.replica.start()

    def begin(self) -> None:
        """After the server token is declared: claims may start (after SETTLE_S when others are up)."""
        self._settled_at = time.monotonic() + (self.settle if len(self._members) > 1 else 0.0)
        self._thread = threading.Thread(target=self._run, name="ffcomp-ownership", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """On a clean stop: every owned robot's final record (when others can take it), then its token.
        The slots stay in the fleet: the shutdown snapshots still write them."""
        self._stopping = True
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        hand_over = len(self._members) > 1
        with self._lock:
            for robot in list(self._owned):
                self._release(robot, "stop", remove=False, final=hand_over)
        undeclare_all(self._entities)
        self._entities = []
        if self.replica is not None:
            self.replica.stop()

    # ------------------------------------------------------------------ the hot path
    def serves(self, robot: str) -> bool:
        """True if this server answers and learns ``robot`` (claiming it now if it is free and ours)."""
        if robot in self._owned:
            return True
        if self._stopping or not self._wanted(robot):
            return False
        with self._lock:
            return self._claim_if_free(robot, "contact")

    def answers_admin(self, robot: str) -> bool:
        """Admin ops on ``robot`` are answered here: its owner, or (nobody owns it) the server the hash picks."""
        return robot in self._owned or (self._wanted(robot) and not self._claimants.get(robot))

    def forget(self, robot: str) -> None:
        """The robot is gone from this server (evicted, never learned): drop its token, no record.
        Called with the fleet's lock held, so it takes no lock of its own (the pop is atomic)."""
        token = self._owned.pop(robot, None)
        if token is not None:
            try:
                token.undeclare()
            except Exception:
                log.debug("owner token undeclare failed", exc_info=True)

    def owned(self) -> list[str]:
        return list(self._owned)

    def _wanted(self, robot: str) -> bool:
        want = self._desired.get(robot)
        if want is None:
            want = self._desired[robot] = owner_of(robot, self._members) == self.me
        return want

    # ------------------------------------------------------------------ membership and tokens
    def members_changed(self, others: set[str]) -> None:
        if not self._members.issuperset(others):
            self._look_tokens = True
        self._members = frozenset({self.me, *others})
        self._desired = {}  # a fresh cache: a handler may be reading the old one
        self._wake.set()

    def _on_owner_token(self, sample: zenoh.Sample) -> None:
        try:
            self._token_seen(str(sample.key_expr), present=sample.kind == zenoh.SampleKind.PUT)
        except Exception:  # diagnostics must never take the server down
            log.exception("owner token")

    def _token_seen(self, key: str, present: bool) -> None:
        try:
            robot, other = keys.split_owner_key(key, self.prefix)
        except ValueError:
            return
        if other == self.me:
            return
        if present:
            claimants = self._claimants.setdefault(robot, set())
            seen = other in claimants  # read again (_read_owner_tokens): one conflict, counted once
            claimants.add(other)
            self._gone.pop(robot, None)
            if robot in self._owned and not seen:
                self._conflict(robot, other)
        else:
            claimants = self._claimants.get(robot)
            if claimants is not None:
                claimants.discard(other)
                if not claimants:
                    del self._claimants[robot]
            self._gone[robot] = (other, time.monotonic())
            self._wake.set()

    def _conflict(self, robot: str, other: str) -> None:
        self.conflicts += 1
        self.conflicted[robot] = other
        keeps = other if score(other, robot) > score(self.me, robot) else self.me
        log.warning("robot %s is claimed by server %s too (two owners would learn it apart): %s keeps it",
                    robot, other, keeps)
        self.server._event("ownership_conflict", f"robot {robot} claimed by {self.me} and {other}; {keeps} keeps it",
                           {"robot": robot, "servers": sorted((self.me, other)), "keeps": keeps}, robot)
        if keeps != self.me:
            self._yield.add(robot)
            self._wake.set()

    # ------------------------------------------------------------------ claims and releases
    def _handover_ready(self, robot: str) -> bool:
        """A robot whose owner gave it up (its token went) may be claimed: the final record is here,
        or its owner is gone (killed: nothing more will come), or the wait is over."""
        gone = self._gone.get(robot)
        if gone is None:
            return True
        other, since = gone
        rec = self.replica.latest(robot) if self.replica is not None else None
        if rec is not None and rec.server == other and rec.final:
            return True
        return other not in self._members or time.monotonic() - since >= self.handover_wait

    def _claim_if_free(self, robot: str, why: str) -> bool:
        """Claim ``robot`` (lock held) if no other server holds it; True if this server owns it now."""
        if robot in self._owned:
            return True
        if self._stopping or self._claimants.get(robot) or not self._handover_ready(robot):
            return False
        if time.monotonic() < self._settled_at and robot not in self._gone:
            return False  # a new robot, while the others may not see this server yet (one given up is safe)
        srv = self.server
        rec = self.replica.latest(robot) if self.replica is not None else None
        slot = srv.fleet.get(robot)
        adopted = None
        # another server's record is newer than anything here; one of ours only if it holds more
        if rec is not None and (slot is None or rec.server != self.me or rec.n > slot.n):
            try:
                adopted = srv.fleet.install(robot, rec.compensator(), rec.n)
            except Exception as exc:  # a record that does not fit this server's class for the robot
                log.warning("robot %s: the model record from %s is not used: %s", robot, rec.server, exc)
        epoch = max(self._epoch.get(robot, 0), rec.epoch if rec is not None else 0) + 1
        token = srv.session.liveliness().declare_token(keys.owner_token_key(robot, self.me, self.prefix))
        self._owned[robot] = token
        self._epoch[robot], self._seq[robot] = epoch, 0
        self._put_version.pop(robot, None)
        self._gone.pop(robot, None)
        self.claims += 1
        detail: dict[str, Any] = {"robot": robot, "epoch": epoch, "why": why}
        if adopted is not None:
            self.takeovers += 1
            detail.update(model_from=rec.server, n=rec.n, final=rec.final)
            for hook in srv.on_robot_adopted:
                try:
                    hook(adopted)
                except Exception:
                    log.exception("robot-adopted hook %r failed", hook)
        log.info("robot %s claimed (%s)%s", robot, why,
                 f", model from {rec.server} at n={rec.n}" if adopted is not None else "")
        srv._event("claim", f"{self.me} owns robot {robot}", detail, robot)
        return True

    def _release(self, robot: str, why: str, *, remove: bool = True, final: bool = True) -> None:
        """Give ``robot`` up (lock held): stop serving it, put its final record, drop the token."""
        token = self._owned.pop(robot, None)
        if token is None:
            return
        srv = self.server
        slot = srv.fleet.get(robot)
        if slot is not None and final:
            try:
                srv.worker.control(slot, "publish")  # what the worker has learned up to now
            except Exception as exc:  # learning is stuck or gone: the model last published goes instead
                log.warning("robot %s: could not publish its newest learning before the hand-over: %s", robot, exc)
            try:
                self._put(slot, final=True)
            except Exception as exc:
                self.put_errors += 1
                log.warning("robot %s: final model record failed: %s", robot, exc)
        try:
            token.undeclare()
        except Exception:
            log.debug("owner token undeclare failed", exc_info=True)
        if remove and slot is not None:
            srv.fleet.remove(robot)
        self.releases += 1
        log.info("robot %s released (%s)", robot, why)
        srv._event("release", f"{self.me} gave robot {robot} up ({why})", {"robot": robot, "why": why}, robot)

    def _put(self, slot: "RobotSlot", *, final: bool) -> None:
        pub = slot.published
        robot = slot.robot
        self._seq[robot] = seq = self._seq.get(robot, 0) + 1
        rec = ModelRecord(robot=robot, server=self.me, epoch=self._epoch.get(robot, 1), seq=seq, n=pub.n,
                          taken_ns=pub.taken_ns, final=final, robot_class=slot.cls.name,
                          state=codec.encode(pub.comp.get_state()))
        assert self.replica is not None
        self.replica.put(rec)
        self._put_version[robot] = pub.version
        self.model_puts += 1

    # ------------------------------------------------------------------ the ownership thread
    def _run(self) -> None:
        while not self._stopping:
            try:
                if self._look_tokens:
                    self._look_tokens = False
                    self._read_owner_tokens()
                self._reconcile()
                if len(self._members) > 1:
                    self._put_changed()
            except Exception:  # keep looking: a passing fault must not end the sharing
                log.exception("ownership")
            self._wake.wait(RECONCILE_S)
            self._wake.clear()

    def _read_owner_tokens(self, timeout: float = 1.0) -> None:
        """Every owner token there is, now: at start (the layout), and when a server joins, since
        one that joins (two partitions that heal) may already own robots this one owns, and its tokens
        can arrive after its server token. Read before rebalancing, they make the double claim a conflict on both sides (counted, reported)
        instead of a quiet hand-over on one."""
        for reply in self._session.liveliness().get(keys.owner_wildcard(self.prefix), timeout=timeout):
            if reply.ok is not None:
                self._token_seen(str(reply.ok.key_expr), present=True)

    def _reconcile(self) -> None:
        if self._thread is None:  # before begin(): the layout is still being learned
            return
        srv = self.server
        with self._lock:
            for robot in list(self._owned):
                if self._stopping:
                    return
                if robot in self._yield or not self._wanted(robot):
                    self._release(robot, "conflict" if robot in self._yield else "rebalance")
            self._yield.clear()
            known = set(self._gone)
            if self.replica is not None:
                known.update(self.replica.robots())
            known.update(s.robot for s in srv.fleet.slots())
            for robot in known:
                if self._stopping:
                    return
                if robot in self._owned:
                    continue
                if self._wanted(robot):
                    self._claim_if_free(robot, "takeover" if robot in self._gone else "layout")
                elif time.monotonic() >= self._settled_at and srv.fleet.get(robot) is not None \
                        and self._claimants.get(robot):
                    srv.fleet.remove(robot)  # restored here, but owned elsewhere: not ours to list

    def _put_changed(self) -> None:
        now = time.monotonic()
        for robot in list(self._owned):
            slot = self.server.fleet.get(robot)
            if (slot is None or self._put_version.get(robot) == slot.published.version
                    or now - self._put_at.get(robot, -1e9) < self.model_interval):
                continue
            try:
                self._put(slot, final=False)
                self._put_at[robot] = now
            except Exception as exc:
                self.put_errors += 1
                log.warning("robot %s: model record failed: %s", robot, exc)

    # ------------------------------------------------------------------ reports
    def stats(self) -> dict[str, Any]:
        return {
            "servers": sorted(self._members), "settled": time.monotonic() >= self._settled_at,
            "owned": len(self._owned), "claims": self.claims,
            "takeovers": self.takeovers, "releases": self.releases, "conflicts": self.conflicts,
            "conflicted_robots": dict(sorted(self.conflicted.items())[:32]), "model_puts": self.model_puts,
            "put_errors": self.put_errors,
            "replica": self.replica.stats() if self.replica is not None else None,
        }
