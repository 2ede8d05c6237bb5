"""Two servers on one prefix share its fleet (tests/test_sharding.py): each sees the other's
liveliness token and reports it (stats, the log, an event), and leaves it when the other goes."""
from __future__ import annotations

import time

from conftest import client_zenoh_config, free_port, start_server
from ffcomp.bench.service import server_stats
from ffcomp.clients import CompensationClient


def _others(client: CompensationClient, server_id: str) -> list[str] | None:
    """What server ``server_id`` reports in its stats (None: it did not answer)."""
    from ffcomp.schemas import codec

    for reply in client.session.get(f"ffcomp/server/{server_id}/stats", timeout=2.0):
        if reply.ok is not None:
            return codec.decode_json(None, reply.ok.payload.to_bytes())["other_servers"]
    return None


def test_a_second_server_on_the_same_prefix_is_seen_by_both(tmp_path) -> None:
    port_a = free_port()
    a = start_server(port_a, "--no-record", "--server-id", "first")
    b = start_server(None, "--no-record", "--server-id", "second", "--connect", f"tcp/127.0.0.1:{port_a}")
    try:
        # each asked through its own port (peers do not route between other peers)
        with CompensationClient(client_zenoh_config(port_a), timeout=0.5) as ca, \
                CompensationClient(client_zenoh_config(b.port), timeout=0.5) as cb:
            assert ca.wait_for_server(20.0) and cb.wait_for_server(20.0)
            deadline = time.monotonic() + 20.0
            while not (_others(ca, "first") == ["second"] and _others(cb, "second") == ["first"]):
                assert time.monotonic() < deadline, (_others(ca, "first"), _others(cb, "second"))
                time.sleep(0.1)
            assert server_stats(ca) is not None
        b.stop()
        with CompensationClient(client_zenoh_config(port_a), timeout=0.5) as client:
            deadline = time.monotonic() + 20.0
            while _others(client, "first"):  # the second one left: no longer reported
                assert time.monotonic() < deadline
                time.sleep(0.1)
        assert "ffcomp server second shares prefix ffcomp" in a.log()
        assert "ffcomp server first shares prefix ffcomp" in b.log()
        assert "ffcomp server second left prefix ffcomp" in a.log()
    finally:
        b.stop()
        a.stop()


def test_one_server_alone_reports_no_other() -> None:
    port = free_port()
    srv = start_server(port, "--no-record", "--server-id", "alone")
    try:
        with CompensationClient(client_zenoh_config(port), timeout=0.5) as client:
            assert client.wait_for_server(20.0)
            time.sleep(0.5)
            assert _others(client, "alone") == []  # it answers, and knows of no other
    finally:
        srv.stop()
