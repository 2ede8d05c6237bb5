"""Delay alignment: pair a measurement with the command it answers, by the sender's timestamps.

A measurement stamped t_meas (sender's clock) answers the command issued at about t_meas − τ.
The history keeps the most recent commands of one robot; ``match`` returns the command whose
stamp is nearest to t_meas − τ, if it lies within ``tolerance``. Pure: no clock of its own.
The rules built on it (seq, duplicates, early observes, clock steps) are service/pairer.py's and
are written down in docs/wire.md, "Pairing rules".
"""
from __future__ import annotations

import bisect
from collections import deque
from itertools import islice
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
    collection (Command objects in the histories made full collections long enough to stall the
    predicts that wait for them). ``match``/``by_seq`` build the Command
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
        self._used: deque[bool] = deque()  # learned already: a command is labelled once (docs/wire.md)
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
            self._used.insert(i, False)
        else:
            times.append(t)
            self._seqs.append(seq)
            self._states.append(state)
            self._dvs.append(delta_v)
            self._used.append(False)
        while len(times) > self.capacity:
            times.popleft()
            self._seqs.popleft()
            self._states.popleft()
            self._dvs.popleft()
            self._used.popleft()

    def _command(self, i: int) -> Command:
        return Command(self._times[i], self._seqs[i], self._states[i], self._dvs[i])

    def match(self, t_meas: float, tau: float, tolerance: float) -> Command | None:
        """The command nearest to t_meas − tau, or None if none lies within tolerance."""
        i = self.nearest(t_meas - tau, tolerance)
        return None if i is None else self._command(i)

    def nearest(self, target: float, tolerance: float) -> int | None:
        """Index of the command nearest to ``target``, or None if none lies within tolerance."""
        if not self._times:
            return None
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
        return best

    def by_seq(self, seq: int) -> Command | None:
        """The command with this sequence number, if still held (newest first)."""
        i = self.find_seq(seq)
        return None if i is None else self._command(i)

    def find_seq(self, seq: int, depth: int | None = None) -> int | None:
        """Index of the newest command with this seq among the newest ``depth`` (all if None)."""
        seqs = self._seqs
        stop = -1 if depth is None else max(-1, len(seqs) - 1 - depth)
        for i in range(len(seqs) - 1, stop, -1):
            if seqs[i] == seq:
                return i
        return None

    def command(self, i: int) -> Command:
        return self._command(i)

    def t_of(self, i: int) -> float:
        return self._times[i]

    def is_used(self, i: int) -> bool:
        return self._used[i]

    def set_used(self, i: int) -> None:
        self._used[i] = True

    def set_delta_v(self, i: int, delta_v: Any) -> None:
        """Replace the Δv of command i by the one the robot really received (docs/wire.md)."""
        self._dvs[i] = delta_v

    @property
    def newest_t(self) -> float | None:
        return self._times[-1] if self._times else None

    @property
    def newest_seq(self) -> int | None:
        return self._seqs[-1] if self._seqs else None

    def recent(self, since: float, n_axes: int) -> tuple[np.ndarray, np.ndarray]:
        """(stamps, v_cmd = v_des + Δv applied) of the commands stamped >= since, oldest first."""
        times = self._times
        n = len(times)
        start = bisect.bisect_left(times, since)
        if start >= n:
            return np.zeros(0), np.zeros((0, n_axes))
        ts = np.array(list(islice(times, start, n)), dtype=np.float64)
        u = np.array([s[:n_axes] for s in islice(self._states, start, n)], dtype=np.float64)
        u += np.array(list(islice(self._dvs, start, n)), dtype=np.float64)
        return ts, u

    def clear(self) -> None:
        for column in (self._times, self._seqs, self._states, self._dvs, self._used):
            column.clear()

    def summary(self) -> dict[str, Any]:
        return {"held": len(self._times), "capacity": self.capacity, "out_of_order": self.out_of_order}
