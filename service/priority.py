"""The server's background threads at a lower scheduling priority than the threads that answer.

Learning, recording, snapshots and the look for other servers can wait; predict cannot. On Linux a
thread's nice value is its own (``setpriority`` on its thread id), so raising it for the
background threads tells the kernel, when the machine's CPUs are all busy, to run the threads
that answer queries (Zenoh's) first. It needs no privilege (a higher nice value only lowers
priority). Elsewhere it does nothing.
"""
from __future__ import annotations

import logging
import os
import sys
import threading

log = logging.getLogger("ffcomp.priority")

BACKGROUND_THREADS = frozenset(("ffcomp-learning", "ffcomp-recorder", "ffcomp-snapshots", "ffcomp-servers"))


def lower_background_threads(niceness: int, names: frozenset[str] = BACKGROUND_THREADS) -> dict[str, int]:
    """Add ``niceness`` to the nice value of every running thread named in ``names``; the threads
    changed -> their new nice value. 0 (or not Linux) changes nothing."""
    if niceness <= 0 or not sys.platform.startswith("linux"):
        return {}
    done: dict[str, int] = {}
    for t in threading.enumerate():
        if t.name in names and t.native_id is not None:
            try:
                nice = min(19, os.getpriority(os.PRIO_PROCESS, t.native_id) + niceness)
                os.setpriority(os.PRIO_PROCESS, t.native_id, nice)
                done[t.name] = nice
            except OSError as exc:  # e.g. a seccomp profile that forbids it: serve anyway
                log.warning("cannot lower the priority of thread %s: %s", t.name, exc)
    return done
