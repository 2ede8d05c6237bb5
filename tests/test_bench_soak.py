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
