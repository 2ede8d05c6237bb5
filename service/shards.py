"""`ffcomp serve --shards N`: N server processes on one host sharing one fleet, behind a router.

One Python process is bounded by its interpreter lock, however many cores the host has. This
process opens a Zenoh router session on the endpoints the Zenoh flags give (default
``tcp/127.0.0.1:7447``, the same address a single server would listen on, so clients change
nothing) and starts N ``ffcomp serve --mode client`` processes connected to it, which share the
fleet by ownership (service/ownership.py). With ``--mode client --connect ROUTER`` no router is
opened here: the N servers join that router (zenohd) instead.

Each shard gets a stable server id, ``<server-id or host>-<k>``, so after a restart it owns the
same robots again (the hash is over the ids), and its own data directory ``<data>/shard-<k>``
(one server per data directory). Every other ``ffcomp serve`` flag is passed on to every shard
except the Zenoh ones, which configure the router. A shard that exits on its own (a crash, a
kill) is started again after ``RESTART_DELAY_S``; meanwhile the others serve its robots. SIGTERM
or SIGINT stops every shard (each hands its robots over and writes its snapshots), then the router.
"""
from __future__ import annotations

import argparse
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

from ffcomp.schemas import keys
from ffcomp.schemas.zconf import DEFAULT_SERVER_ENDPOINT, zenoh_config

if TYPE_CHECKING:  # annotations only: the function that opens a session imports zenoh itself
    import zenoh

log = logging.getLogger("ffcomp.shards")

RESTART_DELAY_S = 1.0
READY_TIMEOUT_S = 120.0  # s for one shard to show its token (a first start may compile kernels)
STOP_TIMEOUT_S = 20.0
# flags not passed to the shards: the Zenoh ones (they configure the router) and those set per shard
_OWN_FLAGS = {"--shards": 1, "--listen": 1, "-l": 1, "--connect": 1, "-e": 1, "--mode": 1, "-m": 1, "--config": 1,
              "-c": 1, "--cfg": 1, "--server-id": 1, "--data": 1, "--no-multicast-scouting": 0,
              "--multicast-scouting": 0}


def shard_argv(argv: Sequence[str]) -> list[str]:
    """``argv`` of `ffcomp serve` without the flags the shards must not inherit."""
    out: list[str] = []
    skip = 0
    for token in argv:
        if skip:
            skip -= 1
            continue
        name = token.split("=", 1)[0]
        if name in _OWN_FLAGS:
            skip = 0 if "=" in token else _OWN_FLAGS[name]
            continue
        out.append(token)
    return out


def _connectable(endpoint: str) -> str:
    """The endpoint a local process connects to for a listen endpoint (0.0.0.0 / [::] -> loopback)."""
    proto, _, addr = endpoint.partition("/")
    host, _, port = addr.rpartition(":")
    if host in ("0.0.0.0", "[::]", "::", ""):
        host = "127.0.0.1"
    return f"{proto}/{host}:{port}"


def run_shards(args: argparse.Namespace, argv: Sequence[str]) -> int:
    n = args.shards
    base_id = args.server_id or "".join(c if c.isalnum() or c in "_-" else "-" for c in socket.gethostname())[:40]
    ids = [f"{base_id}-{k}" for k in range(n)]
    for sid in ids:
        keys.check_server_id(sid)
    router = None
    if args.mode == "client":
        if not args.connect:
            print("ffcomp serve --shards: --mode client needs --connect ROUTER", file=sys.stderr)
            return 2
        connect = list(args.connect)
    else:
        import zenoh

        try:
            conf = zenoh_config(args, default_listen=[DEFAULT_SERVER_ENDPOINT], default_mode="router")
            router = zenoh.open(conf)
        except Exception as exc:  # a busy port, a bad endpoint
            print(f"ffcomp serve --shards: cannot open the router session: {exc}", file=sys.stderr)
            return 1
        connect = [_connectable(e) for e in (args.listen or [DEFAULT_SERVER_ENDPOINT])]
    common = shard_argv(argv)
    data = Path(args.data)

    def command(k: int) -> list[str]:
        cmd = [sys.executable, "-m", "ffcomp", "serve", *common, "--mode", "client", "--server-id", ids[k],
               "--data", str(data / f"shard-{k}")]
        for e in connect:
            cmd += ["--connect", e]
        return cmd

    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    procs: list[subprocess.Popen | None] = [None] * n
    try:
        for k in range(n):  # one after the other: each sees the ones before it when it claims robots
            procs[k] = subprocess.Popen(command(k), stdin=subprocess.DEVNULL)
            if router is not None and not _wait_token(router, args.prefix, ids[k], procs[k], stop):
                log.error("shard %s did not come up", ids[k])
                return 1
        print(f"ffcomp serve --shards {n}: servers {', '.join(ids)} via {', '.join(connect)}", flush=True)
        restart_at: dict[int, float] = {}
        while not stop.wait(0.2):
            for k, p in enumerate(procs):
                if p is not None and p.poll() is not None:
                    log.warning("shard %s exited with %s: starting it again in %g s", ids[k], p.returncode,
                                RESTART_DELAY_S)
                    procs[k] = None
                    restart_at[k] = time.monotonic() + RESTART_DELAY_S
            for k, at in list(restart_at.items()):
                if time.monotonic() >= at:
                    del restart_at[k]
                    procs[k] = subprocess.Popen(command(k), stdin=subprocess.DEVNULL)
        return 0
    finally:
        _stop_all([p for p in procs if p is not None])
        if router is not None:
            router.close()


def _wait_token(session: zenoh.Session, prefix: str, server_id: str, proc: subprocess.Popen, stop: threading.Event) -> bool:
    key = keys.server_token_key(server_id, prefix)
    deadline = time.monotonic() + READY_TIMEOUT_S
    while time.monotonic() < deadline and not stop.is_set() and proc.poll() is None:
        if any(r.ok is not None for r in session.liveliness().get(key, timeout=1.0)):
            return True
        time.sleep(0.1)
    return False


def _stop_all(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            os.kill(p.pid, signal.SIGTERM)
    deadline = time.monotonic() + STOP_TIMEOUT_S
    for p in procs:
        try:
            p.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            os.kill(p.pid, signal.SIGKILL)
            p.wait(5)
