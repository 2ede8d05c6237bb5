"""`ffcomp demo`: a server with the embedded default plus a simulated SSL fleet, end to end.

Starts ``ffcomp serve`` (the shipped default fleet; on tcp/127.0.0.1:7447 when that port is free,
else on a free port), then drives several simulated SSL robots through it in lockstep at 100 Hz,
each with its own wheel disturbance and its own trajectory, with 100 ms between command and
measurement. Every robot's AI side is the real client (:mod:`ffcomp.clients.client`); the simulated AI
clock is the sender's clock. Prints per robot the velocity error of the first and the last
iteration, and leaves the server's MCAP log, a JSON summary and plots in the output folder.
"""
from __future__ import annotations

import argparse
import socket
import sys
import time
from pathlib import Path

import numpy as np

from ffcomp.clients.client import CompensationClient
from ffcomp.schemas.zconf import add_zenoh_args, zenoh_config
from ffcomp.sim.experiments.common import pyplot, seed_for, subsample, write_json
from ffcomp.sim.loop import IterationRunner, OmniDriver, RobotSide
from ffcomp.sim.metrics import omni_metrics
from ffcomp.sim.omni import TRACKING_DISTURBANCE, OmniDisturbance, OmniParams, OmniRobot
from ffcomp.sim.progress import Progress
from ffcomp.service.process import ServerNotReady, free_port
from ffcomp.sim.remote import ServerCompensation, start_server
from ffcomp.sim.setups import SSLLink
from ffcomp.sim.trajectories import circle, rounded_rectangle, star

DEFAULT_PORT = 7447

#: the fleet: robot id → (disturbance, trajectory factory); every robot is miscalibrated differently
FLEET = {
    "ssl-1": (TRACKING_DISTURBANCE, lambda: circle()),
    "ssl-2": (OmniDisturbance(wheel_gain=(1.05, 0.93, 1.0, 0.97), slip_x=0.8, slip_y_forward=0.92,
                              slip_y_backward=0.9, w_from_vy2=0.3), lambda: rounded_rectangle(laps=1)),
    "ssl-3": (OmniDisturbance(wheel_offset=(2.0, 1.5, -1.0, 0.0), slip_x=0.85, w_from_vxvy=0.4), lambda: star()),
    "ssl-4": (OmniDisturbance(blocked_wheel=1, blocked_weight=0.1, slip_x=0.9), lambda: circle(laps=1.5)),
}


def _port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="ffcomp demo", description=__doc__.split("\n\n")[0])
    ap.add_argument("--robots", type=int, default=len(FLEET), help=f"robots in the fleet, 1..{len(FLEET)} (default all)")
    ap.add_argument("--iterations", type=int, default=4, help="iterations per robot (default 4; the last one frozen)")
    ap.add_argument("--port", type=int, default=None,
                    help=f"server port on 127.0.0.1 (default {DEFAULT_PORT} if free, else any free port; 0 = any)")
    ap.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default out/demo)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="2 robots, 3 iterations (for tests)")
    add_zenoh_args(ap)  # with --connect: drive the server(s) reachable there instead of starting one
    return ap


def _drive_remote(args: argparse.Namespace, n_robots: int, iterations: int) -> int:
    """The fleet against a server that runs already (e.g. behind a router: --mode client --connect ...)."""
    try:
        conf = zenoh_config(args)
    except ValueError as exc:
        print(f"ffcomp demo: {exc}", file=sys.stderr)
        return 2
    t_start = time.monotonic()
    with CompensationClient(conf, timeout=2.0) as client:
        if not client.wait_for_server(timeout=60.0):
            print("ffcomp demo: no server answered within 60 s", file=sys.stderr)
            return 1
        # a server that runs already may hold real robots, and keeps its models across runs: this
        # run's robots get ids of their own (demo-<time>-ssl-1, ...), new models that learn
        prefix = f"demo-{int(time.time()) % 1_000_000:06d}-"
        print(f"ffcomp demo: driving the server(s) at {', '.join(args.connect) or args.zenoh_config} "
              f"as robots {prefix}ssl-1 ...", flush=True)
        results = _drive(client, list(FLEET)[:n_robots], iterations, args.seed, id_prefix=prefix)
        fleet = client.fleet()
    elapsed = time.monotonic() - t_start
    files = _write(results, fleet, args.out, elapsed)
    _report(results, iterations)
    print(f"\n{len(results)} robots, {iterations} iterations in {elapsed:.0f} s (remote server).")
    print("results and plots:")
    for f in files:
        print(f"  {f}")
    return 0


def main(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    n_robots, iterations = args.robots, args.iterations
    if args.quick:
        # two learning iterations: the first reaches min_samples (800) only near its end
        n_robots, iterations = min(n_robots, 2), min(iterations, 3)
    if not 1 <= n_robots <= len(FLEET) or iterations < 2:
        print(f"ffcomp demo: need 1..{len(FLEET)} robots and at least 2 iterations", file=sys.stderr)
        return 2
    if args.connect or args.zenoh_config:
        return _drive_remote(args, n_robots, iterations)
    port = args.port
    if port is None:
        port = DEFAULT_PORT if _port_free(DEFAULT_PORT) else free_port()
    elif port == 0:
        port = free_port()
    out: Path = args.out
    data = out / "server"
    t_start = time.monotonic()
    # the embedded default: no fleet file, the shipped presets; a fresh data folder, no restore
    extra = ["--no-restore"]
    old_logs = set(data.rglob("*.mcap")) if data.exists() else set()
    try:
        server = start_server(None, data, port=port, extra=extra)
    except ServerNotReady as exc:
        print(f"ffcomp demo: the server did not come up: {exc}", file=sys.stderr)
        return 1
    print(f"ffcomp demo: server on tcp/127.0.0.1:{port} (pid {server.pid}), log folder {data}/", flush=True)
    client = None
    try:
        client = CompensationClient(server.endpoint, timeout=2.0)
        if not client.wait_for_server(timeout=60.0):
            print(f"ffcomp demo: the client sees no server:\n{server.log_tail()}", file=sys.stderr)
            return 1
        results = _drive(client, list(FLEET)[:n_robots], iterations, args.seed)
        fleet = client.fleet()
    finally:
        if client is not None:
            client.close()
        rc = server.stop()
    elapsed = time.monotonic() - t_start
    files = _write(results, fleet, out, elapsed)
    _report(results, iterations)
    logs = sorted(str(p) for p in set(data.rglob("*.mcap")) - old_logs)  # this run's log only
    print(f"\n{len(results)} robots, {iterations} iterations in {elapsed:.0f} s; server exit code {rc}.")
    if logs:
        print("MCAP log (inspect: ffcomp log info FILE; export for Foxglove: ffcomp log export FILE OUT.mcap):")
        for p in logs:
            print(f"  {p}")
    else:
        print("no MCAP log was written (this server build records nothing)")
    print("results and plots:")
    for f in files:
        print(f"  {f}")
    return 0


def _drive(client: CompensationClient, ids: list[str], iterations: int, seed: int, id_prefix: str = "") -> dict:
    """The fleet's robots ``ids`` (FLEET keys) through ``client``; on the server each robot is
    ``id_prefix + id``."""
    link = SSLLink()
    runs = {}
    for i, rid in enumerate(ids):
        dist, make_traj = FLEET[rid]
        traj = make_traj()
        rng = np.random.default_rng(seed_for(seed, "demo", i))
        plant = OmniRobot(OmniParams(dt=traj.dt, disturbance=dist))
        robot = RobotSide(plant, traj.dt, round(link.cmd_delay / traj.dt), round(link.meas_delay / traj.dt), rng,
                          link.sigma_xy, link.sigma_theta)
        runs[rid] = {"robot": robot, "driver": OmniDriver(traj, link.tau),
                     "comp": ServerCompensation(client.robot(id_prefix + rid)),
                     "traj": traj, "rows": [], "paths": {}}
    n_ticks = max(r["traj"].n for r in runs.values()) + 60  # lockstep: everyone runs as long as the longest
    progress = Progress(iterations * n_ticks // 100, "demo")
    t0 = 0.0
    for it in range(iterations):
        learning = it < iterations - 1  # the last iteration is frozen: what the model has learned
        runners = {rid: IterationRunner(r["robot"], r["driver"], r["comp"], t0, learning=learning, n_ticks=n_ticks)
                   for rid, r in runs.items()}
        for k in range(n_ticks):
            for runner in runners.values():
                runner.step()
            if k % 100 == 99:
                progress.step(f"iteration {it + 1}")
        for rid, runner in runners.items():
            log = runner.finish()
            m = omni_metrics(log)
            runs[rid]["rows"].append({"iteration": it + 1, "learning": learning, **m, "stats": log.stats})
            if it in (0, iterations - 1):
                runs[rid]["paths"][it + 1] = {"x": subsample(log.pose[log.n_cmd:, 0], 5), "y": subsample(log.pose[log.n_cmd:, 1], 5)}
        t0 += n_ticks * 0.01 + 1.0
    progress.close()
    return {rid: {"trajectory": r["traj"].name, "disturbance": r["robot"].plant.disturbance.__dict__, "rows": r["rows"],
                  "paths": r["paths"], "reference": {"x": subsample(r["traj"].pos[:, 0], 5), "y": subsample(r["traj"].pos[:, 1], 5)}}
            for rid, r in runs.items()}


def _report(results: dict, iterations: int) -> None:
    print(f"\nvelocity error per robot (RMSE of true motion vs the command; iteration {iterations} with learning frozen):")
    print(f"  {'robot':<7} {'trajectory':<10} {'xy it1 (m/s)':>13} {f'xy it{iterations}':>10} {'cut':>5}   "
          f"{'ω it1 (rad/s)':>14} {f'ω it{iterations}':>9} {'cut':>5}   fallbacks")
    for rid, r in results.items():
        a, b = r["rows"][0], r["rows"][-1]
        cut_xy = 100 * (1 - b["vel_rmse_xy"] / a["vel_rmse_xy"])
        cut_w = 100 * (1 - b["vel_rmse"][2] / a["vel_rmse"][2])
        fb = sum(x["stats"].get("fallbacks", 0) for x in r["rows"])
        print(f"  {rid:<7} {r['trajectory']:<10} {a['vel_rmse_xy']:>13.3f} {b['vel_rmse_xy']:>10.3f} {cut_xy:>4.0f}%   "
              f"{a['vel_rmse'][2]:>14.3f} {b['vel_rmse'][2]:>9.3f} {cut_w:>4.0f}%   {fb}")


def _write(results: dict, fleet: list, out: Path, elapsed: float) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    files = [write_json(out / "demo.json", {"robots": results, "fleet_listing": fleet, "elapsed_s": elapsed})]
    plt = pyplot()
    ids = list(results)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    for rid in ids:
        rows = results[rid]["rows"]
        its = [r["iteration"] for r in rows]
        axes[0].plot(its, [r["vel_rmse_xy"] for r in rows], "o-", label=rid)
        axes[1].plot(its, [r["vel_rmse"][2] for r in rows], "o-", label=rid)
    axes[0].set_title("translational velocity RMSE (m/s)", fontsize=9)
    axes[1].set_title("rotational velocity RMSE (rad/s)", fontsize=9)
    for ax in axes:
        ax.set_xlabel("iteration (last: learning frozen)")
        ax.set_ylim(bottom=0)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    files.append(out / "demo_rmse.png")
    fig.savefig(files[-1], dpi=90)
    plt.close(fig)
    fig, axes = plt.subplots(1, len(ids), figsize=(3.2 * len(ids), 3.4), squeeze=False)
    for ax, rid in zip(axes[0], ids):
        r = results[rid]
        ax.plot(r["reference"]["x"], r["reference"]["y"], color="tab:green", lw=2, label="reference")
        for it, p in sorted(r["paths"].items()):
            ax.plot(p["x"], p["y"], lw=1, label=f"iteration {it}")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"{rid} ({r['trajectory']})", fontsize=9)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    files.append(out / "demo_paths.png")
    fig.savefig(files[-1], dpi=90)
    plt.close(fig)
    return files


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
