"""`python -m ffcomp.bench.gil_wait [--seconds S] [--json FILE]`: how long a predict waits for the
GIL behind learning and recording, in one process, without Zenoh.

The server's predict handler runs on a Zenoh thread and must take the GIL before it can start;
the learning worker (service/worker.py) and the recorder's writer thread hold it while they run
Python. Here the predict side is one thread that sleeps until each robot's next slot (11 robots
x 100 Hz, slots spread evenly) and then does what Server._predict does (state, the compensator's
predict, the reply's encoding, the command pushed to the worker, the observation of the command
tau earlier pushed too). *Lateness* is how late it resumes after a slot: the OS's wake-up delay
plus the wait for the GIL. Variants, each on fresh robots in the same run (ABAB segments):

* ``idle``: nothing else runs (no worker: the floor, the OS's own delay);
* ``learn_python``: the worker learns with the compensator's Python path;
* ``learn_compiled``: the worker learns with the compiled step (GIL released in the kernels);
* each of the learning variants with the MCAP recorder on (``+rec``).

Printed: lateness and predict time p50 / p99 / p99.9 per variant, and the worker's and the writer's
GIL-holding share as CPU per sample.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from ffcomp.schemas.codec import encode_predict_reply
from ffcomp.service.config import parse_fleet
from ffcomp.service.robot import RobotSlot
from ffcomp.service.worker import LearningWorker

FLEET = """\
[classes.ssl]
preset = "ssl_omni"
tau = 0.1
[classes.ssl.settings]
min_samples = 100
[robots]
default = "ssl"
"""
ROBOTS, HZ, TAU = 11, 100.0, 0.1
VARIANTS = ("idle", "learn_python", "learn_compiled", "learn_python+rec", "learn_compiled+rec")


def _slots(prefix: str, compiled: bool) -> list[RobotSlot]:
    cls = parse_fleet(FLEET).class_for("x")
    slots = [RobotSlot(f"{prefix}{i:02d}", cls) for i in range(ROBOTS)]
    if not compiled:
        for s in slots:
            s.working._steps = None
            s.publish()
    return slots


def run_variant(variant: str, seconds: float, tmp: Path, index: int) -> dict[str, Any]:
    """One segment of ``variant`` on fresh robots; lateness and predict time in µs."""
    learning = variant != "idle"
    slots = _slots(f"g{index}-", compiled="compiled" in variant)
    recorder = None
    if variant.endswith("+rec"):
        from ffcomp.service.recording.writer import McapRecorder

        recorder = McapRecorder(tmp / f"rec{index}")
    worker = LearningWorker(capacity=100_000, publish_interval=0.05, summary_interval=1.0, recorder=recorder,
                            slots=lambda: slots)
    if learning:
        worker.start()
    period = 1.0 / (HZ * ROBOTS)
    late, busy = [], []
    t_sender = 1000.0
    rng = np.random.default_rng(index)
    pending: list[list[tuple[float, list[float], list[float]]]] = [[] for _ in slots]
    cpu0 = time.process_time()
    start = time.perf_counter() + 0.05
    n_ticks = int(seconds * HZ * ROBOTS)
    for k in range(n_ticks):
        due = start + k * period
        while True:
            left = due - time.perf_counter()
            if left <= 0:
                break
            time.sleep(left)
        woke = time.perf_counter()
        i = k % ROBOTS
        slot = slots[i]
        t = t_sender + (k // ROBOTS) / HZ
        phase = 0.3 * i + t
        v = [0.8 * np.sin(phase), 0.6 * np.cos(phase), 1.5 * np.sin(0.5 * phase)]
        a = [0.8 * np.cos(phase), -0.6 * np.sin(phase), 0.75 * np.cos(0.5 * phase)]
        state = np.array(v + a, dtype=np.float64)
        pub = slot.published
        dv, v_cmd, comp = pub.comp.predict_lists(state)
        encode_predict_reply(k, t, dv, v_cmd, comp, pub.n, pub.model_size, pub.frozen)
        done = time.perf_counter()
        if learning:
            worker.push_command(slot, (t, k, state, tuple(dv)))
            pending[i].append((t, v_cmd, dv))
            if len(pending[i]) > TAU * HZ:  # the measurement of the command tau earlier
                t_cmd, vc, _ = pending[i].pop(0)
                v_meas = [1.1 * x + 0.03 + float(rng.normal(0.0, 0.01)) for x in vc]
                worker.push_observe(slot, {"t": t_cmd + TAU, "v_meas": v_meas})
        late.append(woke - due)
        busy.append(done - woke)
    cpu = time.process_time() - cpu0
    learned = sum(s.n for s in slots)
    if learning:
        worker.stop(10.0)
    if recorder is not None:
        writer_cpu = recorder.stats().get("writer_cpu_s")
        recorder.close()
    else:
        writer_cpu = None
    us = lambda a, q: round(float(np.percentile(np.asarray(a) * 1e6, q)), 1)  # noqa: E731
    return {"variant": variant, "predicts": n_ticks, "learned": learned,
            "late_us_p50": us(late, 50), "late_us_p99": us(late, 99), "late_us_p999": us(late, 99.9),
            "predict_us_p50": us(busy, 50), "predict_us_p99": us(busy, 99), "predict_us_p999": us(busy, 99.9),
            "process_cpu_us_per_predict": round(1e6 * cpu / n_ticks, 1),
            "writer_cpu_us_per_predict": round(1e6 * writer_cpu / n_ticks, 1) if writer_cpu is not None else None}


def run(seconds: float, rounds: int, variants: tuple[str, ...] = VARIANTS) -> dict[str, Any]:
    per: dict[str, list[dict[str, Any]]] = {v: [] for v in variants}
    with tempfile.TemporaryDirectory(prefix="ffcomp-gil-") as tmp:
        index = 0
        for r in range(rounds):
            order = variants if r % 2 == 0 else variants[::-1]
            for v in order:
                per[v].append(run_variant(v, seconds, Path(tmp), index))
                index += 1
    out = {}
    for v, runs in per.items():
        out[v] = {k: (round(float(np.median([r[k] for r in runs])), 1) if isinstance(runs[0][k], float) else runs[0][k])
                  for k in runs[0] if k != "variant"}
        out[v]["learned"] = sum(r["learned"] for r in runs)
    return {"seconds_per_segment": seconds, "rounds": rounds, "switch_interval_s": sys.getswitchinterval(),
            "variants": out}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m ffcomp.bench.gil_wait", description=__doc__.split("\n")[0])
    p.add_argument("--seconds", type=float, default=8.0, help="per segment")
    p.add_argument("--rounds", type=int, default=2, help="segments per variant (ABAB order)")
    p.add_argument("--switch-interval", type=float, default=0.0005,
                   help="sys.setswitchinterval, as `ffcomp serve` sets it (service/cli.py)")
    p.add_argument("--only", action="append", choices=VARIANTS, help="run only this variant (repeatable)")
    p.add_argument("--json", metavar="FILE")
    args = p.parse_args(argv)
    sys.setswitchinterval(args.switch_interval)
    res = run(args.seconds, args.rounds, tuple(args.only or VARIANTS))
    print(f"predict side at {ROBOTS} x {HZ:g} Hz in one process, switch interval {res['switch_interval_s'] * 1e3:g} ms; "
          "medians over segments; us")
    cols = ("late_us_p50", "late_us_p99", "late_us_p999", "predict_us_p50", "predict_us_p99", "predict_us_p999",
            "process_cpu_us_per_predict", "writer_cpu_us_per_predict", "learned")
    print(f"{'variant':<20}" + "".join(f"{c.replace('_us', '').replace('_per_predict', '/pred'):>16}" for c in cols))
    for v, r in res["variants"].items():
        print(f"{v:<20}" + "".join(f"{str(r[c]):>16}" for c in cols))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    threading.current_thread().name = "predict"
    sys.exit(main())
