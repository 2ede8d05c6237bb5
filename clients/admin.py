"""The admin command line: `ffcomp info|fleet|reset|freeze|unfreeze|snapshot`.

    ffcomp fleet                                   # robots of every server (merged), one row each, with its owner
    ffcomp info ssl-3 [--config-only]              # one robot's model, counters (and class config)
    ffcomp reset ssl-3 ssl-4 | --all               # forget the model(s)
    ffcomp freeze ssl-3 | --all                    # predict only, no learning
    ffcomp unfreeze ssl-3 | --all
    ffcomp snapshot [ROBOT ...]                    # write snapshots now (default: every robot)

Every command takes the shared Zenoh flags (default: peer, connect tcp/127.0.0.1:7447, no
scouting), ``--prefix``, ``--timeout`` and ``--json`` (raw JSON replies instead of a table; one
JSON document per line when several robots are addressed). Exit code 0 on success, 1 when no server
answers or the server refuses the request, 2 for usage errors.
"""
from __future__ import annotations

import argparse
import json
import sys
from typing import Any, Callable, Sequence

from ffcomp.clients.errors import AdminError, ClientConfigError, ServerUnavailable
from ffcomp.schemas import keys, zconf


# --------------------------------------------------------------------------- formatting
def _num(x: Any) -> str:
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, float):
        return f"{x:.4g}"
    if isinstance(x, list):
        return " ".join(_num(e) for e in x) if x else "-"
    if isinstance(x, dict):
        return ", ".join(f"{k}={_num(v)}" for k, v in x.items()) if x else "-"
    return str(x)


def format_kv(rows: Sequence[tuple[str, Any]]) -> str:
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {_num(v)}" for k, v in rows)


def format_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    cells = [list(header)] + [[_num(c) for c in row] for row in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def format_info(info: dict[str, Any]) -> str:
    rows: list[tuple[str, Any]] = [
        ("robot", info.get("robot")),
        ("class", info.get("class")),
        ("learner", info.get("learner")),
        ("samples", info.get("samples")),
        ("updates", info.get("updates")),
        ("model_size", info.get("model_size")),
        ("frozen", info.get("frozen")),
        ("error_rms", info.get("error_rms")),
    ]
    rows += [(f"counters.{k}", v) for k, v in (info.get("counters") or {}).items()]
    rows += [(f"params.{k}", v) for k, v in (info.get("params") or {}).items()]
    rows += [(f"settings.{k}", v) for k, v in (info.get("settings") or {}).items()]
    rows += [(f"learner.{k}", v) for k, v in (info.get("learner_summary") or {}).items()]
    known = {"v", "robot", "class", "learner", "samples", "updates", "model_size", "frozen", "error_rms",
             "counters", "params", "settings", "learner_summary"}
    rows += [(k, v) for k, v in info.items() if k not in known]  # additive fields of newer servers
    return format_kv(rows)


def format_config(reply: dict[str, Any]) -> str:
    config = reply.get("config") or {}
    rows: list[tuple[str, Any]] = [("robot", reply.get("robot")), ("class", reply.get("class"))]
    for k, v in config.items():
        if isinstance(v, dict):
            rows += [(f"{k}.{kk}", vv) for kk, vv in v.items()]
        else:
            rows.append((k, v))
    return format_kv(rows)


def format_fleet(listings: Sequence[dict[str, Any]]) -> str:
    """Every server's listing merged into one table by robot id, with the server that owns each
    robot; a robot two servers list (a split, reported by both) shows both, marked."""
    by_robot: dict[str, list[tuple[str, dict[str, Any]]]] = {}
    for listing in listings:
        for r in listing.get("robots") or []:
            by_robot.setdefault(str(r.get("robot")), []).append((str(listing.get("server")), r))
    servers = sorted({str(x.get("server")) for x in listings} | {s for x in listings for s in x.get("servers") or []})
    conflicts = sorted({c for x in listings for c in x.get("conflicts") or []})
    n = len(by_robot)
    head = f"{n} robot{'s' if n != 1 else ''} on {len(servers)} server{'s' if len(servers) != 1 else ''} ({', '.join(servers)})"
    split = sorted(r for r, owners in by_robot.items() if len(owners) > 1)
    if split:
        head += f"\nSPLIT: listed by two servers at once: {', '.join(split)}"
    if conflicts:
        head += f"\nclaimed by two servers earlier (settled): {', '.join(conflicts)}"
    if not by_robot:
        return head
    rows = [[rid, owner + (" (SPLIT)" if len(owners) > 1 else ""), r.get("class"), r.get("learner"), r.get("samples"),
             r.get("model_size"), r.get("frozen"), r.get("error_rms")]
            for rid, owners in sorted(by_robot.items()) for owner, r in owners]
    return head + "\n" + format_table(["ROBOT", "OWNER", "CLASS", "LEARNER", "SAMPLES", "MODEL", "FROZEN", "ERROR_RMS"],
                                      rows)


# --------------------------------------------------------------------------- plumbing
def _parser(prog: str, description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=f"ffcomp {prog}", description=description)
    p.add_argument("--json", action="store_true", help="print the raw JSON reply instead of a table")
    p.add_argument("--prefix", default=keys.DEFAULT_PREFIX, help=f"key prefix (default: {keys.DEFAULT_PREFIX})")
    p.add_argument("--timeout", type=float, default=3.0, metavar="S",
                   help="seconds to wait for the server (default: 3)")
    zconf.add_zenoh_args(p)
    return p


def _robots_args(p: argparse.ArgumentParser, *, required: bool) -> None:
    p.add_argument("robots", nargs="*", metavar="ROBOT", help="robot id(s)")
    p.add_argument("--all", action="store_true", help="every robot the server holds")
    p.set_defaults(_robots_required=required)


def _err(prog: str, msg: str) -> int:
    print(f"ffcomp {prog}: {msg}", file=sys.stderr)
    return 1


def _run(prog: str, args: argparse.Namespace, body: Callable[[Any], int]) -> int:
    from ffcomp.clients.client import CompensationClient  # imports zenoh: only once the arguments are fine

    if not (0 < args.timeout < 3600):
        return _err(prog, f"--timeout must be in (0, 3600) s, got {args.timeout}")
    try:
        conf = zconf.zenoh_config(args, default_connect=[zconf.DEFAULT_SERVER_ENDPOINT])
        client = CompensationClient(conf, args.prefix, admin_timeout=args.timeout)
    except (ValueError, ClientConfigError) as exc:
        return _err(prog, str(exc))
    try:
        if not client.wait_for_server(args.timeout):
            return _err(prog, f"no ffcomp server found under prefix {args.prefix!r} within {args.timeout:g} s "
                              f"(is `ffcomp serve` running and reachable?)")
        return body(client)
    except ServerUnavailable as exc:
        return _err(prog, str(exc))
    except AdminError as exc:
        return _err(prog, str(exc))
    except ClientConfigError as exc:
        return _err(prog, str(exc))
    finally:
        client.close()


def _print_json(doc: Any) -> None:
    print(json.dumps(doc, sort_keys=False))


def _targets(client: Any, args: argparse.Namespace) -> list[str]:
    robots = list(args.robots)
    if args.all or (not robots and not args._robots_required):
        for listing in client.fleet():
            robots += [r["robot"] for r in listing.get("robots", []) if r["robot"] not in robots]
    return robots


# --------------------------------------------------------------------------- commands
def info_main(argv: list[str]) -> int:
    p = _parser("info", "show one robot's learner, model size, error and counters")
    p.add_argument("robot", metavar="ROBOT")
    p.add_argument("--config-only", action="store_true", help="show the robot's class configuration instead")
    args = p.parse_args(argv)
    if not keys.is_robot_id(args.robot):
        p.error(f"robot id {args.robot!r} must match {keys.ROBOT_ID_PATTERN}")

    def body(client: Any) -> int:
        reply = client.admin(args.robot, "config" if args.config_only else "info")
        if args.json:
            _print_json(reply)
        else:
            print(format_config(reply) if args.config_only else format_info(reply))
        return 0

    return _run("info", args, body)


def fleet_main(argv: list[str]) -> int:
    p = _parser("fleet", "list the robots of every server on the prefix (merged), with their owner and models")
    args = p.parse_args(argv)

    def body(client: Any) -> int:
        listings = client.fleet()
        if args.json:
            _print_json(listings[0] if len(listings) == 1 else listings)
        else:
            print(format_fleet(listings))
        return 0

    return _run("fleet", args, body)


def _robot_op(op: str, description: str, *, required: bool) -> Callable[[list[str]], int]:
    def main(argv: list[str]) -> int:
        p = _parser(op, description)
        _robots_args(p, required=required)
        args = p.parse_args(argv)
        if required and not args.robots and not args.all:
            p.error("give at least one ROBOT, or --all")
        bad = [r for r in args.robots if not keys.is_robot_id(r)]
        if bad:
            p.error(f"robot id(s) {', '.join(map(repr, bad))} must match {keys.ROBOT_ID_PATTERN}")

        def body(client: Any) -> int:
            robots = _targets(client, args)
            if not robots:
                print(f"ffcomp {op}: the server holds no robots; nothing to do", file=sys.stderr)
                return 0
            failed = 0
            rows = []
            for robot in robots:
                try:
                    reply = client.admin(robot, op)
                except AdminError as exc:
                    failed += 1
                    print(f"ffcomp {op}: {robot}: {exc}", file=sys.stderr)
                    continue
                if args.json:
                    _print_json(reply)
                else:
                    rows.append([robot, op, "ok" if reply.get("ok") else "not ok",
                                 _num({k: v for k, v in reply.items() if k not in ("v", "robot", "op", "ok")})])
            if rows:
                print(format_table(["ROBOT", "OP", "RESULT", "DETAIL"], rows))
            return 1 if failed else 0

        return _run(op, args, body)

    main.__doc__ = description
    return main


reset_main = _robot_op("reset", "reset robot models (forget everything learned)", required=True)
freeze_main = _robot_op("freeze", "stop learning for robots (predict continues with the frozen model)",
                        required=True)
unfreeze_main = _robot_op("unfreeze", "resume learning for robots", required=True)
snapshot_main = _robot_op("snapshot", "ask the server to write model snapshots now (default: every robot)",
                          required=False)
