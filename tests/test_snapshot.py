"""Snapshots: exact round trip, stamped position, atomic (never torn), corrupt files reported."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from ffcomp.service.errors import StateError
from ffcomp.service.snapshots import MAGIC, Periodic, SnapshotStore, read_snapshot
from test_recorder_support import LiveSim, state_bytes


class _Null:
    def record(self, *a):
        pass


def _trained(steps=80, learner="rls"):
    sim = LiveSim(_Null(), learner)
    sim.add("r1")
    sim.run(steps, ["r1"])
    return sim.robots["r1"]


@pytest.mark.parametrize("learner", ["rls", "lwpr"])
def test_snapshot_round_trip_is_exact(tmp_path, learner):
    r = _trained(learner=learner)
    store = SnapshotStore(tmp_path)
    p = store.write("r1", r.comp.get_state(), n=r.n, log_position={"file": "a.mcap", "log_time_ns": 123},
                    robot_class="ssl", config={"learner": learner}, taken_ns=77)
    assert p == tmp_path / "r1.snapshot" and p.read_bytes().startswith(MAGIC)
    snap = store.load("r1")
    assert (snap.n, snap.log_file, snap.log_time_ns, snap.taken_ns, snap.robot_class) == (r.n, "a.mcap", 123, 77, "ssl")
    assert state_bytes(snap.compensator()) == state_bytes(r.comp)
    assert [f.name for f in tmp_path.iterdir()] == ["r1.snapshot"]  # no temp file left behind


def test_corrupt_snapshots_are_reported_not_loaded(tmp_path):
    r = _trained(20)
    store = SnapshotStore(tmp_path)
    store.write("r1", r.comp.get_state(), n=r.n)
    store.write("r2", r.comp.get_state(), n=r.n)
    raw = (tmp_path / "r2.snapshot").read_bytes()
    (tmp_path / "r2.snapshot").write_bytes(raw[:-1] + bytes([raw[-1] ^ 1]))  # one flipped bit
    (tmp_path / "r3.snapshot").write_bytes(b"garbage")
    (tmp_path / "r4.snapshot").write_bytes(raw[:20])
    good, bad = store.load_all()
    assert list(good) == ["r1"]
    assert set(bad) == {str(tmp_path / f"r{i}.snapshot") for i in (2, 3, 4)}
    assert "checksum" in bad[str(tmp_path / "r2.snapshot")]
    (tmp_path / "r5.snapshot").write_bytes((tmp_path / "r1.snapshot").read_bytes())
    with pytest.raises(StateError, match="file name"):
        read_snapshot(tmp_path / "r5.snapshot")


def test_snapshot_rejects_bad_robot_id(tmp_path):
    with pytest.raises(ValueError):
        SnapshotStore(tmp_path).write("../evil", {}, n=0)


def test_write_failure_keeps_the_old_snapshot(tmp_path):
    r = _trained(20)
    store = SnapshotStore(tmp_path)
    store.write("r1", r.comp.get_state(), n=r.n)
    before = (tmp_path / "r1.snapshot").read_bytes()
    # a directory where the temporary file must go: open() fails with a real OSError (works as root)
    import threading

    (tmp_path / f".r1.snapshot.tmp-{os.getpid()}-{threading.get_ident()}").mkdir()
    with pytest.raises(OSError):
        store.write("r1", r.comp.get_state(), n=r.n + 1)
    assert (tmp_path / "r1.snapshot").read_bytes() == before and store.last_error


def test_killed_writer_never_leaves_a_torn_snapshot(tmp_path):
    """A child rewrites a snapshot in a loop and is SIGKILLed at a random moment: the file is
    always a complete, valid snapshot (the old or the new one)."""
    code = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(os.path.dirname(__file__))!r})
        from ffcomp.service.snapshots import SnapshotStore
        from test_recorder_support import LiveSim
        class N:
            def record(self, *a): pass
        sim = LiveSim(N()); sim.add("r1"); sim.run(50, ["r1"])
        store = SnapshotStore({str(tmp_path)!r})
        r = sim.robots["r1"]
        i = 0
        while True:
            i += 1
            store.write("r1", r.comp.get_state(), n=i)
            if i == 3:
                print("ready", flush=True)
    """)
    for delay in (0.05, 0.17):
        proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                                cwd=os.path.dirname(os.path.dirname(__file__)))
        try:
            assert proc.stdout.readline().strip() == "ready"
            time.sleep(delay)  # let it be somewhere in a write
        finally:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(10)
        snap = read_snapshot(tmp_path / "r1.snapshot")
        assert snap.n >= 3


def test_periodic_runs_and_survives_errors():
    calls = []

    def fn():
        calls.append(1)
        if len(calls) == 1:
            raise OSError("disk full")

    p = Periodic(0.01, fn)
    deadline = time.monotonic() + 5
    while len(calls) < 3 and time.monotonic() < deadline:
        time.sleep(0.01)
    p.stop()
    assert len(calls) >= 3 and p.errors == 1 and "disk full" in p.last_error


def test_snapshot_larger_than_a_wire_payload(tmp_path):
    """A big model (e.g. LWPR with many receptive fields) exceeds the codec's 64 KiB wire limit."""
    state = {"format_version": 1, "blob": bytes(range(256)) * 1024}  # 256 KiB
    SnapshotStore(tmp_path).write("big", state, n=3)
    snap = read_snapshot(tmp_path / "big.snapshot")
    assert snap.compensator_state == state and snap.n == 3
