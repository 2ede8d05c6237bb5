"""Cheap latency tallies: handler times (count, mean, max, percentiles of the last N) and GC pauses."""
from __future__ import annotations

import gc
import time
from collections import deque
from typing import Any


class Tally:
    def __init__(self, keep: int = 8192) -> None:
        self.count = 0
        self.total_ns = 0
        self.max_ns = 0
        self._recent: deque[int] = deque(maxlen=keep)

    def add(self, ns: int) -> None:
        self.count += 1
        self.total_ns += ns
        if ns > self.max_ns:
            self.max_ns = ns
        self._recent.append(ns)

    def summary_us(self) -> dict[str, Any]:
        recent = sorted(self._recent)
        def pct(q: float) -> float:
            return round(recent[min(len(recent) - 1, int(q * len(recent)))] / 1000, 1) if recent else 0.0
        return {
            "count": self.count,
            "mean": round(self.total_ns / self.count / 1000, 1) if self.count else 0.0,
            "p50": pct(0.50), "p90": pct(0.90), "p99": pct(0.99),
            "max": round(self.max_ns / 1000, 1),
        }


LONG_PAUSE_NS = 1_000_000  # a collection at least this long is kept with its wall-clock time


class GcPauses:
    """Pauses of Python's cyclic garbage collector, per generation (a predict that arrives during a
    collection waits for it: this is where to look when rare stalls show up), and the last long
    ones with their wall-clock start (:meth:`long_pauses`), to be matched with late replies.
    ``install()`` adds a gc callback; ``uninstall()`` removes it."""

    def __init__(self, keep_long: int = 256) -> None:
        self.pauses = [Tally(keep=1024) for _ in range(3)]
        self._start_ns = 0
        self._long: deque[tuple[int, int, int]] = deque(maxlen=keep_long)  # (start time_ns, generation, ns)

    def _callback(self, phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            self._start_ns = time.perf_counter_ns()
        else:
            ns = time.perf_counter_ns() - self._start_ns
            self.pauses[info["generation"]].add(ns)
            if ns >= LONG_PAUSE_NS:
                self._long.append((time.time_ns() - ns, info["generation"], ns))

    def install(self) -> "GcPauses":
        if self._callback not in gc.callbacks:
            gc.callbacks.append(self._callback)
        return self

    def uninstall(self) -> None:
        if self._callback in gc.callbacks:
            gc.callbacks.remove(self._callback)

    def summary_us(self) -> dict[str, Any]:
        return {f"gen{g}": t.summary_us() for g, t in enumerate(self.pauses)}

    def long_pauses(self) -> list[dict[str, int]]:
        """The last long collections, oldest first: wall-clock start (ns), generation, length (µs)."""
        return [{"time_ns": t, "generation": g, "us": ns // 1000} for t, g, ns in list(self._long)]
