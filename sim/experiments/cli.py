"""`ffcomp experiment NAME [--quick] [--via-server] [--out DIR] [--seed N] [--page FILE]`."""
from __future__ import annotations

import argparse
import dataclasses
import shutil
import sys
import time
from pathlib import Path

from ffcomp.sim.experiments import drift, malfunction, ramp, signal, timing, tracking
from ffcomp.sim.experiments.common import Options, write_json

NAMES = ("tracking", "timing", "malfunction", "ramp", "drift", "signal", "all")


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="ffcomp experiment", description="Reproduce the paper's experiments in simulation.")
    ap.add_argument("name", choices=NAMES, help="which experiment (all = every one, plus the results page)")
    ap.add_argument("--quick", action="store_true", help="fewer trajectories and iterations (well under a minute)")
    ap.add_argument("--via-server", action="store_true",
                    help="run the AI side through the real client against a real server process")
    ap.add_argument("--out", type=Path, default=None, help="output folder (default out/experiments/NAME)")
    ap.add_argument("--seed", type=int, default=0, help="seed of every random stream (default 0)")
    ap.add_argument("--page", type=Path, default=None,
                    help="with `all`: also write the results page here (e.g. docs/results.md)")
    return ap


def main(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    out = args.out or Path("out/experiments") / args.name
    backend = None
    if args.via_server:
        from ffcomp.sim.remote import ServerBackend  # imports the client only when asked

        backend = ServerBackend(log_dir=out / "server")
    opts = Options(quick=args.quick, seed=args.seed, out=out)
    if backend is not None:
        opts.backend = backend
    t0 = time.monotonic()
    try:
        files, summary = run_named(args.name, opts, page=args.page)
    finally:
        opts.backend.close()
    elapsed = time.monotonic() - t0
    print(summary)
    print(f"\n{args.name}: {elapsed:.1f} s ({'quick, ' if args.quick else ''}{opts.backend.name}); wrote {len(files)} files to {out}/")
    for f in files:
        print(f"  {f}")
    return 0


def run_named(name: str, opts: Options, page: Path | None = None) -> tuple[list[Path], str]:
    out = opts.out
    if name == "tracking":
        res = tracking.run(opts)
        return tracking.write(res, out), tracking.markdown(res)
    if name == "timing":
        res = timing.run(opts)
        return timing.write(res, out), timing.markdown(res)
    if name == "malfunction":
        res = malfunction.run(opts)
        return malfunction.write(res, out), malfunction.markdown(res)
    if name == "ramp":
        res = ramp.run(opts)
        return ramp.write(res, out), ramp.markdown(res)
    if name == "drift":
        res = drift.run(opts)
        return drift.write(res, out), drift.markdown(res)
    if name == "signal":  # issue 14, in-process only (the timeout and the delay are the simulated link's)
        res = signal.run(opts)
        return signal.write(res, out), signal.markdown(res)
    return run_all(opts, page)


def run_all(opts: Options, page: Path | None) -> tuple[list[Path], str]:
    from ffcomp.sim.experiments import results_page

    out = opts.out
    runtimes: dict[str, float] = {}
    files: list[Path] = []
    t = time.monotonic()
    tr = tracking.run(opts)
    files += tracking.write(tr, out)
    # claim 1 and the LWPR target are judged on three seeds (the learners and the baseline only)
    extra = [] if opts.quick else [
        tracking.run(dataclasses.replace(opts, seed=opts.seed + i), controllers=["none", "lwpr", "sogp"])
        for i in (1, 2)]
    if extra:
        files.append(write_json(out / "tracking_seeds.json", {"seeds": [x["seed"] for x in extra],
                                                                "results": [x["results"] for x in extra],
                                                                "targets": [x["targets"] for x in extra]}))
    runtimes["tracking"] = time.monotonic() - t
    t = time.monotonic()
    tm = timing.run(opts, tracking_result=tr)  # Table 1 timed the same runs
    runtimes["timing"] = time.monotonic() - t
    files += timing.write(tm, out)
    t = time.monotonic()
    mf = malfunction.run(opts)
    runtimes["malfunction"] = time.monotonic() - t
    files += malfunction.write(mf, out)
    t = time.monotonic()
    rp = ramp.run(opts)
    runtimes["ramp"] = time.monotonic() - t
    files += ramp.write(rp, out)
    t = time.monotonic()
    dr = drift.run(opts)
    runtimes["drift"] = time.monotonic() - t
    files += drift.write(dr, out)
    t = time.monotonic()
    sg = signal.run(opts)
    runtimes["signal"] = time.monotonic() - t
    files += signal.write(sg, out)
    text = results_page.render(tr, tm, mf, rp, runtimes, opts, extra_seeds=extra, dr=dr, learning_signal=sg)
    (out / "results.md").write_text(text)
    files.append(out / "results.md")
    files.append(write_json(out / "all.json", {"runtimes_s": runtimes, "quick": opts.quick, "seed": opts.seed,
                                                "backend": opts.backend.name}))
    if page is not None:
        # the page travels with its plots: copy them next to it (docs/results.md → docs/results/*.png)
        img_dir = page.parent / page.stem
        img_dir.mkdir(parents=True, exist_ok=True)
        for png in sorted(out.glob("*.png")):
            shutil.copyfile(png, img_dir / png.name)
            files.append(img_dir / png.name)
        page.write_text(results_page.render(tr, tm, mf, rp, runtimes, opts, image_dir=page.stem, extra_seeds=extra,
                                            dr=dr, learning_signal=sg))
        files.append(page)
    return files, text


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
