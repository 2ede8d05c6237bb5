"""End to end with a real `ffcomp serve` process: SIGKILL mid-run and recover; replay a live log
bit for bit; a failing disk does not block predict.

Hermetic: data in tmp_path, Zenoh on tcp/127.0.0.1:<free port> with scouting off, servers ended
by PID (conftest's ServerProcess)."""
from __future__ import annotations

import json
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np

from conftest import REPO, ServerProcess, open_client, start_server
from ffcomp.schemas import codec, keys
from ffcomp.service import replay as replay_mod
from ffcomp.service.recording.reader import LogSet
from ffcomp.service.snapshots import SnapshotStore

FLEET = """
[server]
publish_interval = 0.02
summary_interval = 0.5

[classes.t]
learner = "rls"
tau = 0.1
tolerance = 0.004
[classes.t.params]
lam = 0.995
[classes.t.settings]
n_axes = 3
use_acc = true
input_bounds = 2.0
output_bounds = 1.0
min_samples = 30

[robots]
default = "t"
"""

ROBOTS = ("r1", "r2")
RATE = 100.0  # Hz per robot: the SSL rate


def _fleet(tmp_path: Path) -> Path:
    p = tmp_path / "fleet.toml"
    p.write_text(FLEET)
    return p


def _v_des(k: int, phase: float) -> list[float]:
    t = k / RATE
    return [float(np.sin(t + phase)), 0.5 * float(np.cos(0.7 * t + phase)), 0.3 * float(np.sin(1.3 * t))]


class Loop:
    """A closed loop per robot over raw Zenoh: predict (seq k, sender time k/RATE), then observe
    the simulated robot's velocity answering seq k (v_meas = 0.8·v_cmd − 0.05)."""

    def __init__(self, session, prefix: str = keys.DEFAULT_PREFIX) -> None:
        self.s = session
        self.prefix = prefix
        self.k = 0
        self.sent_observes = {r: 0 for r in ROBOTS}
        self.replies = 0
        self.failures = 0
        self.rtts: list[float] = []

    def predict(self, robot: str, k: int, v_des: list[float], timeout: float = 2.0):
        t0 = time.perf_counter()
        payload = codec.encode_predict_request(k / RATE, k, v_des, [0.0, 0.0, 0.0])
        for reply in self.s.get(keys.predict_key(robot, self.prefix), payload=payload, timeout=timeout):
            if reply.ok is not None:
                self.rtts.append(time.perf_counter() - t0)
                return codec.decode_predict_reply(reply.ok.payload.to_bytes())
        self.failures += 1
        return None

    def tick(self) -> None:
        k = self.k = self.k + 1
        for i, robot in enumerate(ROBOTS):
            rep = self.predict(robot, k, _v_des(k, i))
            if rep is None:
                continue
            self.replies += 1
            v_meas = [0.8 * c - 0.05 for c in rep["v_cmd"]]
            self.s.put(keys.observe_key(robot, self.prefix), codec.encode_observe(k / RATE + 0.1, v_meas, seq=k))
            self.sent_observes[robot] += 1

    def run(self, ticks: int, deadline_s: float = 60.0) -> None:
        t0 = time.perf_counter()
        for i in range(ticks):
            self.tick()
            wait = t0 + (i + 1) / RATE - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            if time.perf_counter() - t0 > deadline_s:
                raise AssertionError(f"loop too slow: {i} ticks in {deadline_s} s")


def _admin(session, robot: str, op: str) -> dict:
    for reply in session.get(keys.admin_key(robot, op), timeout=5.0):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
        raise AssertionError(f"admin {op} {robot}: {reply.err.payload.to_bytes()!r}")
    raise AssertionError(f"admin {op} {robot}: no reply")


PROBES = [[0.4, -0.2, 0.1], [1.0, 0.3, -0.2], [-0.6, 0.45, 0.25]]


def _server_predictions(session, robot: str) -> list[list[float]]:
    loop = Loop(session)
    out = []
    for j, v in enumerate(PROBES):
        rep = loop.predict(robot, 10_000_000 + j, v)
        assert rep is not None and rep["compensating"]
        out.append(rep["delta_v"])
    return out


def _offline_predictions(comp) -> list[list[float]]:
    return [comp.predict_state(np.array(v + [0.0, 0.0, 0.0])).delta_v.tolist() for v in PROBES]


def test_sigkill_then_restart_recovers_the_recorded_model(tmp_path):
    data = tmp_path / "data"
    fleet = _fleet(tmp_path)
    args = ("--fleet", str(fleet), "--data", str(data), "--snapshot-interval", "1.0", "--flush-interval", "0.1")
    srv = start_server(None, *args)
    try:
        s = open_client(srv.port)
        loop = Loop(s)
        loop.run(350)  # 3.5 s at 100 Hz: periodic snapshots at ~1, 2, 3 s, then the log tail
        # When the server's start shifts its snapshot clock, the last snapshot can come just before
        # the kill, and the crash then loses the whole tail after it: give it 0.3 s more tail first.
        newest = max((f.stat().st_mtime for f in (data / "snapshots").glob("*.snapshot")), default=0.0)
        if time.time() - newest < 0.3:
            loop.run(30)
        srv.kill()
        s.close()
    finally:
        srv.stop()
    assert loop.failures == 0
    logs = LogSet.of([data / "logs"])
    recovered = {r: 0 for r in ROBOTS}
    last_t = {r: 0.0 for r in ROBOTS}
    for rec in logs.records(kinds={"observe"}):
        recovered[rec.robot] += 1
        last_t[rec.robot] = max(last_t[rec.robot], rec.message["t"])
    assert not logs.reports[-1].clean
    sent = sum(loop.sent_observes.values())
    lost = sent - sum(recovered.values())
    lost_ms = max((loop.k / RATE + 0.1 - last_t[r]) * 1000 for r in ROBOTS)
    print(f"\nSIGKILL e2e: observes sent {sent}, recorded and recovered {sum(recovered.values())}, lost {lost} "
          f"({lost_ms:.0f} ms of traffic; flush interval 100 ms = {int(0.1 * RATE * len(ROBOTS))} observes)")
    assert 0 <= lost <= 3 * 0.1 * RATE * len(ROBOTS), "lost far more than one flush interval"
    snaps, bad = SnapshotStore(data / "snapshots").load_all()
    assert set(snaps) == set(ROBOTS) and not bad and all(sn.n > 0 for sn in snaps.values())

    # restart on the same data: snapshots + log tail
    srv2 = start_server(None, *args)
    try:
        s2 = open_client(srv2.port)
        info = {r: _admin(s2, r, "info") for r in ROBOTS}
        live_pred = {r: _server_predictions(s2, r) for r in ROBOTS}
        s2.close()
    finally:
        assert srv2.stop() == 0
    # offline: rebuild from the logs alone (no snapshot), as `ffcomp replay` does
    off = replay_mod.replay([data / "logs"])
    for r in ROBOTS:
        rb = off.robots[r]
        assert rb.exact, rb.notes
        assert info[r]["samples"] == rb.n > snaps[r].n, "recovery did not replay the log after the snapshot"
        assert np.array_equal(np.array(live_pred[r]), np.array(_offline_predictions(rb.comp))), r
    restore = [m.message for m in LogSet.of([data / "logs"]).records(kinds={"event"})
               if m.robot is None and m.message["event"] == "restore"]
    assert restore and restore[-1]["detail"]["from_snapshot"] == 2 and restore[-1]["detail"]["inexact"] == []
    print(f"recovery: {restore[-1]['detail']}; samples per robot {[info[r]['samples'] for r in ROBOTS]}")


def test_replay_of_a_live_log_matches_the_shutdown_snapshot_bit_for_bit(tmp_path):
    data = tmp_path / "data"
    srv = start_server(None, "--fleet", str(_fleet(tmp_path)), "--data", str(data), "--snapshot-interval", "0")
    try:
        s = open_client(srv.port)
        loop = Loop(s)
        loop.run(120)
        _admin(s, "r1", "freeze")
        loop.run(30)
        _admin(s, "r1", "unfreeze")
        _admin(s, "r2", "reset")
        loop.run(60)
        s.close()
    finally:
        assert srv.stop() == 0
    snaps, bad = SnapshotStore(data / "snapshots").load_all()
    assert set(snaps) == set(ROBOTS) and not bad
    out = tmp_path / "replay.json"
    assert replay_mod.main([str(data / "logs"), "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    res = replay_mod.replay([data / "logs"])
    for r in ROBOTS:
        assert rep["robots"][r]["exact"]
        assert res.robots[r].n == snaps[r].n
        assert codec.encode(res.robots[r].comp.get_state()) == codec.encode(snaps[r].compensator_state), r
    assert snaps["r1"].compensator()._stats.n_frozen_skipped > 0  # the freeze was live and replayed
    # a restart after a clean stop restores the snapshots without reading the closed log again
    srv2 = start_server(None, "--fleet", str(_fleet(tmp_path)), "--data", str(data), "--snapshot-interval", "0")
    try:
        s2 = open_client(srv2.port)
        assert [_admin(s2, r, "info")["samples"] for r in ROBOTS] == [snaps[r].n for r in ROBOTS]
        s2.close()
    finally:
        assert srv2.stop() == 0
    restore = [m.message["detail"] for m in LogSet.of([data / "logs"]).records(kinds={"event"})
               if m.robot is None and m.message["event"] == "restore"]
    assert restore[-1]["log_files_skipped"] == 1 and restore[-1]["samples_replayed"] == 0, restore


_LIMITED = (
    "import resource, signal, sys\n"
    "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG\n"
    "resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, {limit}))\n"
    "from ffcomp.cli import main\n"
    "sys.exit(main(['serve'] + sys.argv[1:]))\n"
)


def test_failing_disk_does_not_block_predict(tmp_path):
    """The server runs with a file-size limit (RLIMIT_FSIZE), so every log file fails to grow past
    30 kB with EFBIG, as a full disk fails with ENOSPC: predict keeps answering, and the server's
    stats count the write errors and the dropped records."""
    srv = ServerProcess(["--fleet", str(_fleet(tmp_path)), "--data", str(tmp_path / "data"), "--no-snapshots",
                         "--server-id", "fulldisk", "--log-level", "ERROR"],
                        command=[sys.executable, "-c", _LIMITED.format(limit=30_000)], cwd=tmp_path,
                        log_path=tmp_path / "server.log").start()
    try:
        srv.wait_ready(60.0)
        s = open_client(srv.port)
        loop = Loop(s)
        loop.run(300)
        stats = None
        for reply in s.get(f"{keys.server_token_key('fulldisk')}/stats", timeout=5.0):
            stats = json.loads(reply.ok.payload.to_bytes())
        s.close()
    finally:
        assert srv.stop() == 0
    assert loop.failures == 0 and loop.replies == 300 * len(ROBOTS)
    rec = stats["recorder"]
    assert rec["write_errors"] > 0 and rec["dropped"] > 0 and rec["files"] > 1
    rtt = np.array(loop.rtts) * 1e6
    print(f"\nfull disk: {loop.replies} predicts answered, p50 {np.percentile(rtt, 50):.0f} us, "
          f"p99 {np.percentile(rtt, 99):.0f} us; recorder written {rec['written']}, dropped {rec['dropped']}, "
          f"write errors {rec['write_errors']}, files {rec['files']}")
