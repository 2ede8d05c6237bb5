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
from typing import Callable, Generic, Protocol, Sequence, TypeVar


class _Published(Protocol):
    last_publish: float


S = TypeVar("S", bound=_Published)
T = TypeVar("T")

SPREAD = 0.5
"""a summary round is spread over this fraction of the interval (the rest is slack for a busy worker)"""


class PublicationBudget(Generic[S]):
    """A token bucket of ``per_second`` publications (0: no limit), holding at most the tokens of
    one ``interval`` (at least one)."""

    def __init__(self, per_second: float, interval: float) -> None:
        if not per_second >= 0.0 or not math.isfinite(per_second):
            raise ValueError(f"publish_budget must be a number of publications per second >= 0, got {per_second!r}")
        self.per_second = float(per_second)
        self.interval = float(interval)
        self.burst = max(1.0, self.per_second * self.interval)
        self._tokens = self.burst
        self._refilled: float | None = None
        self.deferred = 0
        """publications that were due but waited for the budget"""

    def due(self, touched: Sequence[S] | set[S], now: float) -> list[S]:
        """The robots of ``touched`` to publish now: those whose last publication is at least
        ``interval`` old, as many as the budget allows, the longest unpublished first."""
        interval = self.interval
        due = [s for s in touched if now - s.last_publish >= interval]
        if not self.per_second or not due:
            return due
        if self._refilled is not None:
            self._tokens = min(self.burst, self._tokens + (now - self._refilled) * self.per_second)
        self._refilled = now
        allowed = int(self._tokens)
        if len(due) > allowed:
            due.sort(key=lambda s: s.last_publish)
            self.deferred += len(due) - allowed
            due = due[:allowed]
        self._tokens -= len(due)
        return due


class SummaryRounds(Generic[T]):
    """Every ``interval`` (longer if the round's robots outnumber ``per_second`` × interval; 0: no
    limit), a round over the robots ``members()`` returns then; :meth:`due` hands them out in step
    with the clock, all of them by ``SPREAD`` of the round. A round that a busy worker could not
    finish is finished at the start of the next one."""

    def __init__(self, interval: float, members: Callable[[], list[T]], start: float, per_second: float = 0.0) -> None:
        if not per_second >= 0.0 or not math.isfinite(per_second):
            raise ValueError(f"summary_budget must be a number of records per second >= 0, got {per_second!r}")
        self.interval = float(interval)
        self.per_second = float(per_second)
        self._members = members
        self._round: list[T] = []
        self._done = 0
        self._start = start
        self._length = self.interval  # of the round under way
        self._next = start + self.interval

    def due(self, now: float) -> list[T]:
        out: list[T] = []
        if now >= self._next:
            out = self._round[self._done:]
            self._round, self._done = list(self._members()), 0
            n = len(self._round)
            self._length = max(self.interval, n / self.per_second) if self.per_second else self.interval
            self._start, self._next = now, now + self._length
        n = len(self._round)
        span = SPREAD * self._length
        target = n if now - self._start >= span else min(n, math.ceil(n * (now - self._start) / span))
        if target > self._done:
            out = out + self._round[self._done:target]
            self._done = target
        return out

    def next_due(self) -> float:
        """When :meth:`due` has something again (the clock of ``start``)."""
        n = len(self._round)
        if self._done >= n:
            return self._next
        return self._start + SPREAD * self._length * (self._done + 1) / n
