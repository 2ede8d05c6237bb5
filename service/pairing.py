"""Delay alignment: pair a measurement with the command it answers, by the sender's timestamps.

A measurement stamped t_meas (sender's clock) answers the command issued at about t_meas − τ.
The history keeps the most recent commands of one robot; ``match`` returns the command whose
stamp is nearest to t_meas − τ, if it lies within ``tolerance``. Pure: no clock of its own.
"""
from __future__ import annotations

import bisect
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from ffcomp.service.errors import ConfigError


@dataclass(frozen=True, slots=True)
class Command:
    t: float
    """sender's timestamp of the predict request (s)"""
    seq: int
    state: np.ndarray
    """learner input s(t) (raw, un-normalised)"""
    delta_v: np.ndarray | tuple[float, ...]
    """the compensation actually applied (the server keeps the floats it answered, as a tuple)"""


class CommandHistory:
    """Bounded, time-ordered history of one robot's commands.

    Stored column-wise (stamps, seqs, states, Δv in four deques) rather than as Command objects:
    floats, ints, numpy arrays and tuples of floats are not tracked by Python's cyclic garbage
    collector, so a server holding thousands of commands per robot adds nothing to a full
    collection (measured: 27 robots' histories made a full collection take 3 ms in-process and
    8.6 ms on the busy server, a stall predict waits for). ``match``/``by_seq`` build the Command
    they return.
    """

    def __init__(self, capacity: int = 2048) -> None:
        if isinstance(capacity, bool) or not isinstance(capacity, (int, np.integer)) or capacity < 1:
            raise ConfigError(f"capacity must be an integer >= 1, got {capacity!r}")
        self.capacity = int(capacity)
        self._times: deque[float] = deque()
        self._seqs: deque[int] = deque()
        self._states: deque[np.ndarray] = deque()
        self._dvs: deque[Any] = deque()
        self.out_of_order = 0  # commands that arrived with an older stamp than the newest one

    def __len__(self) -> int:
        return len(self._times)

    def add(self, cmd: Command) -> None:
        self.add_values(cmd.t, cmd.seq, cmd.state, cmd.delta_v)

    def add_values(self, t: float, seq: int, state: np.ndarray, delta_v: Any) -> None:
        """Like add(Command(...)) without the object. ``delta_v``: an array or a tuple of floats
        (a list would be a tracked object again)."""
        times = self._times
        if times and t < times[-1]:
            # Rare (reordered network delivery): keep order by inserting in place.
            self.out_of_order += 1
            i = bisect.bisect_right(times, t)
            times.insert(i, t)
            self._seqs.insert(i, seq)
            self._states.insert(i, state)
            self._dvs.insert(i, delta_v)
        else:
            times.append(t)
            self._seqs.append(seq)
            self._states.append(state)
            self._dvs.append(delta_v)
        while len(times) > self.capacity:
            times.popleft()
            self._seqs.popleft()
            self._states.popleft()
            self._dvs.popleft()

    def _command(self, i: int) -> Command:
        return Command(self._times[i], self._seqs[i], self._states[i], self._dvs[i])

    def match(self, t_meas: float, tau: float, tolerance: float) -> Command | None:
        """The command nearest to t_meas − tau, or None if none lies within tolerance."""
        if not self._times:
            return None
        target = t_meas - tau
        times = self._times
        # Measurements mostly answer recent commands: search from the newest end.
        n = len(times)
        if target >= times[-1]:
            best = n - 1
        elif target <= times[0]:
            best = 0
        else:
            i = bisect.bisect_left(times, target)  # deque supports indexing; O(log n) probes
            best = i if abs(times[i] - target) < abs(times[i - 1] - target) else i - 1
        if abs(times[best] - target) > tolerance:
            return None
        return self._command(best)

    def by_seq(self, seq: int) -> Command | None:
        """The command with this sequence number, if still held (newest first)."""
        seqs = self._seqs
        for i in range(len(seqs) - 1, -1, -1):
            if seqs[i] == seq:
                return self._command(i)
        return None

    def clear(self) -> None:
        for column in (self._times, self._seqs, self._states, self._dvs):
            column.clear()

    def summary(self) -> dict[str, Any]:
        return {"held": len(self._times), "capacity": self.capacity, "out_of_order": self.out_of_order}
