"""Recovery logic (no server): snapshot + the log after it == the model trained on all of it."""
from __future__ import annotations

import time

from ffcomp.service.recovery import recover
from ffcomp.service.recording import McapRecorder
from ffcomp.service.snapshots import SnapshotStore
from test_recorder_support import LiveSim, state_bytes


def _snapshot(store, sim, rid, rec):
    r = sim.robots[rid]
    taken = time.time_ns()
    store.write(rid, r.comp.get_state(), n=r.n, log_position=rec.position(), taken_ns=taken)


def test_recover_from_snapshot_plus_log(tmp_path):
    logs, snaps = tmp_path / "log", tmp_path / "snap"
    rec = McapRecorder(logs, flush_interval=0.02)
    store = SnapshotStore(snaps)
    sim = LiveSim(rec)
    for rid in ("a", "b", "c"):
        sim.add(rid)
    sim.run(60, ["a", "b", "c"])
    sim.event("a", "reset")  # before a's snapshot: must not be applied again
    sim.run(10, ["a", "b", "c"])
    _snapshot(store, sim, "a", rec)
    _snapshot(store, sim, "b", rec)
    sim.run(40, ["a", "b", "c"])
    sim.event("b", "freeze")  # after b's snapshot: must be applied
    sim.run(15, ["a", "b", "c"])
    sim.event("c", "reset")  # c has no snapshot: rebuilt from its config event and every sample
    sim.run(15, ["a", "b", "c"])
    rec.close()
    res = recover(snaps, logs)
    assert set(res.robots) == {"a", "b", "c"}
    for rid, live in sim.robots.items():
        got = res.robots[rid]
        assert got.exact, got.notes
        assert got.n == live.n
        assert state_bytes(got.comp) == state_bytes(live.comp), rid
    assert res.robots["a"].snapshot_n == 70 and res.robots["a"].replayed == 70
    assert res.robots["c"].snapshot_n is None and res.robots["c"].replayed == 140
    assert res.robots["b"].comp.frozen


def test_recover_across_restarts(tmp_path):
    """Run 1 learns and stops with a snapshot; run 2 restores it, learns more, and crashes without
    a new snapshot; recovery links run 2's log to run 1's snapshot."""
    logs, snaps = tmp_path / "log", tmp_path / "snap"
    store = SnapshotStore(snaps)
    rec1 = McapRecorder(logs, flush_interval=0.02)
    sim1 = LiveSim(rec1)
    sim1.add("r1")
    sim1.run(80, ["r1"])
    _snapshot(store, sim1, "r1", rec1)
    rec1.close()
    first = recover(snaps, logs)
    assert first.robots["r1"].replayed == 0 and first.robots["r1"].n == 80
    rec2 = McapRecorder(logs, flush_interval=0.02)
    sim2 = LiveSim(rec2)
    got = first.robots["r1"]
    sim2.add("r1", comp=got.comp, n=got.n)
    sim2.robots["r1"].t = sim1.robots["r1"].t
    sim2.run(50, ["r1"])
    assert rec2.drain()  # then "crash": the file is left without a footer
    second = recover(snaps, logs)
    r = second.robots["r1"]
    assert r.exact and r.n == 130 and r.replayed == 50 and r.snapshot_n == 80
    assert state_bytes(r.comp) == state_bytes(sim2.robots["r1"].comp)
    assert second.skipped_files == 1  # run 1 file: closed, older than the snapshot
    assert len(second.files) == 1 and not second.files[0].clean
    rec2.close()


def test_recover_with_nothing_on_disk(tmp_path):
    res = recover(tmp_path / "no-snapshots", tmp_path / "no-logs")
    assert res.robots == {} and res.summary()["robots"] == 0


def test_bad_snapshot_falls_back_to_the_log(tmp_path):
    logs, snaps = tmp_path / "log", tmp_path / "snap"
    rec = McapRecorder(logs, flush_interval=0.02)
    sim = LiveSim(rec)
    sim.add("r1")
    sim.run(40, ["r1"])
    snaps.mkdir()
    (snaps / "r1.snapshot").write_bytes(b"FFCSNAP1\x00\x00\x00\x00truncated")
    rec.close()
    res = recover(snaps, logs)
    assert str(snaps / "r1.snapshot") in res.bad_snapshots
    assert state_bytes(res.robots["r1"].comp) == state_bytes(sim.robots["r1"].comp)


def test_files_covered_by_snapshots_are_not_read(tmp_path):
    """Rotated, cleanly closed files older than every robot's snapshot are skipped; the result is
    the same model."""
    logs, snaps = tmp_path / "log", tmp_path / "snap"
    store = SnapshotStore(snaps)
    rec = McapRecorder(logs, flush_interval=0.01, rotate_bytes=3000)
    sim = LiveSim(rec)
    sim.add("a")
    sim.run(200, ["a"])
    assert rec.drain()
    _snapshot(store, sim, "a", rec)
    sim.run(30, ["a"])
    rec.close()
    res = recover(snaps, logs)
    assert res.skipped_files >= 1 and res.summary()["log_files_skipped"] == res.skipped_files
    assert state_bytes(res.robots["a"].comp) == state_bytes(sim.robots["a"].comp)
    assert res.robots["a"].replayed == 30


def test_a_cleanly_closed_file_after_shutdown_snapshots_is_skipped(tmp_path):
    """The usual restart: the server stopped, snapshotted every robot, then recorded a snapshot
    event and closed the file. Restarting must not re-read that whole file; a reset after a
    snapshot, though, forces it to be read."""
    logs, snaps = tmp_path / "log", tmp_path / "snap"
    store = SnapshotStore(snaps)
    rec = McapRecorder(logs, flush_interval=0.01)
    sim = LiveSim(rec)
    sim.add("a")
    sim.add("b")
    sim.run(50, ["a", "b"])
    for rid in ("a", "b"):
        _snapshot(store, sim, rid, rec)
        rec.record("event", rid, {"v": 1, "event": "snapshot", "detail": {"n": sim.robots[rid].n}}, time.time_ns())
    rec.record("event", None, {"v": 1, "event": "stop"}, time.time_ns())
    # a summary record after the snapshots (the worker writes them every summary interval, from
    # the published model) reports; it needs no rebuild
    rec.record("summary", "a", {"v": 1, "robot": "a", "samples": sim.robots["a"].n}, time.time_ns())
    rec.close()
    res = recover(snaps, logs)
    assert res.skipped_files == 1 and res.files == []
    assert state_bytes(res.robots["a"].comp) == state_bytes(sim.robots["a"].comp)
    # a state-changing event after b's snapshot: the file must be read
    rec2 = McapRecorder(tmp_path / "log2", flush_interval=0.01)
    sim2 = LiveSim(rec2)
    sim2.add("b")
    sim2.run(40, ["b"])
    _snapshot(store, sim2, "b", rec2)
    sim2.event("b", "reset")
    rec2.close()
    res2 = recover(snaps, tmp_path / "log2")
    assert res2.skipped_files == 0
    assert state_bytes(res2.robots["b"].comp) == state_bytes(sim2.robots["b"].comp)
