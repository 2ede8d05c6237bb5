"""`ffcomp serve`: run the compensation server (embedded default: peer on tcp/127.0.0.1:7447)."""
from __future__ import annotations

import argparse
import gc
import logging
import signal
import sys
import threading
from typing import Any

from ffcomp.schemas import keys
from ffcomp.schemas.zconf import DEFAULT_SERVER_ENDPOINT, add_zenoh_args, zenoh_config
from ffcomp.service.errors import ConfigError

log = logging.getLogger("ffcomp.serve")

SWITCH_INTERVAL = 0.0005  # s, sys.setswitchinterval for the server process (default 0.005)
GC_YOUNG_THRESHOLD = 10_000
"""net new container objects between two young collections of the server process (Python's
default: 700); the older generations keep their default ratios"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ffcomp serve",
        description="Serve adaptive feedforward compensation over Zenoh. Without flags: peer mode, listening on "
        f"{DEFAULT_SERVER_ENDPOINT}, multicast and gossip scouting off, the shipped default fleet "
        "(robots 'tracked*'/'hector*' are tracked robots, every other id an SSL omni robot).",
    )
    p.add_argument("--fleet", metavar="FLEET.toml",
                   help="fleet file: robot classes and id patterns (default: the shipped default fleet); "
                   "--config is Zenoh's configuration only")
    p.add_argument("--prefix", default=keys.DEFAULT_PREFIX, help="key-expression prefix (default: %(default)s)")
    p.add_argument("--server-id", help="id in the liveliness token <prefix>/server/<id> (default: host-pid)")
    p.add_argument("--shards", type=int, metavar="N",
                   help="run N server processes that share the fleet behind a router on the Zenoh endpoints "
                   "(service/shards.py); each gets the server id <server-id or host>-<k> and <data>/shard-<k>")
    p.add_argument("--learning", choices=("thread", "process"),
                   help="where the learning worker runs (overrides the fleet's server.learning): a thread of "
                   "the server, or a process of its own, so that predicts never wait for learning")
    p.add_argument("--check-config", action="store_true", help="load the fleet file, print it as JSON and exit")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    p.add_argument("--background-nice", type=int, default=0, metavar="N",
                   help="raise the nice value of the learning, recording and snapshot threads by N (Linux; "
                   "0 = as the process)")
    add_zenoh_args(p)
    from ffcomp.service.persistence import add_arguments as add_persistence_args

    add_persistence_args(p)
    from ffcomp.service.liveview import add_arguments as add_liveview_args

    add_liveview_args(p)
    return p


def serve_main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    fleet_path = args.fleet
    from ffcomp.service.config import load_fleet  # after argument parsing: --help stays fast

    try:
        fleet = load_fleet(fleet_path)
        keys.check_prefix(args.prefix)
        if args.server_id:
            keys.check_server_id(args.server_id)
    except (ConfigError, ValueError) as exc:
        print(f"ffcomp serve: {exc}", file=sys.stderr)
        return 2
    if args.learning is not None:
        import dataclasses

        fleet = dataclasses.replace(fleet, server=dataclasses.replace(fleet.server, learning=args.learning))
    if args.check_config:
        import json

        print(json.dumps(fleet.to_dict(), indent=2))
        return 0
    if args.shards is not None:
        if not 1 <= args.shards <= 64:
            print(f"ffcomp serve: --shards must be in 1..64, got {args.shards}", file=sys.stderr)
            return 2
        if args.foxglove is not None:
            print("ffcomp serve: --foxglove serves one process's view; it cannot be combined with --shards",
                  file=sys.stderr)
            return 2
        from ffcomp.service.shards import run_shards

        return run_shards(args, argv)
    try:
        # a Zenoh client of a router (--mode client) reaches everything through it: no listener of its own
        zconf = zenoh_config(args, default_listen=[] if args.mode == "client" else [DEFAULT_SERVER_ENDPOINT])
    except ValueError as exc:
        print(f"ffcomp serve: {exc}", file=sys.stderr)
        return 2

    from ffcomp.service.persistence import Persistence
    from ffcomp.service.server import default_server_id

    server_id = args.server_id or default_server_id()
    try:
        persist = Persistence.from_args(args, server_id)
    except (ValueError, OSError) as exc:
        print(f"ffcomp serve: {exc}", file=sys.stderr)
        return 2
    locks = _lock_directories(persist.opts.log_dir, persist.opts.snapshot_dir)
    if locks is None:
        return 1
    try:
        return _serve(args, fleet, zconf, server_id, persist)
    finally:
        for lock in locks:
            lock.release()


def _lock_directories(*dirs: Any) -> list[Any] | None:
    """Lock every directory this server writes (service/datalock.py); None (after saying why on
    stderr) if another server holds one."""
    from ffcomp.service.datalock import DirectoryLock

    locks: list[Any] = []
    seen: set[Any] = set()
    try:
        for d in dirs:
            if d is None or d.resolve() in seen:
                continue
            seen.add(d.resolve())
            locks.append(DirectoryLock(d).acquire())
    except OSError as exc:  # DirectoryInUse, or the directory cannot be created
        print(f"ffcomp serve: {exc}", file=sys.stderr)
        for lock in locks:
            lock.release()
        return None
    return locks


def _serve(args: argparse.Namespace, fleet: Any, zconf: Any, server_id: str, persist: Any) -> int:
    from ffcomp.service.server import Server

    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        log.info("signal %s: shutting down", signal.Signals(signum).name)
        stop.set()

    # Predict must not wait the default 5 ms for the GIL while the learning worker computes.
    sys.setswitchinterval(SWITCH_INTERVAL)
    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        recorder = persist.open_recorder()
        if args.foxglove is not None:  # the live view sits in front of the recorder
            from ffcomp.service.liveview import LiveView

            recorder = LiveView(recorder, port=args.foxglove)
            log.info("live view for Foxglove on ws://127.0.0.1:%d", recorder.port)
        server = Server(fleet, zconf, prefix=args.prefix, server_id=server_id,
                        recorder=recorder, snapshot_hook=persist.snapshot_hook)
        persist.attach(server)  # restore models (snapshots + logs), hooks, periodic snapshots
        from ffcomp.service.learning_process import LearningProcess

        if isinstance(server.worker, LearningProcess):  # niced as a whole, from its start
            server.worker.niceness = args.background_nice
        # Everything that exists once the server is up (modules, compiled kernels, restored models)
        # lives as long as the process: out of the cyclic collector's reach, a full collection no
        # longer walks it (its full collections stalled predicts past the client's timeout at the
        # SSL load; docs/measurements.md).
        def started() -> None:
            gc.freeze()
            # Decoded messages die young, but queued learning work lives until the worker takes it:
            # with the default 700 every young collection catches (and promotes) thousands of queued
            # items, so a busy server spent its time in collections of the older generations.
            gc.set_threshold(GC_YOUNG_THRESHOLD, *gc.get_threshold()[1:])
            if args.background_nice:
                from ffcomp.service.priority import lower_background_threads

                log.info("background threads niced: %s", lower_background_threads(args.background_nice))

        server.run(stop, on_started=started)
    except Exception as exc:  # e.g. the listen endpoint is taken
        log.error("server failed: %s: %s", type(exc).__name__, exc)
        return 1
    return 0
