"""`python -m ffcomp.bench.profile_service [--seconds S] [--mode batch|per_robot] [--gil] [--json FILE]`:
where the server spends its time at the SSL load (11 robots x 100 Hz), sampled by py-spy.

Starts ``ffcomp serve`` as ``ffcomp bench service`` does (recording on, the bench fleet), drives the
SSL load with the same client code, and records the server with ``py-spy record --format raw``
(py-spy from PyPI: ``pip install py-spy``; it needs ptrace permission on the server process). The
summary: samples per thread, the functions most often on top of the stack (self) and on the stack
at all (inclusive), and the server CPU per robot message of the profiled run. ``--gil`` samples only
the thread holding the GIL (py-spy's ``--gil``): what a predict waits behind.
"""
from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
import tempfile
from collections import Counter
from pathlib import Path
from typing import Any

from ffcomp.bench import service as bench

_FRAME = re.compile(r"^(?P<func>.*?) \((?P<file>[^()]*?)(?::\d+)?\)$")


def _frame_name(frame: str) -> str:
    """'func (path/to/file.py:123)' -> 'file.py:func' (lines merged)."""
    m = _FRAME.match(frame.strip())
    if not m:
        return frame.strip()
    return f"{Path(m['file']).name}:{m['func']}"


def summarise(raw: str, top: int = 18) -> dict[str, Any]:
    """Per-thread sample counts and the top self / inclusive functions from py-spy's raw
    (collapsed-stack) output, one 'frame;frame;... count' line per distinct stack."""
    threads: Counter[str] = Counter()
    self_: Counter[str] = Counter()
    inclusive: Counter[str] = Counter()
    total = 0
    for line in raw.splitlines():
        stack, _, count = line.rpartition(" ")
        if not stack or not count.isdigit():
            continue
        n = int(count)
        frames = stack.split(";")
        thread, frames = frames[0], frames[1:]
        total += n
        # 'thread (id): name' -> name (Zenoh's callback threads are 'Thread-N (pyo3-closure)')
        threads[thread.split(":", 1)[1].strip() if ":" in thread else re.sub(r"\s*\(.*\)$", "", thread)] += n
        names = [_frame_name(f) for f in frames]
        if names:
            self_[names[-1]] += n
        for name in set(names):
            inclusive[name] += n

    def share(c: Counter[str]) -> list[tuple[str, float]]:
        return [(k, round(100.0 * v / max(1, total), 1)) for k, v in c.most_common(top)]

    return {"samples": total, "threads_pct": share(threads), "self_pct": share(self_),
            "inclusive_pct": share(inclusive)}


def run(seconds: float, batch: bool, gil: bool, rate: int, raw_out: str | None = None,
        server_args: list[str] | None = None) -> dict[str, Any]:
    py_spy = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
    if not Path(py_spy).exists():
        raise SystemExit("profile_service: py-spy is not installed (pip install py-spy)")
    with tempfile.TemporaryDirectory(prefix="ffcomp-profile-") as tmp:
        fleet_file = bench.write_fleet_file(Path(tmp))
        srv = bench.start_server(fleet_file, server_args or ())
        client = None
        try:
            client = bench.open_client(srv)
            bench.fleet_load(client, srv.pid, 11, 100, 3.0, case="warm-up", batch=batch)
            out = Path(tmp) / "profile.txt"
            argv = [py_spy, "record", "--pid", str(srv.pid), "--duration", str(int(seconds)), "--rate", str(rate),
                    "--format", "raw", "--output", str(out), "--threads", "--nonblocking"]
            if gil:
                argv.append("--gil")
            spy = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            try:
                load = bench.fleet_load(client, srv.pid, 11, 100, seconds, case="profiled", batch=batch)
            finally:
                _, err = spy.communicate(timeout=seconds + 60)
            if spy.returncode != 0 or not out.exists():
                raise SystemExit(f"profile_service: py-spy failed ({spy.returncode}): {err.strip()[-400:]}")
            res = summarise(out.read_text())
            if raw_out:
                shutil.copyfile(out, raw_out)
        finally:
            if client is not None:
                client.close()
            srv.stop()
    res.update({"mode": "batch" if batch else "per_robot", "gil_only": gil, "seconds": seconds, "rate_hz": rate,
                "server_cpu_us_per_msg": load["server_cpu_us_per_msg"], "rtt_us_p99": load["rtt_us_p99"],
                "timeouts": load["timeouts"], "predicts": load["predicts"]})
    return res


def print_summary(res: dict[str, Any]) -> None:
    print(f"server at 11 x 100 Hz ({res['mode']}{', GIL holder only' if res['gil_only'] else ''}): "
          f"{res['samples']} samples, server CPU {res['server_cpu_us_per_msg']} us per robot message, "
          f"p99 {res['rtt_us_p99']:.0f} us, timeouts {res['timeouts']}/{res['predicts']}")
    for key, label in (("threads_pct", "thread"), ("self_pct", "self (top of stack)"),
                       ("inclusive_pct", "inclusive (anywhere on the stack)")):
        print(f"  {label}:")
        for name, pct in res[key]:
            print(f"    {pct:5.1f} %  {name}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m ffcomp.bench.profile_service", description=__doc__.split("\n")[0])
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--mode", choices=("batch", "per_robot"), default="batch")
    p.add_argument("--gil", action="store_true", help="sample only the thread that holds the GIL")
    p.add_argument("--rate", type=int, default=250, help="py-spy samples per second")
    p.add_argument("--json", metavar="FILE")
    p.add_argument("--server-arg", action="append", default=[], metavar="ARG",
                   help="extra argument for `ffcomp serve` (repeatable; e.g. --server-arg=--learning --server-arg=process)")
    p.add_argument("--raw", metavar="FILE", help="also keep py-spy's raw output (collapsed stacks, with lines)")
    args = p.parse_args(argv)
    res = run(args.seconds, args.mode == "batch", args.gil, args.rate, args.raw, args.server_arg)
    print_summary(res)
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
