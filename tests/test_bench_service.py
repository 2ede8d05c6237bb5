"""`ffcomp bench service --quick`: runs end to end and writes a well-formed JSON report.

Structure and sanity only (counts, finite numbers, learning happened); never timings: the
machine is shared and speed targets belong to the benchmark's own report.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

from conftest import REPO

FLEET_KEYS = {"robots", "hz", "achieved_hz", "timeouts", "rtt_us_p50", "rtt_us_p99", "server_cpu_us_per_msg"}


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def test_quick_bench_writes_a_sane_report(tmp_path: Path) -> None:
    out_file = tmp_path / "service.json"
    proc = subprocess.run([sys.executable, "-m", "ffcomp", "bench", "service", "--quick", "--json", str(out_file)],
                          capture_output=True, text=True, cwd=str(REPO), timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "single robot" in proc.stdout and "highest load held" in proc.stdout
    res = json.loads(out_file.read_text())

    for side in ("echo", "server"):
        r = res[side]
        assert all(_finite(r[k]) and r[k] > 0 for k in ("rtt_us_p50", "rtt_us_p90", "rtt_us_p99"))
        assert r["rtt_us_p50"] <= r["rtt_us_p90"] <= r["rtt_us_p99"]
        assert r["n"] == 300 and 0 <= r["timeouts"] <= r["n"] and r["errors"] == 0
    assert res["server"]["compensating_fraction"] > 0  # the single-robot run reached the learned model
    assert _finite(res["ratio_server_to_echo_p50"]) and res["ratio_server_to_echo_p50"] > 0
    vr = res["via_router"]  # the same server direct and through one router hop, same run
    for side in ("direct", "via_router"):
        assert vr[side]["n"] == 300 and vr[side]["rtt_us_p50"] > 0
    assert vr["ratio_p50"] > 0 and vr["via_router"]["timeouts"] <= vr["via_router"]["n"]
    assert "one router hop" in proc.stdout and isinstance(res["targets"]["via_router_p50_2x"], bool)
    for mode in ("batch", "per_robot"):  # the server against the echo under the same load
        cmp = res["ssl_vs_echo"][mode]
        assert _finite(cmp["p99_ratio"]) and _finite(cmp["cpu_ratio"]) and cmp["cpu_ratio"] > 0
    assert res["settings"]["contended"] is None

    fleet = res["fleet"]
    assert fleet[0]["case"] == "ssl" and (fleet[0]["robots"], fleet[0]["hz"]) == (11, 100)
    assert res["ssl"] == fleet[0] and fleet[0]["mode"] == "batch"
    assert res["ssl_per_robot"] == fleet[1] and fleet[1]["mode"] == "per_robot"
    assert len(fleet) >= 4 and {e["case"] for e in fleet[2:]} == {"search"}
    assert {e["mode"] for e in fleet[2:]} == {"batch", "per_robot"}
    for e in fleet:
        assert FLEET_KEYS <= set(e)
        assert all(_finite(e[k]) for k in FLEET_KEYS), e
        assert e["achieved_hz"] > 0 and e["server_cpu_us_per_msg"] > 0
        assert isinstance(e["timeouts"], int) and 0 <= e["lost"] <= e["timeouts"] <= e["predicts"]
        assert e["predicts"] > 0 and 0 < e["observes"] <= e["predicts"]
        assert e["errors"] == 0
        assert e["learned"] > 0 and e["dropped"] >= 0  # learning was on
    for key, mode in (("max_fleet_at_p99_5ms", "batch"), ("max_fleet_at_p99_5ms_per_robot", "per_robot")):
        best = res[key]
        if best is not None:
            held = [e for e in fleet[2:] if e["held_p99_5ms"] and e["mode"] == mode]
            assert best["mode"] == mode
            assert (best["robots"], best["hz"]) in {(e["robots"], e["hz"]) for e in held}
            assert best["predicts_per_s"] == best["robots"] * best["hz"]
    assert set(res["targets"]) == {"single_p50_ratio", "single_p99_1ms", "ssl_no_timeouts_p99_2ms",
                                   "ssl_per_robot_no_timeouts_p99_2ms", "goal_16x500", "via_router_p50_2x"}

    qos = res["qos"]
    for name in ("express", "no_express"):
        assert all(_finite(v) and v > 0 for v in qos[name].values())
    for key, mode in (("echo_ssl", "per_robot"), ("echo_ssl_batch", "batch")):
        assert res[key]["robots"] == 11 and res[key]["errors"] == 0 and res[key]["mode"] == mode
    ro = res["recording_overhead"]
    for name in ("record", "no_record", "record_batch", "no_record_batch"):
        v = ro[name]
        assert _finite(v["server_cpu_us_per_msg"]) and v["server_cpu_us_per_msg"] > 0 and v["learned"] > 0
    assert ro["variants"] == {"no_record": ["--no-record"], "record": []}
    for suffix in ("", "_batch"):
        assert _finite(ro["overhead_fraction" + suffix]) and isinstance(ro["met" + suffix], bool)
        assert _finite(ro["overhead_fraction_pooled" + suffix]) and len(ro["overhead_fraction_quartiles" + suffix]) == 2
        # the writer thread's own CPU comes from the recording server's stats; --no-record has none
        assert ro["record" + suffix]["writer_cpu_us_per_msg"] > 0 and ro["no_record" + suffix]["writer_cpu_us_per_msg"] is None
        assert 0 < ro["writer_fraction" + suffix] < 1
    lv = res["liveview_overhead"]  # the same server with and without --foxglove, a Foxglove client connected
    assert lv["variants"]["no_view"] == [] and lv["variants"]["view"][0] == "--foxglove"
    for name in ("view", "no_view", "view_batch", "no_view_batch"):
        assert _finite(lv[name]["server_cpu_us_per_msg"]) and lv[name]["server_cpu_us_per_msg"] > 0
    for suffix in ("", "_batch"):
        assert _finite(lv["overhead_fraction" + suffix]) and isinstance(lv["met" + suffix], bool)
        assert _finite(lv["rtt_us_p99_ratio" + suffix]) and lv["rtt_us_p99_ratio" + suffix] > 0
    assert lv["viewer"]["messages"] > 0 and lv["viewer"]["channels"] >= 2  # /server/events and /live/<robot>
    assert "live view overhead" in proc.stdout
    m = res["machine"]
    assert m["cpus"] >= 1 and len(m["loadavg"]) == 3
