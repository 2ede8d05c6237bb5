"""Pacing of the learning worker's per-robot chores, so that none comes as one long burst.

The worker holds the GIL for whatever Python it runs between two learned samples, and a predict
waits for it. Two chores grow with the number of robots:

* publishing a robot's model (a copy of it) after it learned: ``PublicationBudget`` caps the
  publications per second over all robots, the robots unpublished longest first, so a large fleet
  gets older (still bounded) models instead of a worker busy copying them;
* the periodic summary record of every robot: ``SummaryRounds`` spreads one round over the first
  half of the interval instead of writing all of them at once, and with more robots than a
  budget of records per second allows, makes the rounds longer (each robot's summary less often;
  the log grows by the budget, not by the fleet).

Both are pure bookkeeping on the caller's clock (no threads, no sleeping).
"""
from __future__ import annotations

import math
from typing import Callable, Generic, Iterable, Protocol, TypeVar


class _Published(Protocol):
    last_publish: float
    dirty: bool


S = TypeVar("S", bound=_Published)
T = TypeVar("T")

SPREAD = 0.5
"""a summary round is spread over this fraction of the interval (the rest is slack for a busy
worker), unless the budget needs the whole round"""
TICK = 0.01
"""s: summaries are handed out at most this often (an idle worker wakes no more often for them)"""


class PublicationBudget(Generic[S]):
    """A token bucket of ``per_second`` publications (0: no limit): over any stretch of time at
    most the budget of that stretch plus one ``interval``'s worth (at least one). Robots that
    changed but could not be published yet (their interval, or the budget) wait in it and are
    published when due, the longest unpublished first, whether or not they change again."""

    def __init__(self, per_second: float, interval: float) -> None:
        if not per_second >= 0.0 or not math.isfinite(per_second):
            raise ValueError(f"publish_budget must be a number of publications per second >= 0, got {per_second!r}")
        self.per_second = float(per_second)
        self.interval = float(interval)
        self.burst = max(1.0, self.per_second * self.interval)
        self._tokens = self.burst
        self._refilled: float | None = None
        self._waiting: set[S] = set()
        self.deferred = 0
        """times a robot's due publication waited for the budget (once per call it waited)"""

    @property
    def waiting(self) -> int:
        return len(self._waiting)

    def due(self, candidates: Iterable[S], now: float) -> list[S]:
        """Of ``candidates`` and of the robots that waited before, those to publish now: changed
        (dirty) and last published at least ``interval`` ago, as many as the budget allows. The
        changed ones left wait for a later call, whether they change again or not."""
        interval = self.interval
        pool = set(candidates)
        if self._waiting:
            pool |= self._waiting
        changed = [s for s in pool if s.dirty]
        due = [s for s in changed if now - s.last_publish >= interval]
        if self.per_second:
            if self._refilled is not None:
                gained = (now - self._refilled) * self.per_second
                # a long gap between calls earns its own budget, not just one interval's worth
                self._tokens = min(max(self.burst, gained), self._tokens + gained)
            self._refilled = now
            allowed = int(self._tokens)
            if len(due) > allowed:
                due.sort(key=lambda s: s.last_publish)
                self.deferred += len(due) - allowed
                due = due[:allowed]
            self._tokens -= len(due)
        self._waiting = set(changed).difference(due)
        return due

    def next_due(self, now: float) -> float | None:
        """When a waiting robot can be published next (None: none waits)."""
        if not self._waiting:
            return None
        t = min(s.last_publish for s in self._waiting) + self.interval
        if self.per_second and self._tokens < 1.0:
            t = max(t, now + (1.0 - self._tokens) / self.per_second)
        return t


class SummaryRounds(Generic[T]):
    """Every ``interval``, a round over the robots ``members()`` returns then; :meth:`due` hands
    them out in step with the clock, all of them by ``SPREAD`` of the interval, or, if that would
    take more than ``per_second`` records per second (0: no limit), at that rate, the round then
    lasting as long as it needs. A round that a busy worker could not finish is finished at the
    start of the next one."""

    def __init__(self, interval: float, members: Callable[[], list[T]], start: float, per_second: float = 0.0) -> None:
        if not per_second >= 0.0 or not math.isfinite(per_second):
            raise ValueError(f"summary_budget must be a number of records per second >= 0, got {per_second!r}")
        self.interval = float(interval)
        self.per_second = float(per_second)
        self._members = members
        self._round: list[T] = []
        self._done = 0
        self._start = start
        self._span = SPREAD * self.interval  # the round under way hands its robots out over this
        self._next = start + self.interval

    def due(self, now: float) -> list[T]:
        out: list[T] = []
        if now >= self._next:
            out = self._round[self._done:]
            self._round, self._done = list(self._members()), 0
            n = len(self._round)
            # spread over SPREAD of the interval, or, when the budget needs longer, at the budget's
            # rate over the whole round
            self._span = max(SPREAD * self.interval, n / self.per_second if self.per_second else 0.0)
            self._start, self._next = now, now + max(self.interval, self._span)
        n = len(self._round)
        elapsed = now - self._start
        target = n if elapsed >= self._span else min(n, math.ceil(n * elapsed / self._span))
        if target > self._done:
            out = out + self._round[self._done:target]
            self._done = target
        return out

    def next_due(self) -> float:
        """When :meth:`due` has something again (the clock of ``start``); at most every TICK."""
        n = len(self._round)
        if self._done >= n:
            return self._next
        step = max(1, math.ceil(n * TICK / self._span))
        return self._start + self._span * min(n, self._done + step) / n
