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


class GcPauses:
    """Pauses of Python's cyclic garbage collector, per generation (a predict that arrives during a
    collection waits for it: this is where to look when rare stalls show up). ``install()`` adds
    a gc callback; ``uninstall()`` removes it."""

    def __init__(self) -> None:
        self.pauses = [Tally(keep=1024) for _ in range(3)]
        self._start_ns = 0

    def _callback(self, phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            self._start_ns = time.perf_counter_ns()
        else:
            self.pauses[info["generation"]].add(time.perf_counter_ns() - self._start_ns)

    def install(self) -> "GcPauses":
        if self._callback not in gc.callbacks:
            gc.callbacks.append(self._callback)
        return self

    def uninstall(self) -> None:
        if self._callback in gc.callbacks:
            gc.callbacks.remove(self._callback)

    def summary_us(self) -> dict[str, Any]:
        return {f"gen{g}": t.summary_us() for g, t in enumerate(self.pauses)}
