"""`ffcomp log info LOG.mcap...` and `ffcomp log export LOG.mcap OUT.mcap`.

info: per file, whether it was closed cleanly (summary + footer) or ends in a torn tail, its time
span, robots, messages per channel, gaps (silences longer than ``--gap`` seconds on a channel,
missing MCAP sequence numbers, missing sample indices) and the recorder's own drop events.

export: a copy for Foxglove, which cannot decode msgpack: the same channels, log times and
sequence numbers, with JSON-encoded messages and the same JSON Schemas. Plot for example
``/robot/<id>/predict_request.v_des[0]``, ``/robot/<id>/predict_reply.v_cmd[0]``,
``/robot/<id>/observe.v_meas[0]`` and ``/robot/<id>/sample.delta_v[0]``.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

from ffcomp.service.errors import ConfigError
from ffcomp.service.recording.layout import log_files
from ffcomp.service.recording.reader import FileReport, read_file


def _iso(ns: int | None) -> str:
    if ns is None:
        return "-"
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(ns / 1e9)) + f".{(ns // 1_000_000) % 1000:03d}Z"


# ----------------------------------------------------------------------------------- info
def file_info(path: str | Path, gap_s: float = 1.0) -> dict[str, Any]:
    rep = FileReport(str(path))
    last_t: dict[str, int] = {}
    last_seq: dict[str, int] = {}
    last_n: dict[str, int] = {}
    gaps: dict[str, dict[str, Any]] = defaultdict(lambda: {"count": 0, "longest_s": 0.0})
    seq_missing: dict[str, int] = defaultdict(int)
    n_missing: dict[str, int] = defaultdict(int)
    robots: set[str] = set()
    drops: list[dict[str, Any]] = []
    gap_ns = int(gap_s * 1e9)
    for rec in read_file(path, rep):
        if rec.robot:
            robots.add(rec.robot)
        t0 = last_t.get(rec.topic)
        if t0 is not None and rec.log_time_ns - t0 > gap_ns:
            g = gaps[rec.topic]
            g["count"] += 1
            g["longest_s"] = max(g["longest_s"], (rec.log_time_ns - t0) / 1e9)
        last_t[rec.topic] = rec.log_time_ns
        s0 = last_seq.get(rec.topic)
        if s0 is not None and rec.sequence > s0 + 1:
            seq_missing[rec.topic] += rec.sequence - s0 - 1
        last_seq[rec.topic] = rec.sequence
        msg = rec.message
        if rec.kind == "sample" and isinstance(msg, dict) and isinstance(msg.get("n"), int):
            prev = last_n.get(rec.topic)
            if prev is not None and msg["n"] > prev + 1:
                n_missing[rec.robot or ""] += msg["n"] - prev - 1
            last_n[rec.topic] = msg["n"]
        elif rec.kind == "event" and rec.robot is None and isinstance(msg, dict) and msg.get("event") == "drop":
            drops.append(msg.get("detail") or {})
    span = (rep.last_ns - rep.first_ns) / 1e9 if rep.first_ns is not None else 0.0
    return {
        **rep.as_dict(),
        "metadata": rep.metadata,
        "start": _iso(rep.first_ns),
        "end": _iso(rep.last_ns),
        "duration_s": span,
        "robots": sorted(robots),
        "gaps": {k: {"count": v["count"], "longest_s": round(v["longest_s"], 3)} for k, v in sorted(gaps.items())},
        "gap_threshold_s": gap_s,
        "sequence_missing": dict(sorted(seq_missing.items())),
        "sample_index_missing": dict(sorted(n_missing.items())),
        "drop_events": drops,
    }


def info_text(info: dict[str, Any]) -> str:
    status = "closed cleanly" if info["clean"] else f"NOT closed cleanly: {info['error'] or 'no footer'} (complete chunks recovered)"
    lines = [
        f"{info['path']}  ({info['size']} bytes, {status})",
        f"  time    {info['start']} .. {info['end']}  ({info['duration_s']:.3f} s)",
        f"  robots  {', '.join(info['robots']) or '-'}",
        f"  messages {info['messages']}" + (f" ({info['undecodable']} undecodable)" if info["undecodable"] else ""),
    ]
    width = max((len(t) for t in info["per_topic"]), default=10)
    for topic, count in info["per_topic"].items():
        extra = []
        g = info["gaps"].get(topic)
        if g:
            extra.append(f"{g['count']} gap(s) > {info['gap_threshold_s']:g} s, longest {g['longest_s']:.3f} s")
        if topic in info["sequence_missing"]:
            extra.append(f"{info['sequence_missing'][topic]} sequence numbers missing")
        lines.append(f"    {topic:<{width}} {count:>9}" + (f"   {'; '.join(extra)}" if extra else ""))
    for robot, k in info["sample_index_missing"].items():
        lines.append(f"  robot {robot}: {k} sample indices missing (not recorded: see drop events)")
    for d in info["drop_events"]:
        if d.get("source") == "recorder":
            lines.append(f"  recorder dropped {d.get('dropped', '?')} message(s) (total {d.get('dropped_total', '?')}; "
                         f"last error: {d.get('last_error')})")
        else:
            lines.append(f"  server dropped {d.get('dropped', '?')} work item(s) (total {d.get('dropped_total', '?')})")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------- export
def export(src: str | Path, dst: str | Path) -> dict[str, Any]:
    """Write a JSON-encoded copy of ``src`` to ``dst``; returns counts (written, skipped)."""
    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise ConfigError("export would overwrite its input; choose another OUT file")
    rep = FileReport(str(src))
    written = skipped = 0
    channels: dict[str, int] = {}
    schema_ids: dict[str, int] = {}
    tmp = dst.with_name(f".{dst.name}.tmp")
    with open(tmp, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library="ffcomp-log-export")
        w.add_metadata("ffcomp-export", {"source": src.name, "message_encoding": "json"})
        for rec in read_file(src, rep):
            cid = channels.get(rec.topic)
            if cid is None:
                schema = rep.schemas.get(rec.topic)
                sid = 0
                if schema is not None:
                    title = str(schema.get("title") or rec.kind)
                    sid = schema_ids.get(title) or w.register_schema(
                        name=title, encoding="jsonschema", data=json.dumps(schema).encode()
                    )
                    schema_ids[title] = sid
                meta = {"kind": rec.kind, **({"robot": rec.robot} if rec.robot else {})}
                cid = channels[rec.topic] = w.register_channel(rec.topic, "json", sid, meta)
            try:
                data = json.dumps(rec.message, allow_nan=False, separators=(",", ":")).encode()
            except (TypeError, ValueError):  # bytes or NaN: not representable in JSON
                skipped += 1
                continue
            w.add_message(cid, log_time=rec.log_time_ns, data=data, publish_time=rec.log_time_ns, sequence=rec.sequence)
            written += 1
        w.finish()
    tmp.replace(dst)
    return {"source": str(src), "output": str(dst), "written": written, "skipped": skipped,
            "source_clean": rep.clean, "source_error": rep.error}


# ----------------------------------------------------------------------------------- CLI
def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="ffcomp log", description="inspect or convert ffcomp MCAP logs")
    sub = ap.add_subparsers(dest="cmd", required=True)
    pi = sub.add_parser("info", help="robots, time span, counts per channel, gaps, clean close")
    pi.add_argument("logs", nargs="+", metavar="LOG", help="MCAP files or directories")
    pi.add_argument("--gap", type=float, default=1.0, metavar="SECONDS", help="report silences longer than this (default 1)")
    pi.add_argument("--json", metavar="FILE", help="also write the report as JSON")
    pe = sub.add_parser("export", help="JSON-encoded copy for Foxglove")
    pe.add_argument("src", metavar="LOG.mcap")
    pe.add_argument("dst", metavar="OUT.mcap")
    args = ap.parse_args(argv)
    try:
        if args.cmd == "info":
            infos = [file_info(p, args.gap) for p in log_files(args.logs)]
            print("\n".join(info_text(i) for i in infos) if infos else "no .mcap files found")
            if args.json:
                Path(args.json).write_text(json.dumps(infos, indent=2) + "\n")
            return 0 if infos else 1
        res = export(args.src, args.dst)
    except (FileNotFoundError, ValueError) as exc:
        print(f"ffcomp log: {exc}", file=sys.stderr)
        return 2
    note = "" if res["source_clean"] else f" (source not closed cleanly: {res['source_error'] or 'no footer'})"
    print(f"exported {res['written']} messages to {res['output']}{note}" + (f"; {res['skipped']} not representable in JSON" if res["skipped"] else ""))
    return 0
