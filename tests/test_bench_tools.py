"""bench/gil_wait.py, bench/gc_history.py, bench/fleet_memory.py, bench/learning_path.py and
bench/profile_service.py: their outputs' layout (no timings asserted)."""
from __future__ import annotations

import json
from pathlib import Path

from ffcomp.bench import gc_history, gil_wait, learning_path
from ffcomp.bench.profile_service import summarise

RAW = """\
thread (0x1): ffcomp-learning;_run (service/worker.py:160);_batch (service/worker.py:212) 30
thread (0x1): ffcomp-learning;_run (service/worker.py:160);_learn (service/worker.py:225) 10
thread (0x2);_on_predict (service/server.py:320);_predict (service/server.py:292) 60
not a stack line
"""


def test_profile_summary_counts_threads_self_and_inclusive_frames() -> None:
    res = summarise(RAW)
    assert res["samples"] == 100
    assert dict(res["threads_pct"]) == {"thread": 60.0, "ffcomp-learning": 40.0}
    assert dict(res["self_pct"]) == {"server.py:_predict": 60.0, "worker.py:_batch": 30.0, "worker.py:_learn": 10.0}
    inclusive = dict(res["inclusive_pct"])
    assert inclusive["worker.py:_run"] == 40.0 and inclusive["server.py:_on_predict"] == 60.0


def test_gil_wait_runs_every_variant_and_the_learning_ones_learn() -> None:
    res = gil_wait.run(0.4, 1)
    assert set(res["variants"]) == set(gil_wait.VARIANTS)
    for name, r in res["variants"].items():
        assert r["predicts"] == int(0.4 * gil_wait.HZ * gil_wait.ROBOTS)
        assert r["late_us_p50"] >= 0 and r["predict_us_p99"] > 0
        assert (r["learned"] > 0) == (name != "idle"), name
        assert (r["writer_cpu_us_per_predict"] is not None) == name.endswith("+rec"), name


def test_gc_history_times_both_layouts_and_every_call(tmp_path: Path, capsys) -> None:
    out = tmp_path / "gc.json"
    assert gc_history.main(["--robots", "20", "--capacity", "64", "--repeats", "1", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["robots"] == 20 and res["capacity"] == 64
    assert set(res["full_collection"]) == {"nothing_held_ms", "command_history_ms", "deque_columns_ms"}
    assert set(res["calls"]) == {"add_us", "match_us", "find_seq_and_command_us", "recent_8s_us"}
    assert all(v > 0 for v in (*res["full_collection"].values(), *res["calls"].values()))
    assert "five deque columns" in capsys.readouterr().out


def test_fleet_memory_second_pass_fills_the_histories_further() -> None:
    from ffcomp.bench import fleet_memory

    res = fleet_memory.run(3, 40, top=0, trace=False)
    assert res["pass1"]["history_held"] == 3 * 40 and res["pass2"]["history_held"] == 3 * 80
    assert res["pass2"]["robots"] == 3 and res["pass2"]["dropped"] == 0


def test_learning_path_learns_at_each_gathering_interval_and_times_its_parts(tmp_path: Path, capsys) -> None:
    out = tmp_path / "lp.json"
    assert learning_path.main(["--seconds", "0.6", "--warmup", "1.2", "--robots", "2", "--gather", "0", "0.05",
                               "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert [r["gather_s"] for r in res["runs"]] == [0.0, 0.05]
    for r in res["runs"]:
        assert r["learned"] > 50 and r["worker_cpu_us_per_sample"] > 0
        assert set(r["parts_us_per_sample"]) == {"learn", "pair_observe", "pair_command", "publish"}
        assert r["parts_us_per_sample"]["learn"] > 0
    assert "gather (s)" in capsys.readouterr().out
    from ffcomp.service.compensator import Compensator
    assert not hasattr(Compensator.learn, "__wrapped__")  # the timers are gone after the run
