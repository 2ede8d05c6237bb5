"""`ffcomp demo --quick`: server + simulated SSL fleet end to end, through the real client."""
from __future__ import annotations

import json

from ffcomp.cli import main as ffcomp


def test_demo_quick_end_to_end(tmp_path, capsys):
    out = tmp_path / "demo"
    assert ffcomp(["demo", "--quick", "--port", "0", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "ssl-1" in text and "ssl-2" in text and "server exit code 0" in text
    data = json.loads((out / "demo.json").read_text())
    assert sorted(data["robots"]) == ["ssl-1", "ssl-2"]
    for rid, r in data["robots"].items():
        first, last = r["rows"][0], r["rows"][-1]
        assert not last["learning"]  # the last iteration shows the frozen model
        assert all(x["stats"]["fallbacks"] == 0 for x in r["rows"])
        assert last["vel_rmse_xy"] < 0.6 * first["vel_rmse_xy"], rid  # learning through the server helps
    # the server's own fleet listing (one per server) knows both robots and their learner
    robots = {r["robot"]: r for listing in data["fleet_listing"] for r in listing["robots"]}
    assert set(robots) == {"ssl-1", "ssl-2"} and all(r["learner"] == "lwpr" and r["frozen"] for r in robots.values())
    for png in ("demo_rmse.png", "demo_paths.png"):
        assert (out / png).read_bytes()[:4] == b"\x89PNG"
    # the recorder is part of the server: its log is left behind, named, and holds the run
    logs = list((out / "server").rglob("*.mcap"))
    assert len(logs) >= 1 and str(logs[0]) in text
    from mcap.reader import make_reader

    with open(logs[0], "rb") as f:
        topics = {ch.topic for ch in make_reader(f).get_summary().channels.values()}
    assert {"/robot/ssl-1/sample", "/robot/ssl-2/sample"} <= topics, topics
