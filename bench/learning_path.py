"""The learning worker's CPU per learned sample, in-process, at the SSL load, by how long it gathers.

    python -m ffcomp.bench.learning_path [--seconds 10] [--gather 0 0.02 0.05 0.1] [--warmup 3] [--json FILE]

No Zenoh and no recorder: ``robots`` robots of the bench fleet (``ffcomp bench service``'s class,
the ssl_omni preset) predict and observe at ``hz`` in real time on this thread, as the server's
callbacks would, and every ``gather`` seconds the learning worker (service/worker.py) takes what
has queued: pairing, learning, publications (0: every tick, as the server's worker does while it
keeps up; it does not gather, see docs/measurements.md). Its thread CPU per learned sample is reported per
gathering interval, with the parts (learn, pairing, publication) timed around their calls. The
first ``warmup`` seconds are not counted. Paced in real time on purpose: between batches the
thread sleeps, as the server's worker does, and what a batch costs then depends on it.
"""
from __future__ import annotations

import argparse
import functools
import sys
import time
from typing import Any, Callable

from ffcomp.bench.service import BENCH_FLEET_TOML, MIN_SAMPLES, TAU, BenchPlant, write_json
from ffcomp.service.compensator import Compensator
from ffcomp.service.config import parse_fleet
from ffcomp.service.pairer import Pairer
from ffcomp.service.robot import RobotSlot
from ffcomp.service.worker import LearningWorker

PARTS: dict[str, tuple[type, str]] = {"learn": (Compensator, "learn"), "pair_observe": (Pairer, "observe"),
                                      "pair_command": (Pairer, "command"), "publish": (RobotSlot, "publish")}


def _timed(spent: dict[str, float], on: list[bool]) -> Callable[[], None]:
    """Wrap each part's method with a thread-CPU accumulator; returns the function that unwraps them."""
    originals = []
    for name, (owner, attr) in PARTS.items():
        f = getattr(owner, attr)
        originals.append((owner, attr, f))

        def timed(*a: Any, _f: Callable = f, _name: str = name, **k: Any) -> Any:
            t0 = time.thread_time()
            try:
                return _f(*a, **k)
            finally:
                if on[0]:
                    spent[_name] += time.thread_time() - t0
        setattr(owner, attr, functools.wraps(f)(timed))

    def undo() -> None:
        for owner, attr, f in originals:
            setattr(owner, attr, f)
    return undo


def run(gather: float, seconds: float, robots: int = 11, hz: float = 100.0, warmup: float = 3.0) -> dict[str, Any]:
    cls = parse_fleet(BENCH_FLEET_TOML.format(tau=TAU, min_samples=MIN_SAMPLES)).class_for("b00")
    slots = [RobotSlot(f"b{i:02d}", cls) for i in range(robots)]
    worker = LearningWorker(capacity=10_000, publish_interval=0.05, summary_interval=1.0, slots=lambda: slots,
                            publish_budget=1000.0, summary_budget=200.0)
    plants = [BenchPlant(i, hz) for i in range(robots)]  # the service bench's robots
    spent = {name: 0.0 for name in PARTS}
    on = [False]
    undo = _timed(spent, on)
    cpu, counted_from, tick, next_batch = 0.0, None, 0, 0.0
    start = time.monotonic()
    try:
        while (now := time.monotonic() - start) < warmup + seconds:
            t = tick / hz
            for plant, slot in zip(plants, slots):
                state = slot.state_from({"v_des": plant.v_des(t), "t": t, "seq": tick})
                dv, v_cmd, _ = slot.published.comp.predict_lists(state)
                worker.push_command(slot, (t, tick, state, tuple(dv)))
                plant.commanded(t, v_cmd, tick)
                due = plant.measurement_due()  # the command sent τ ago comes back, disturbed
                if due is not None:
                    worker.push_observe(slot, {"v_meas": due[1], "t": due[0]})
            if counted_from is None and now >= warmup:
                counted_from, on[0] = sum(s.n for s in slots), True
            if now >= next_batch:
                next_batch = now + gather
                c0 = time.thread_time()
                while worker.queued():
                    touched = worker._batch()
                    for slot in worker.publications.due(touched, time.monotonic()):
                        slot.publish()
                if on[0]:
                    cpu += time.thread_time() - c0
            tick += 1
            pause = start + tick / hz - time.monotonic()
            if pause > 0:
                time.sleep(pause)
    finally:
        undo()
    learned = sum(s.n for s in slots) - (counted_from or 0)
    per = lambda x: round(1e6 * x / max(1, learned), 1)  # noqa: E731
    return {"gather_s": gather, "learned": learned, "worker_cpu_us_per_sample": per(cpu),
            "parts_us_per_sample": {k: per(v) for k, v in spent.items()},
            "publications": sum(s._version for s in slots)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m ffcomp.bench.learning_path", description=__doc__.split("\n")[0])
    p.add_argument("--seconds", type=float, default=10.0, help="counted seconds per gathering interval")
    p.add_argument("--gather", type=float, nargs="+", default=[0.0, 0.02, 0.05, 0.1])
    p.add_argument("--robots", type=int, default=11)
    p.add_argument("--hz", type=float, default=100.0)
    p.add_argument("--warmup", type=float, default=3.0, help="seconds before counting (models grow, kernels warm)")
    p.add_argument("--json", metavar="FILE")
    args = p.parse_args(argv)
    rows = [run(g, args.seconds, args.robots, args.hz, args.warmup) for g in args.gather]
    print(f"learning worker, {args.robots} robots x {args.hz:g} Hz, in-process (us of thread CPU per learned sample)")
    print(f"  {'gather (s)':>10} {'worker':>8} " + " ".join(f"{k:>13}" for k in PARTS) + f" {'learned':>8}")
    for r in rows:
        print(f"  {r['gather_s']:>10g} {r['worker_cpu_us_per_sample']:>8.1f} "
              + " ".join(f"{r['parts_us_per_sample'][k]:>13.1f}" for k in PARTS) + f" {r['learned']:>8d}")
    write_json(args.json, {"robots": args.robots, "hz": args.hz, "seconds": args.seconds, "runs": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
