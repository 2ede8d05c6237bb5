"""`ffcomp replay LOG.mcap... [--robot ID] [--learner NAME] [--set KEY=VALUE] [--json FILE]`.

Rebuilds each robot's model from the recorded samples. With the recorded learner and settings the
result is the live model, bit for bit. With ``--learner``/``--set`` it shows what another learner
or other parameters would have done on the same data (see :mod:`ffcomp.service.rebuild` for the
robot model this assumes): the per-axis RMS error without compensation (estimated), with the live
compensation (recorded) and with the replayed one, over all samples and over the second half.

``--set KEY=VALUE`` sets a learner parameter (``lam=0.99``) or, as ``settings.KEY=VALUE``, a
compensator setting (``settings.k=0.5``); VALUE is read as JSON (numbers, true/false, lists) and
otherwise taken as a string. Logs of a crashed server (no footer) are read up to the torn tail.
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

from ffcomp.service.compensator import Compensator
from ffcomp.service.errors import ConfigError
from ffcomp.service.rebuild import Rebuilder, RobotRebuild
from ffcomp.service.recording.reader import LogSet
from ffcomp.service.snapshots import SnapshotStore

REPLAY_KINDS = frozenset({"sample", "event"})


@dataclass
class ReplayResult:
    robots: dict[str, RobotRebuild]
    logs: LogSet
    counterfactual: bool

    def models(self) -> dict[str, Compensator]:
        return {rid: rb.comp for rid, rb in self.robots.items() if rb.comp is not None}


def replay(
    paths: Iterable[str | Path],
    *,
    robots: set[str] | None = None,
    learner: str | None = None,
    params: dict[str, Any] | None = None,
    settings: dict[str, Any] | None = None,
    start: dict[str, tuple[Compensator, int, int]] | None = None,
) -> ReplayResult:
    """Rebuild the models from ``paths`` (files or directories, in order)."""
    logs = LogSet.of(paths)
    rb = Rebuilder(robots=robots, learner=learner, params=params, settings=settings, start=start)
    for rec in logs.records(kinds=REPLAY_KINDS):
        rb.feed(rec)
    return ReplayResult(rb.finish(), logs, rb.counterfactual)


# ----------------------------------------------------------------------------------- report
def _fmt(v: list[float]) -> str:
    return "[" + ", ".join(f"{x:.4f}" for x in v) + "]" if v else "-"


def robot_report(rb: RobotRebuild) -> dict[str, Any]:
    comp = rb.comp
    out: dict[str, Any] = {
        "robot": rb.robot,
        "class": rb.robot_class,
        "learner": comp.learner.name if comp else None,
        "params": comp.learner.params if comp else None,
        "settings": comp.settings.to_dict() if comp else None,
        "start_n": rb.start_n,
        "last_n": rb.n,
        "samples_replayed": rb.applied,
        "samples_stale": rb.stale,
        "samples_missing": rb.missing,
        "samples_unusable": rb.unusable,
        "exact": rb.exact,
        "error_rms_uncompensated": rb.before.rms(),
        "error_rms_live": rb.live.rms(),
        "error_rms_replayed": rb.after.rms(),
        "late_error_rms_uncompensated": rb.before.rms_late(),
        "late_error_rms_live": rb.live.rms_late(),
        "late_error_rms_replayed": rb.after.rms_late(),
        "model": _jsonable(comp.summary()) if comp else None,
        "notes": rb.notes,
    }
    return out


def _jsonable(x: Any) -> Any:
    return json.loads(json.dumps(x, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))


def report(result: ReplayResult) -> dict[str, Any]:
    return {
        "mode": "counterfactual" if result.counterfactual else "recorded",
        "files": [r.as_dict() for r in result.logs.reports],
        "recovered_messages": sum(r.messages for r in result.logs.reports),
        "unclean_files": [r.path for r in result.logs.reports if not r.clean],
        "robots": {rid: robot_report(rb) for rid, rb in sorted(result.robots.items())},
    }


def table(rep: dict[str, Any]) -> str:
    after = "replayed" if rep["mode"] == "counterfactual" else "live (=replay)"
    recorded = rep["mode"] == "recorded"
    lines = [
        f"{'robot':<12} {'learner':<7} {'samples':>8}  {'RMS error per axis: uncompensated':<36} {'live':<30} {after}"
        + ("   rebuild" if recorded else ""),
    ]
    for r in rep["robots"].values():
        lines.append(
            f"{r['robot']:<12} {r['learner'] or '-':<7} {r['samples_replayed']:>8}  "
            f"{_fmt(r['error_rms_uncompensated']):<36} {_fmt(r['error_rms_live']):<30} {_fmt(r['error_rms_replayed']):<30}"
            + (("   exact" if r["exact"] else "   INEXACT (see notes)") if recorded else "")
        )
        for note in r["notes"]:
            lines.append(f"{'':12} note: {note}")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------- CLI
def parse_sets(items: list[str]) -> tuple[dict[str, Any], dict[str, Any]]:
    """--set KEY=VALUE items → (learner params, compensator settings)."""
    params: dict[str, Any] = {}
    settings: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"--set wants KEY=VALUE, got {item!r}")
        try:
            value = json.loads(raw)
        except ValueError:
            value = raw
        if key.startswith("settings."):
            settings[key.removeprefix("settings.")] = value
        else:
            params[key] = value
    return params, settings


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="ffcomp replay", description=__doc__.split("\n\n")[1],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("logs", nargs="+", metavar="LOG", help="MCAP files or directories of them, oldest first")
    ap.add_argument("--robot", action="append", metavar="ID", help="only this robot (repeatable)")
    ap.add_argument("--learner", metavar="NAME", help="replay with this learner (lwpr, rls, sogp) instead of the recorded one")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a learner parameter or settings.KEY")
    ap.add_argument("--snapshots", metavar="DIR", help="start each robot from its snapshot in DIR (recorded mode only)")
    ap.add_argument("--json", metavar="FILE", help="also write the report as JSON")
    args = ap.parse_args(argv)
    try:
        params, settings = parse_sets(args.set)
        start = None
        if args.snapshots:
            if args.learner or params or settings:
                raise ConfigError("--snapshots cannot be combined with --learner/--set (the snapshot is the recorded learner)")
            snaps, bad = SnapshotStore(args.snapshots).load_all()
            for path, why in bad.items():
                print(f"ffcomp replay: skipping snapshot {path}: {why}", file=sys.stderr)
            start = {rid: (s.compensator(), s.n, s.taken_ns) for rid, s in snaps.items()}
        result = replay(args.logs, robots=set(args.robot) if args.robot else None, learner=args.learner,
                        params=params, settings=settings, start=start)
    except (ConfigError, FileNotFoundError) as exc:
        print(f"ffcomp replay: {exc}", file=sys.stderr)
        return 2
    rep = report(result)
    print(result.logs.recovered_text())
    print(table(rep))
    if not rep["robots"]:
        print("ffcomp replay: no robot samples found in the log(s)", file=sys.stderr)
    if args.json:
        Path(args.json).write_text(json.dumps(rep, indent=2) + "\n")
    return 0 if rep["robots"] else 1
