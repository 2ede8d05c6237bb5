"""`ffcomp bench soak --quick` runs its three cases against real servers and reports every target
(the figures themselves belong to the long run, not to a test)."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

from conftest import REPO


def test_quick_soak_reports_every_case(tmp_path: Path) -> None:
    out = tmp_path / "soak.json"
    proc = subprocess.run([sys.executable, "-m", "ffcomp", "bench", "soak", "--quick", "--json", str(out)],
                          capture_output=True, text=True, cwd=str(REPO), timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(out.read_text())
    soak = res["soak"]
    assert len(soak["windows"]) >= 2 and all(w["n"] > 0 and w["rss_mb"] > 0 for w in soak["windows"])
    assert soak["model_size_first_last"][1] > 0  # the robots learned
    assert set(soak["targets"]) == {"no_timeouts", "p99_stable", "rss_growth_20mb", "model_sizes_bounded"}
    fleet = res["fleet"]
    assert fleet["robots"] == 100 and fleet["predicts"] > 100 and math.isfinite(fleet["rtt_us_p99"])
    over = res["overload"]
    assert over["overload_robots"] == 4 * max(over["held_robots"], 11) and over["server_alive"]
    assert over["queue_bound"] > 0 and over["queue_max_seen"] <= over["queue_bound"]
    for case in ("soak", "fleet", "overload"):
        assert all(isinstance(v, bool) for v in res[case]["targets"].values())
        assert f"{case}" in proc.stdout


def test_late_replies_are_split_into_the_way_to_the_server_and_back(monkeypatch) -> None:
    """bench/late_replies.explain on made-up times: where each late batch lost its time, and which
    coincided with a long GC pause or a snapshot pass of the server."""
    from ffcomp.bench import late_replies as lr

    ms = 1_000_000
    sent = [lr.Sent(0.00, 0 * ms, 0.001, 0),      # on time: the server answered after 0.4 ms
            lr.Sent(0.01, 100 * ms, 0.008, 11),   # late, the server's reply went out at 7 ms
            lr.Sent(0.02, 200 * ms, 0.009, 11),   # late, the reply went out at 1 ms: lost on the way back
            lr.Sent(0.03, 30_000 * ms, 0.007, 2)]  # late, not in the log
    done = {0.00: int(0.4 * ms), 0.01: 107 * ms, 0.02: 201 * ms}
    events = [(199 * ms, "snapshot"), (200 * ms, "snapshot")]
    monkeypatch.setattr(lr, "server_times", lambda dirs: (done, events))
    gc_long = [{"time_ns": 101 * ms, "generation": 2, "us": 3000}]
    out = lr.explain(sent, 0.005, [], gc_long)
    assert (out["batches"], out["late_batches"], out["late_robot_replies"], out["late_matched_in_log"]) == (4, 3, 24, 2)
    assert (out["late_mostly_to_server"], out["late_mostly_back"], out["late_to_server_over_deadline"]) == (1, 1, 1)
    assert out["late_with_gc_pause"] == 1 and out["late_near_snapshot"] == 1 and out["snapshot_bursts"] == 1
    assert out["to_server_us_median_on_time"] == 400.0 and out["late_per_10s"][0] == 2 and out["late_per_10s"][-1] == 1


def test_long_gc_pauses_are_kept_with_their_wall_clock_start() -> None:
    import time

    from ffcomp.service.timing import GcPauses

    g = GcPauses()
    g._callback("start", {"generation": 0})
    g._callback("stop", {"generation": 0})  # short: counted, not kept
    before = time.time_ns()
    g._callback("start", {"generation": 2})
    time.sleep(0.003)
    g._callback("stop", {"generation": 2})
    long = g.long_pauses()
    assert len(long) == 1 and long[0]["generation"] == 2 and long[0]["us"] >= 3000
    assert before - 1_000_000 <= long[0]["time_ns"] <= time.time_ns()
    assert g.summary_us()["gen0"]["count"] == 1
