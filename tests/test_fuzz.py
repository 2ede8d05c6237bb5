"""Hostile messages against a real server (ffcomp.bench.fuzz): after every case the server is up,
a frozen probe robot answers bit for bit as before and in time, and no reply says ``internal``.

A fixed budget runs here; the long run is ``FFCOMP_FUZZ_EXAMPLES=11000 python3 dev.py test
tests/test_fuzz.py`` (README)."""
from __future__ import annotations

import os

import pytest
from hypothesis import HealthCheck, given, settings

from conftest import client_zenoh_config, start_server
from ffcomp.bench import fuzz
from ffcomp.clients import CompensationClient

EXAMPLES = int(os.environ.get("FFCOMP_FUZZ_EXAMPLES", "300"))


@pytest.fixture(scope="module")
def target():
    srv = start_server(None, "--no-record")
    client = CompensationClient(client_zenoh_config(srv.port), timeout=1.0, admin_timeout=5.0)
    try:
        assert client.wait_for_server(30.0)
        probe = fuzz.Probe(client)
        yield srv, client, probe, fuzz.Tally()
    finally:
        client.close()
        assert srv.stop() == 0, srv.log()[-3000:]


@settings(max_examples=EXAMPLES, deadline=None, database=None, derandomize=True,
          suppress_health_check=list(HealthCheck))
@given(c=fuzz.case())
def test_hostile_message_changes_nothing(target, c) -> None:
    srv, client, probe, tally = target
    internal_before = len(tally.internal)
    fuzz.send(client.session, c, tally)
    assert srv.alive(), srv.log()[-3000:]
    assert len(tally.internal) == internal_before, tally.internal[-1]
    probe.check(tally)


def test_the_run_was_real_and_the_probe_stayed_fast(target) -> None:
    srv, client, probe, tally = target
    s = tally.summary()
    assert s["sent"] >= EXAMPLES // 2 and s["replies"] > 0 and s["error_codes"], s
    assert s["internal"] == 0, tally.internal[:3]
    assert s["probe_p99_ms"] <= 1e3 * fuzz.PROBE_P99_LIMIT_S * 4, s  # generous here: the machine is shared
    stats = client.fleet()
    assert stats  # still listing
    print("fuzz:", s)
