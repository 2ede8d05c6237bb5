"""The `ffcomp` entry point: a thin dispatcher.

Each package owns its subcommands; they are imported only when called, so that
`ffcomp info` never pays for numba or matplotlib and the packages keep importing one way
(README, "Layout").
"""
from __future__ import annotations

import importlib
import sys

# subcommand -> ("module:function", one-line help). The function takes argv (list[str]) -> int.
COMMANDS: dict[str, tuple[str, str]] = {
    "serve": ("ffcomp.service.cli:serve_main", "run the compensation server"),
    "router": ("ffcomp.service.router:main", "run a Zenoh router (development and tests; deploy zenohd)"),
    "replay": ("ffcomp.service.replay:main", "rebuild models offline from MCAP logs"),
    "log": ("ffcomp.service.logtools:main", "inspect (info) or convert (export) MCAP logs"),
    "demo": ("ffcomp.sim.demo:main", "server + simulated SSL fleet end to end"),
    "experiment": ("ffcomp.sim.experiments.cli:main", "reproduce the paper's experiments"),
    "bench": ("ffcomp.bench.cli:main", "benchmarks: learners, service, soak, failover, shards"),
    "info": ("ffcomp.clients.admin:info_main", "show one robot's model and counters"),
    "fleet": ("ffcomp.clients.admin:fleet_main", "list every server's robots, with their owner"),
    "reset": ("ffcomp.clients.admin:reset_main", "reset one robot's model"),
    "freeze": ("ffcomp.clients.admin:freeze_main", "stop learning for a robot (predict only)"),
    "unfreeze": ("ffcomp.clients.admin:unfreeze_main", "resume learning for a robot"),
    "snapshot": ("ffcomp.clients.admin:snapshot_main", "ask the server to write snapshots now"),
}


def _usage() -> str:
    width = max(map(len, COMMANDS))
    rows = "\n".join(f"  {name:<{width}}  {help_}" for name, (_, help_) in COMMANDS.items())
    return f"usage: ffcomp COMMAND [ARGS...]\n\ncommands:\n{rows}\n\n`ffcomp COMMAND --help` for details."


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    if argv[0] in ("-V", "--version"):
        from ffcomp import __version__

        print(f"ffcomp {__version__}")
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"ffcomp: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    target, _ = COMMANDS[name]
    module_name, func_name = target.split(":")
    func = getattr(importlib.import_module(module_name), func_name)
    try:
        return int(func(rest) or 0)
    except KeyboardInterrupt:
        return 130
