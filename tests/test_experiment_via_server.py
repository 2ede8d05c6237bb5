"""`--via-server`: the same experiment through the real client and a real server process gives the
same curves as in-process, within the noise of asynchronous learning."""
from __future__ import annotations

import importlib.util

import pytest

from ffcomp.sim.experiments import tracking
from ffcomp.sim.experiments.common import Options


def _learner() -> str:
    return "lwpr" if importlib.util.find_spec("ffcomp.service.learners.lwpr") else "rls"


def test_via_server_matches_in_process_on_a_quick_tracking_run(tmp_path):
    from ffcomp.sim.remote import ServerBackend

    learner = _learner()
    local = tracking.run(Options(quick=True, seed=3), controllers=["none", learner])
    backend = ServerBackend(tmp_path / "server")
    try:
        remote = tracking.run(Options(quick=True, seed=3, backend=backend), controllers=["none", learner])
        pid = backend.server.proc.pid
    finally:
        backend.close()
    assert backend.server.proc.returncode is not None  # the server process is gone (ended by PID)
    assert remote["backend"] == "via-server" and local["backend"] == "in-process"
    a, b = local["results"]["circle"][learner], remote["results"]["circle"][learner]
    assert len(a) == len(b) == 4
    for ra, rb in zip(a, b):
        # learning really happened on the server: every measurement was offered and paired there
        assert rb["stats"]["fallbacks"] == 0 and rb["stats"]["paired"] == ra["stats"]["paired"]
        assert rb["vel_rmse_xy"] == pytest.approx(ra["vel_rmse_xy"], rel=0.25, abs=0.01)
        assert rb["vel_rmse"][2] == pytest.approx(ra["vel_rmse"][2], rel=0.25, abs=0.02)
    # and the curve is a learning curve in both: the error drops by more than half
    assert b[-2]["vel_rmse_xy"] < 0.5 * b[0]["vel_rmse_xy"]
    # the baseline does not touch the server and is bit-identical
    assert local["results"]["circle"]["none"] == remote["results"]["circle"]["none"]
    assert pid > 0
