"""The server's background threads can be put at a lower scheduling priority (service/priority.py):
their own nice value rises, the other threads keep theirs."""
from __future__ import annotations

import os
import sys
import threading

import pytest

from ffcomp.service.priority import lower_background_threads

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread nice values are Linux's")


def test_only_the_named_background_threads_are_niced() -> None:
    release = threading.Event()
    threads = [threading.Thread(target=release.wait, args=(30.0,), name=n, daemon=True)
               for n in ("ffcomp-learning", "ffcomp-recorder", "someone-else")]
    for t in threads:
        t.start()
    try:
        before = {t.name: os.getpriority(os.PRIO_PROCESS, t.native_id) for t in threads}
        done = lower_background_threads(5)
        after = {t.name: os.getpriority(os.PRIO_PROCESS, t.native_id) for t in threads}
        assert set(done) == {"ffcomp-learning", "ffcomp-recorder"}
        for name in done:
            assert after[name] == min(19, before[name] + 5) == done[name]
        assert after["someone-else"] == before["someone-else"]
        assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == before["someone-else"]
        assert lower_background_threads(0) == {}
    finally:
        release.set()
        for t in threads:
            t.join(5.0)
