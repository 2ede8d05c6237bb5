"""Shared plumbing of the experiments: options, seeds, iterating a run, writing JSON/markdown/PNG."""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from ffcomp.sim.loop import IterationLog, run_iteration
from ffcomp.sim.progress import Progress
from ffcomp.sim.setups import Backend, Run, seed_sequence

EXPERIMENT_IDS = {"tracking": 1, "timing": 2, "malfunction": 3, "ramp": 4, "demo": 5}


@dataclass
class Options:
    quick: bool = False
    seed: int = 0
    out: Path = Path("out/experiments")
    backend: Backend = field(default_factory=Backend)


def seed_for(seed: int, experiment: str, *keys: int) -> np.random.SeedSequence:
    """Independent, reproducible streams per (seed, experiment, case); an experiment that is not
    registered here (a new scenario) gets its stream from its name."""
    if experiment not in EXPERIMENT_IDS:
        return seed_sequence(seed, experiment, *keys)
    return np.random.SeedSequence([seed, EXPERIMENT_IDS[experiment], *keys])


def drive(run: Run, learning: Sequence[bool], metrics: Callable[[IterationLog], dict], progress: Progress | None,
          note: str = "", keep: Iterable[int] = (), before: Callable[[int, Run], None] | None = None,
          ) -> tuple[list[dict], dict[int, IterationLog]]:
    """Run len(learning) iterations; per iteration the metrics plus the compensation's stats."""
    rows: list[dict] = []
    kept: dict[int, IterationLog] = {}
    keep = set(keep)
    t0 = 0.0
    try:
        for i, learn in enumerate(learning):
            if before is not None:
                before(i, run)
            log = run_iteration(run.robot, run.driver, run.comp, t0, learning=learn)
            t0 = float(log.t[-1]) + 1.0
            row = {"iteration": i + 1, "learning": learn, **metrics(log)}
            if log.stats:
                row["stats"] = log.stats
            rows.append(row)
            if i + 1 in keep:
                kept[i + 1] = log
            if progress is not None:
                progress.step(f"{note} it{i + 1}")
    finally:
        run.comp.close()
    return rows, kept


NO_HARM_RATIO = 1.05


def no_harm(cases: dict[str, dict[str, list[list[dict]]]], baseline: str = "none", key: str = "vel_rmse",
            exempt: Callable[[str, str, int], bool] | None = None) -> dict:
    """Is every learner, on every case, seed, iteration and axis, within NO_HARM_RATIO of the
    uncompensated robot's error in the same iteration (same seed)?

    ``cases``: case → controller → per seed the iteration rows (each with ``key``: RMSE per axis).
    Only the learners are judged (not the baselines). ``exempt(case, controller, iteration)`` may
    excuse an iteration (e.g. the first after an abrupt failure); exempt ones are listed."""
    exempted, n = [], 0
    per_learner: dict[str, tuple[float, str]] = {}  # its own worst: which learners ever harm
    for case, by in cases.items():
        if baseline not in by:
            continue
        for ctrl, seeds in by.items():
            if ctrl in ("none", "pd"):
                continue
            for s, rows in enumerate(seeds):
                for i, row in enumerate(rows):
                    base = by[baseline][s][i][key]
                    for axis, (v, b) in enumerate(zip(row[key], base)):
                        ratio = v / b if b > 0 else (1.0 if v == 0 else float("inf"))
                        if ratio != ratio:  # a NaN error (the learner blew up) is harm, not a pass
                            ratio = float("inf")
                        if exempt is not None and exempt(case, ctrl, i + 1):
                            if ratio > NO_HARM_RATIO:
                                exempted.append(f"{case}.{ctrl}.seed{s}.it{i + 1}.axis{axis}: {ratio:.3f}")
                            continue
                        n += 1
                        if ctrl not in per_learner or ratio > per_learner[ctrl][0]:
                            per_learner[ctrl] = (ratio, f"{case}.{ctrl}.seed{s}.it{i + 1}.axis{axis}")
    worst, where = max(per_learner.values(), key=lambda w: w[0]) if per_learner else (0.0, None)
    return {"met": n > 0 and worst <= NO_HARM_RATIO, "worst_ratio": worst, "where": where, "bound": NO_HARM_RATIO,
            "checked": n, "exempted_over_bound": exempted,
            "by_learner": {c: {"met": r <= NO_HARM_RATIO, "worst_ratio": r, "where": at}
                           for c, (r, at) in per_learner.items()}}


def write_json(path: Path, data: Any) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=1, default=_jsonable) + "\n")
    return path


def _jsonable(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")


def fmt(v: Any, digits: int = 3) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        return f"{v:.{digits}f}"
    return str(v)


def md_table(header: Sequence[str], rows: Iterable[Sequence[Any]], digits: int = 3) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    for r in rows:
        lines.append("| " + " | ".join(fmt(c, digits) for c in r) + " |")
    return "\n".join(lines)


def reduction(before: float, after: float) -> float:
    """Relative reduction in %, positive = better."""
    return 100.0 * (1.0 - after / before) if before > 0 else float("nan")


def subsample(a: np.ndarray, every: int) -> list:
    return np.round(a[::every], 4).tolist()


def pyplot():
    """matplotlib with the file-only backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
