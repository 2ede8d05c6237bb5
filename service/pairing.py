"""Delay alignment: pair a measurement with the command it answers, by the sender's timestamps.

A measurement stamped t_meas (sender's clock) answers the command issued at about t_meas − τ.
The history keeps the most recent commands of one robot; ``match`` returns the command whose
stamp is nearest to t_meas − τ, if it lies within ``tolerance``. Pure: no clock of its own.
The rules built on it (seq, duplicates, early observes, clock steps) are service/pairer.py's and
are written down in docs/wire.md, "Pairing rules".
"""
from __future__ import annotations

import bisect
from array import array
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

    Stored column-wise in containers whose elements Python's cyclic garbage collector does not
    visit: stamps, seqs and Δv in ``array.array`` (Δv flat, ``len(Δv)`` floats per command), the
    used flags in a ``bytearray``, states as the rows of a numpy array. A full collection walks
    every element of a tracked container, even of one holding only floats, so with histories held
    in deques a full collection grew with every command held by any robot, and with many robots
    its pauses stalled the predicts waiting behind it (``bench/gc_history.py`` measures both).
    ``match``/``by_seq`` build the Command they return (its state a copy of the stored row, its Δv
    a tuple of floats).

    The live commands are positions [lo, hi) of every column; evicting moves ``lo`` on, and the
    dead prefix is cut off once it is as long as the capacity (a copy per ``capacity`` commands).
    """

    def __init__(self, capacity: int = 2048) -> None:
        if isinstance(capacity, bool) or not isinstance(capacity, (int, np.integer)) or capacity < 1:
            raise ConfigError(f"capacity must be an integer >= 1, got {capacity!r}")
        self.capacity = int(capacity)
        self.out_of_order = 0  # commands that arrived with an older stamp than the newest one
        self._rows = 2 * self.capacity + 1  # room for the live window and a dead prefix
        self._states: np.ndarray | None = None  # (rows, len(state)), from the first command
        self._width = 0  # len(Δv), from the first command
        self.clear()

    def __len__(self) -> int:
        return self._hi - self._lo

    def add(self, cmd: Command) -> None:
        self.add_values(cmd.t, cmd.seq, cmd.state, cmd.delta_v)

    def add_values(self, t: float, seq: int, state: np.ndarray, delta_v: Any) -> None:
        """Like add(Command(...)) without the object. ``state`` and ``delta_v``: sequences of
        floats of the same lengths for every command of the history. A value that does not fit
        (a length, a seq beyond int64) is a ValueError/OverflowError and changes nothing."""
        t, dv = float(t), array("d", delta_v)
        states = self._states
        if states is None:
            states = self._states = np.empty((self._rows, len(state)))
            self._width = len(dv)
        elif len(state) != states.shape[1] or len(dv) != self._width:
            raise ValueError(f"a command of {len(state)} state and {len(dv)} Δv values in a history of "
                             f"{states.shape[1]} and {self._width}")
        if self._hi == self._rows:
            self._compact()
        times, lo, hi, m = self._times, self._lo, self._hi, self._width
        states[hi] = state  # into the free row first: a state that is no row of floats fails here
        if hi > lo and t < times[-1]:
            # Rare (reordered network delivery): keep order by inserting in place.
            i = bisect.bisect_right(times, t, lo, hi)
            self._seqs.insert(i, seq)  # the first column changed: a seq beyond int64 fails here
            self.out_of_order += 1
            times.insert(i, t)
            self._used.insert(i, 0)
            self._dvs[i * m:i * m] = dv
            row = states[hi].copy()
            states[i + 1:hi + 1] = states[i:hi]
            states[i] = row
        else:
            self._seqs.append(seq)
            times.append(t)
            self._used.append(0)
            self._dvs.extend(dv)
        self._hi = hi + 1
        if self._hi - lo > self.capacity:
            self._lo = lo + 1

    def _compact(self) -> None:
        """Cut the dead prefix: the live window moves to position 0."""
        lo, hi = self._lo, self._hi
        for column in (self._times, self._seqs, self._used):
            del column[:lo]
        del self._dvs[:lo * self._width]
        if self._states is not None:
            self._states[:hi - lo] = self._states[lo:hi]
        self._lo, self._hi = 0, hi - lo

    def _command(self, i: int) -> Command:
        j, m = self._lo + i, self._width
        assert self._states is not None
        return Command(self._times[j], self._seqs[j], self._states[j].copy(), tuple(self._dvs[j * m:j * m + m]))

    def match(self, t_meas: float, tau: float, tolerance: float) -> Command | None:
        """The command nearest to t_meas − tau, or None if none lies within tolerance."""
        i = self.nearest(t_meas - tau, tolerance)
        return None if i is None else self._command(i)

    def nearest(self, target: float, tolerance: float) -> int | None:
        """Index of the command nearest to ``target``, or None if none lies within tolerance."""
        lo, hi = self._lo, self._hi
        if hi == lo:
            return None
        times = self._times
        if target >= times[hi - 1]:
            best = hi - 1
        elif target <= times[lo]:
            best = lo
        else:
            i = bisect.bisect_left(times, target, lo, hi)
            best = i if abs(times[i] - target) < abs(times[i - 1] - target) else i - 1
        if abs(times[best] - target) > tolerance:
            return None
        return best - lo

    def by_seq(self, seq: int) -> Command | None:
        """The command with this sequence number, if still held (newest first)."""
        i = self.find_seq(seq)
        return None if i is None else self._command(i)

    def find_seq(self, seq: int, depth: int | None = None) -> int | None:
        """Index of the newest command with this seq among the newest ``depth`` (all if None)."""
        seqs, lo, hi = self._seqs, self._lo, self._hi
        stop = lo - 1 if depth is None else max(lo - 1, hi - 1 - depth)
        for i in range(hi - 1, stop, -1):
            if seqs[i] == seq:
                return i - lo
        return None

    def command(self, i: int) -> Command:
        return self._command(i)

    def t_of(self, i: int) -> float:
        return self._times[self._lo + i]

    def is_used(self, i: int) -> bool:
        return self._used[self._lo + i] == 1

    def set_used(self, i: int) -> None:
        self._used[self._lo + i] = 1

    def set_delta_v(self, i: int, delta_v: Any) -> None:
        """Replace the Δv of command i by the one the robot really received (docs/wire.md)."""
        j, m, dv = self._lo + i, self._width, array("d", delta_v)
        if len(dv) != m:
            raise ValueError(f"Δv of {len(dv)} values in a history of {m}")
        self._dvs[j * m:j * m + m] = dv

    @property
    def newest_t(self) -> float | None:
        return self._times[-1] if self._hi > self._lo else None

    @property
    def newest_seq(self) -> int | None:
        return self._seqs[-1] if self._hi > self._lo else None

    def recent(self, since: float, n_axes: int) -> tuple[np.ndarray, np.ndarray]:
        """(stamps, v_cmd = v_des + Δv applied) of the commands stamped >= since, oldest first."""
        hi = self._hi
        start = bisect.bisect_left(self._times, since, self._lo, hi)
        if start >= hi or self._states is None:
            return np.zeros(0), np.zeros((0, n_axes))
        m = self._width
        ts = np.array(self._times[start:hi], dtype=np.float64)
        dvs = np.array(self._dvs[start * m:hi * m], dtype=np.float64).reshape(hi - start, m)
        return ts, self._states[start:hi, :n_axes] + dvs

    def clear(self) -> None:
        self._times = array("d")
        self._seqs = array("q")
        self._used = bytearray()
        self._dvs = array("d")
        self._lo = self._hi = 0

    def summary(self) -> dict[str, Any]:
        return {"held": len(self), "capacity": self.capacity, "out_of_order": self.out_of_order}
