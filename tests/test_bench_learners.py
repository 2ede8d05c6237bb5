"""`ffcomp bench learners --quick --json FILE`: the JSON layout and finite accuracy figures.

Timings are not asserted (benchmarks, not tests); only that they are there and positive.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from ffcomp.bench import learners as bench
from ffcomp.service.learners import REGISTRY

WORKLOADS = {"lwpr": {"cross", "compensation"}, "rls": {"cross", "compensation"},
             "sogp": {"cross", "cross_cap100", "compensation"}}
N_OUT = {"cross": 1, "cross_cap100": 1, "compensation": 3}
TIMING_FIELDS = ["predict_us_p50", "update_us_p50", "predict_us_mean", "update_us_mean",
                 "predict_us_p99", "update_us_p99",
                 "predict_std_us_p50", "predict_std_us_mean", "predict_std_us_p99"]


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[int, dict, str]:
    out = tmp_path_factory.mktemp("bench") / "learners.json"
    rc = bench.main(["--quick", "--json", str(out)])
    return rc, json.loads(out.read_text(encoding="utf-8")), str(out)


def test_quick_run_succeeds(quick_run: tuple[int, dict, str]) -> None:
    rc, doc, _ = quick_run
    assert rc == 0
    assert set(doc["learners"]) == set(REGISTRY)
    assert doc["scale"]["quick"] is True


def test_every_learner_and_workload_has_every_field(quick_run: tuple[int, dict, str]) -> None:
    _, doc, _ = quick_run
    for name, workloads in WORKLOADS.items():
        assert set(doc["learners"][name]) == workloads
        for workload in workloads:
            r = doc["learners"][name][workload]
            for field in TIMING_FIELDS:
                assert isinstance(r[field], float) and r[field] > 0, (name, workload, field)
            assert r["update_us_p50"] <= r["update_us_p99"]
            assert isinstance(r["model_size"], int) and r["model_size"] > 0
            assert isinstance(r["nmse"], list) and len(r["nmse"]) == N_OUT[workload]
            assert all(isinstance(v, float) and math.isfinite(v) and v >= 0 for v in r["nmse"])
            assert isinstance(r["reference"], dict) and r["reference"]["source"]


def test_accuracy_is_plausible_even_in_quick_mode(quick_run: tuple[int, dict, str]) -> None:
    """Not a speed or precision target, only that the workloads are wired up correctly: the
    nonlinear learners beat a constant predictor (nMSE 1) clearly, and RLS fits the linear
    compensation outputs almost exactly."""
    _, doc, _ = quick_run
    L = doc["learners"]
    assert L["lwpr"]["cross"]["nmse"][0] < 0.5
    assert L["sogp"]["cross"]["nmse"][0] < 0.5
    assert max(L["rls"]["compensation"]["nmse"][:2]) < 1e-2
    assert max(L["lwpr"]["compensation"]["nmse"]) < 0.5
    assert max(L["sogp"]["compensation"]["nmse"]) < 0.5


def test_machine_note(quick_run: tuple[int, dict, str]) -> None:
    _, doc, _ = quick_run
    m = doc["machine"]
    assert m["cpu_model"] and m["cpus"] >= 1 and len(m["load_average_1_5_15"]) == 3


def test_missing_learner_module_fails_loudly(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setitem(REGISTRY, "ghost", "ffcomp.service.learners.no_such_module:Ghost")
    out = tmp_path / "x.json"
    assert bench.main(["--quick", "--json", str(out)]) != 0
    assert "ghost" in capsys.readouterr().err
    assert not out.exists()


def test_without_the_c_library_the_json_says_so(quick_run: tuple[int, dict, str]) -> None:
    _, doc, _ = quick_run
    assert doc["lwpr_vs_c"]["library"] is None and "--lwpr-c" in doc["lwpr_vs_c"]["note"]


def test_a_path_that_is_not_the_c_library_is_an_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    not_a_library = tmp_path / "liblwpr.so"
    not_a_library.write_text("not a shared object")
    assert bench.main(["--quick", "--only", "rls", "--lwpr-c", str(not_a_library)]) == 1
    assert "not a usable LWPR C library" in capsys.readouterr().err
