"""`ffcomp router`: a Zenoh router for development and tests, hosted by the eclipse-zenoh wheel.

Real deployments run ``zenohd`` (the `eclipse/zenoh` image; README, "Deployment"). Where no
zenohd can be installed, the wheel's own runtime routes just the same once a session is opened in
``mode: "router"``; it has no plugins (no REST API, no storage). Servers and clients then run as
Zenoh clients of it: ``ffcomp serve --mode client --connect tcp/HOST:7447`` and
``CompensationClient(conf)`` with a ``zenoh.Config`` in mode ``"client"`` that connects to it.
"""
from __future__ import annotations

import argparse
import signal
import sys
import threading

from ffcomp.schemas.zconf import DEFAULT_SERVER_ENDPOINT, add_zenoh_args, zenoh_config


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ffcomp router",
                                description="Run a Zenoh router (router mode of the eclipse-zenoh wheel). Without "
                                f"flags: listen on {DEFAULT_SERVER_ENDPOINT}, multicast and gossip scouting off.")
    add_zenoh_args(p)
    return p


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    try:
        conf = zenoh_config(args, default_listen=[DEFAULT_SERVER_ENDPOINT], default_mode="router")
    except ValueError as exc:
        print(f"ffcomp router: {exc}", file=sys.stderr)
        return 2
    import zenoh

    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    try:
        session = zenoh.open(conf)
    except Exception as exc:  # zenoh raises its own error type for a busy port or a bad endpoint
        print(f"ffcomp router: cannot open the router session: {exc}", file=sys.stderr)
        return 1
    try:
        print(f"ffcomp router: routing as {session.info.zid()} on "
              f"{', '.join(args.listen or [DEFAULT_SERVER_ENDPOINT])}", flush=True)
        stop.wait()
    finally:
        session.close()
    return 0
