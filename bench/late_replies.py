"""Where the time of each late predict went: the client's send and read times against the
server's own log (the recorder logs each batch predict, with its wall-clock time, once its reply
is out) and what the server reports it was doing (long GC pauses from its stats, snapshots and
the log), and how much CPU the machine's hypervisor took meanwhile.

Client and server run on one machine, so their wall clocks are the same clock: a late reply splits
into ``to_server`` (sent -> the server's reply out: transport in, waiting for the server's threads,
the handler) and ``back`` (reply out -> the client has read it: transport back, waiting for the
client's threads)."""
from __future__ import annotations

import statistics
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

NEAR_NS = 50_000_000  # an event this close to a late reply's span counts as coinciding with it


@dataclass(frozen=True)
class Sent:
    """One batch predict as the client saw it."""

    t: float  # the robots' stamp (the request's t, identical for the batch)
    send_ns: int  # time.time_ns() just before the query went out
    rtt_s: float  # until the reply was read (the bench's wait window if it never came)
    late: int  # robots of the batch whose reply came after the deadline


def server_times(log_dirs: Iterable[Path]) -> tuple[dict[float, int], list[tuple[int, str]]]:
    """From the server's logs: the stamp t of each batch predict -> its log time, and the server's
    events (log time, name)."""
    from ffcomp.service.recording.reader import LogSet

    done: dict[float, int] = {}
    events: list[tuple[int, str]] = []
    for rec in LogSet.of(list(log_dirs)).records(kinds={"predict_batch_request", "event"}):
        if rec.kind == "predict_batch_request":
            requests = rec.message.get("requests") or {}
            for item in requests.values():
                done.setdefault(float(item["t"]), rec.log_time_ns)
                break
        elif isinstance(rec.message, dict):
            events.append((rec.log_time_ns, str(rec.message.get("event"))))
    return done, sorted(events)


def _near(spans: list[tuple[int, int]], a: int, b: int) -> bool:
    return any(s - NEAR_NS <= b and a <= e + NEAR_NS for s, e in spans)


def explain(sent: list[Sent], deadline_s: float, log_dirs: Iterable[Path], gc_long: list[dict[str, Any]],
            steal_windows: list[dict[str, float]] | None = None) -> dict[str, Any]:
    """Late batches split into to_server/back, and how many coincide with a long GC pause or a
    snapshot pass of the server."""
    done, events = server_times(log_dirs)
    gc_spans = [(p["time_ns"], p["time_ns"] + 1000 * p["us"]) for p in gc_long]
    snap_times = sorted({t for t, name in events if name == "snapshot"})
    snapshot_spans = _bursts(snap_times)
    late = [s for s in sent if s.late]
    rows = []
    for s in late:
        end = s.send_ns + int(s.rtt_s * 1e9)
        d = done.get(s.t)
        rows.append({
            "to_server_us": None if d is None else round((d - s.send_ns) / 1e3, 1),
            "back_us": None if d is None else round((end - d) / 1e3, 1),
            "rtt_us": round(s.rtt_s * 1e6, 1), "robots_late": s.late,
            "gc": _near(gc_spans, s.send_ns, end), "snapshot": _near(snapshot_spans, s.send_ns, end),
        })
    matched = [r for r in rows if r["to_server_us"] is not None]
    budget_us = deadline_s * 1e6
    out: dict[str, Any] = {
        "batches": len(sent), "late_batches": len(late), "late_robot_replies": sum(s.late for s in late),
        "late_matched_in_log": len(matched),
        "late_mostly_to_server": sum(r["to_server_us"] > 0.5 * r["rtt_us"] for r in matched),
        "late_mostly_back": sum(r["back_us"] > 0.5 * r["rtt_us"] for r in matched),
        "late_to_server_over_deadline": sum(r["to_server_us"] > budget_us for r in matched),
        "late_with_gc_pause": sum(r["gc"] for r in rows),
        "late_near_snapshot": sum(r["snapshot"] for r in rows),
        "gc_long_pauses": len(gc_long), "gc_long_pause_max_us": max((p["us"] for p in gc_long), default=0),
        "snapshot_bursts": len(snapshot_spans),
        "snapshot_burst_ms": [round((e - s) / 1e6, 1) for s, e in snapshot_spans],
    }
    if matched:
        out["to_server_us_median_late"] = statistics.median(r["to_server_us"] for r in matched)
        out["back_us_median_late"] = statistics.median(r["back_us"] for r in matched)
    on_time = [(done[s.t] - s.send_ns) / 1e3 for s in sent if not s.late and s.t in done]
    if on_time:
        out["to_server_us_median_on_time"] = round(statistics.median(on_time), 1)
    # late batches by when they happened, per 10 s: clustered (an event) or spread (the machine)
    if sent:
        t0 = sent[0].send_ns
        per10: dict[int, int] = {}
        for s in late:
            k = (s.send_ns - t0) // 10_000_000_000
            per10[k] = per10.get(k, 0) + 1
        out["late_per_10s"] = [per10.get(k, 0) for k in range(int((sent[-1].send_ns - t0) // 10_000_000_000) + 1)]
    if steal_windows is not None:
        out["machine"] = steal_windows
    out["late"] = rows[:2000]
    return out


def _bursts(times: list[int], gap_ns: int = 1_000_000_000) -> list[tuple[int, int]]:
    """Snapshot events close together (one periodic pass over the robots) as (first, last) spans."""
    spans: list[tuple[int, int]] = []
    for t in times:
        if spans and t - spans[-1][1] <= gap_ns:
            spans[-1] = (spans[-1][0], t)
        else:
            spans.append((t, t))
    return spans


def cpu_times() -> dict[str, float]:
    """The machine's CPU time so far, s: total, steal (taken by the hypervisor), idle (/proc/stat)."""
    import os

    fields = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    tick = os.sysconf("SC_CLK_TCK")
    return {"total": sum(fields[:8]) / tick, "idle": (fields[3] + fields[4]) / tick, "steal": fields[7] / tick}
