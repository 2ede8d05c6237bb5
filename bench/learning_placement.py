"""``ffcomp bench service --only learning``: the learning worker in the server's process or in its own.

The bare echo and servers with ``--learning thread``, ``--learning process`` and the latter with
``--background-nice 10`` run at once
and take the SSL load (11 robots × 100 Hz, learning on, recording on) in turn, per robot and
batched, in alternating (ABBA) segments, so that all of them meet the same machine noise. Per
variant and mode: the predict round trip's percentiles over every segment, the timeouts, and the
CPU per robot message of the serving process and (``--learning process``) of the learning process,
each on its own; then the server against the echo, as issue #18's targets put it.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

from ffcomp.bench import service as bs

VARIANTS: dict[str, list[str]] = {"thread": ["--learning", "thread"], "process": ["--learning", "process"],
                                  # the learning process niced as a whole (no lock shared with the predicts)
                                  "process_nice": ["--learning", "process", "--background-nice", "10"]}
P99_ABOVE_ECHO_US = 500.0  # the targets of issue #18, per mode
TIMEOUT_RATE_RATIO = 1.5
CPU_RATIO = 2.0


def run(fleet_file: Path, seconds: float, segments: int) -> dict[str, Any]:
    """``seconds`` of load per variant and mode, in ``segments`` alternating segments."""
    services: dict[str, bs.Service] = {"echo": bs.start_echo(), **bs.start_variants(fleet_file, VARIANTS)}
    clients: dict[str, Any] = {}
    names = list(services)
    runs: dict[tuple[str, bool], list[dict[str, Any]]] = {(n, b): [] for n in names for b in (True, False)}
    rtts: dict[tuple[str, bool], list[float]] = {key: [] for key in runs}
    try:
        for name, srv in services.items():
            clients[name] = bs.open_client(srv)
        for segment in range(segments):
            order = names if segment % 2 == 0 else names[::-1]
            for batch in (True, False):
                for name in order:
                    runs[name, batch].append(bs.fleet_load(
                        clients[name], services[name].pid, 11, 100, seconds / segments, case=f"learning:{name}",
                        counters=name != "echo", rtts_out=rtts[name, batch], batch=batch))
    finally:
        for c in clients.values():
            c.close()
        for srv in services.values():
            srv.stop()
    out: dict[str, Any] = {"robots": 11, "hz": 100, "seconds_each": seconds, "segments": segments, "order": "ABBA",
                           "variants": {"echo": "ffcomp.bench.service_echo", **VARIANTS}}
    for (name, batch), entries in runs.items():
        out[f"{name}_{'batch' if batch else 'per_robot'}"] = _summary(entries, rtts[name, batch])
    out["vs_echo"] = {f"{name}_{mode}": _against_echo(out[f"{name}_{mode}"], out[f"echo_{mode}"])
                      for name in VARIANTS for mode in ("batch", "per_robot")}
    return out


def _summary(entries: list[dict[str, Any]], rtts: list[float]) -> dict[str, Any]:
    msgs = sum(e["predicts"] + e["observes"] for e in entries)
    predicts = sum(e["predicts"] for e in entries)

    def per_msg(key: str) -> float | None:
        if any(e.get(key) is None for e in entries):
            return None
        return round(sum(e[key] * (e["predicts"] + e["observes"]) for e in entries) / max(1, msgs), 1)

    return {"predicts": predicts, "timeouts": sum(e["timeouts"] for e in entries),
            "timeout_rate": round(sum(e["timeouts"] for e in entries) / max(1, predicts), 5),
            **bs.percentiles_us(rtts),
            "segments_rtt_us_p99": [e["rtt_us_p99"] for e in entries],
            "server_cpu_us_per_msg": per_msg("server_cpu_us_per_msg"),
            "learning_cpu_us_per_msg": per_msg("learning_cpu_us_per_msg"),
            "learned": sum(e["learned"] for e in entries), "dropped": sum(e["dropped"] for e in entries)}


def _against_echo(server: dict[str, Any], echo: dict[str, Any]) -> dict[str, Any]:
    above = server["rtt_us_p99"] - echo["rtt_us_p99"]
    rate_ratio = server["timeout_rate"] / echo["timeout_rate"] if echo["timeout_rate"] else None
    cpu_ratio = round(server["server_cpu_us_per_msg"] / echo["server_cpu_us_per_msg"], 2)
    learning = server["learning_cpu_us_per_msg"]
    return {"p99_above_echo_us": round(above, 1),
            "timeout_rate_ratio": round(rate_ratio, 2) if rate_ratio is not None else None,
            "cpu_ratio_serving": cpu_ratio,
            "cpu_ratio_with_learning": (round((server["server_cpu_us_per_msg"] + learning) / echo["server_cpu_us_per_msg"], 2)
                                        if learning is not None else cpu_ratio),
            "targets": {"p99_within_0.5ms_of_echo": above <= P99_ABOVE_ECHO_US,
                        "timeout_rate_within_1.5x": (server["timeout_rate"] <= TIMEOUT_RATE_RATIO * echo["timeout_rate"]
                                                     if echo["timeout_rate"] else server["timeouts"] == 0),
                        "serving_cpu_within_2x": cpu_ratio <= CPU_RATIO}}


def print_report(res: dict[str, Any]) -> None:
    print(f"\nwhere learning runs: 11 x 100 Hz, {res['seconds_each']:g} s per variant and mode in "
          f"{res['segments']} alternating segments")
    print(f"{'variant':<20}{'p50 us':>9}{'p99 us':>9}{'timeouts':>10}{'of':>8}{'serving CPU':>13}{'learning CPU':>14}")
    for mode in ("batch", "per_robot"):
        for name in ("echo", *VARIANTS):
            r = res[f"{name}_{mode}"]
            print(f"{name + ' ' + mode:<20}{bs._fmt(r['rtt_us_p50']):>9}{bs._fmt(r['rtt_us_p99']):>9}{r['timeouts']:>10}"
                  f"{r['predicts']:>8}{bs._fmt(r['server_cpu_us_per_msg']):>13}{bs._fmt(r['learning_cpu_us_per_msg']):>14}")
    print("CPU in us per robot message; against the echo (issue #18: p99 <= +500 us, timeout rate <= 1.5x, "
          "serving CPU <= 2x):")
    for key, cmp in res["vs_echo"].items():
        met = ", ".join(f"{k} {'met' if v else 'MISSED'}" for k, v in cmp["targets"].items())
        print(f"  {key:<18} p99 {cmp['p99_above_echo_us']:+.0f} us, timeout rate {cmp['timeout_rate_ratio']}x, "
              f"CPU {cmp['cpu_ratio_serving']}x serving ({cmp['cpu_ratio_with_learning']}x with learning): {met}")
