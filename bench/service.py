"""`ffcomp bench service [--quick] [--json FILE] [--server-arg ARG ...]`: the service over Zenoh, measured.

In ONE run, two processes on loopback with the same transport settings (peer, tcp, no scouting):
a bare echo queryable (bench.service_echo: decode + zero-compensation reply) and the real
`ffcomp serve`. Both are driven by the same client code (clients.CompensationClient):

1. single robot: interleaved rounds of one echo predict and one server predict (each server predict
   followed by an observe, so the server learns while it answers; the model is trained beyond
   min_samples first, so predict runs LWPR). Rounds paced at 1 kHz. p50/p90/p99 of the round trip.
2. fleet load N robots x rate Hz: ONE thread sends every robot's predict without waiting
   (PendingPredict), reads the replies, then publishes every robot's observation of the command
   issued τ earlier (plant: v_meas = v_cmd + a constant disturbance; stamped t_cmd + τ so the
   server pairs it exactly). Achieved rate, timeouts, p50/p99, server CPU per message (/proc/<pid>/stat).
3. the SSL case: 11 robots x 100 Hz for 60 s (quick: 2 s), LWPR learning.
4. a search for the highest fleet load held at p99 <= 5 ms.

Honest accounting: a reply is awaited for up to ``WINDOW`` (50 ms) only so that its real latency can
be reported; any reply later than the client's default timeout (``DEADLINE``, 5 ms) counts as a
timeout, as a control loop would have fallen back. A reply that never comes enters the
percentiles as WINDOW (a lower bound). A round trip is measured until the client *read* the
reply; with many robots in flight that includes waiting for earlier robots' replies (the time an
AI would get it). The load loop never bursts to catch up: missed ticks are skipped, which shows in
``achieved_hz``.

Extension point: :func:`fleet_case` starts its own server with extra ``ffcomp serve`` arguments
and runs one fleet load, so the same measurement can be repeated e.g. with recording on and off.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ffcomp.service.process import SERVE, ServerProcess, free_port

REPO = Path(__file__).resolve().parents[1]

DEADLINE = 0.005  # s: the client's default timeout; a later reply is a timeout
WINDOW = 0.050  # s: how long a reply is awaited to learn its real latency
TAU = 0.1  # s: command -> measurement delay of the bench robots (the ssl_omni preset's)
PREFIX_SERVER = "ffcomp-bench"
PREFIX_ECHO = "ffcomp-echo"
P99_LIMIT_US = 5000.0
SSL_P99_LIMIT_US = 2000.0
SINGLE_P99_LIMIT_US = 1000.0
SINGLE_RATIO_LIMIT = 1.5

SEARCH_ROBOTS = (1, 4, 8, 11, 16)
SEARCH_HZ = (100, 250, 500, 1000)
QUICK_SEARCH_ROBOTS = (1, 4)
QUICK_SEARCH_HZ = (100, 500)

# SSL-like class from the shipped preset, learning LWPR; few min_samples so that predict
# compensates (runs the model) early in every case.
BENCH_FLEET_TOML = """\
[classes.ssl]
preset = "ssl_omni"
tau = {tau}
[classes.ssl.settings]
min_samples = {min_samples}

[robots]
default = "ssl"
"""
MIN_SAMPLES = 100


# --------------------------------------------------------------------------- machine
def machine_note() -> dict[str, Any]:
    note: dict[str, Any] = {"cpus": os.cpu_count(), "python": sys.version.split()[0]}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                note["cpu_model"] = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        note["loadavg"] = [float(x) for x in Path("/proc/loadavg").read_text().split()[:3]]
    except (OSError, ValueError):
        pass
    try:
        note["pressure_cpu"] = Path("/proc/pressure/cpu").read_text().strip().splitlines()
    except OSError:
        pass
    try:
        from importlib.metadata import version

        note["zenoh"] = version("eclipse-zenoh")
    except Exception:  # not installed as a distribution: the note just lacks it
        pass
    return note


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of process ``pid`` (all its threads), from /proc/<pid>/stat."""
    raw = Path(f"/proc/{pid}/stat").read_text()
    fields = raw[raw.rindex(")") + 2:].split()  # after "pid (comm) "; comm may contain spaces
    utime, stime = int(fields[11]), int(fields[12])  # fields 14 and 15 of proc(5)
    return (utime + stime) / os.sysconf("SC_CLK_TCK")


# --------------------------------------------------------------------------- processes
class Contention:
    """``--contended``: a busy-loop process on the first CPU, and every echo, server and router the
    bench starts pinned to that CPU beside it; the bench's own clients on the other CPUs. Echo
    and server then meet the same competition for their CPU, as on a busy AI host."""

    def __init__(self) -> None:
        if shutil.which("taskset") is None:
            raise RuntimeError("--contended needs taskset (util-linux) to pin processes")
        self.original_cpus = os.sched_getaffinity(0)
        cpus = sorted(self.original_cpus)
        self.service_cpus = {cpus[0]}
        self.client_cpus = set(cpus[1:]) or {cpus[0]}
        self.proc = subprocess.Popen(self.pinned([sys.executable, "-c", "while True: pass"]), stdin=subprocess.DEVNULL)
        os.sched_setaffinity(0, self.client_cpus)

    def pinned(self, argv: list[str]) -> list[str]:
        """argv run by taskset on the service CPU: every thread of the process stays there."""
        return ["taskset", "-c", ",".join(map(str, sorted(self.service_cpus))), *argv]

    def describe(self) -> dict[str, Any]:
        return {"busy_loop_pid": self.proc.pid, "service_cpus": sorted(self.service_cpus),
                "client_cpus": sorted(self.client_cpus)}

    def stop(self) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGKILL)
            self.proc.wait(10)
        os.sched_setaffinity(0, self.original_cpus)


CONTENTION: Contention | None = None
"""set by run(contended=True) for the services started in that run"""


class Service(ServerProcess):
    """A server, echo or router subprocess of the bench (ffcomp.service.process), started at once on
    tcp/127.0.0.1:<port>, pinned beside the busy loop under ``--contended``; stopped by PID
    (SIGTERM, then SIGKILL), its output file removed."""

    def __init__(self, command: Sequence[str], args: Sequence[str], prefix: str, name: str, *,
                 port: int | None = None, listen: bool = True) -> None:
        """``listen``: on tcp/127.0.0.1:``port`` (default a free one); False: ``args`` say where it
        connects, and ``port`` is that router's."""
        if CONTENTION is not None:
            command = CONTENTION.pinned(list(command))
        super().__init__(args, port=port, listen=listen, prefix=prefix, command=command, cwd=REPO)
        self.name = name
        self.data_dir: Path | None = None  # its --data directory, when the bench chose one
        self.start()

    def stop(self, timeout: float = 10.0) -> int:
        code = super().stop(timeout)
        self.remove_log()
        return code


def start_server(fleet_file: Path, extra_args: Sequence[str] = (), name: str = "server") -> Service:
    """`ffcomp serve` with the bench fleet and a fresh data directory next to the fleet file (its
    recordings and snapshots; nothing restored from earlier runs). ``extra_args`` come last, so
    they can override anything."""
    data = Path(tempfile.mkdtemp(prefix=f"data-{name}-", dir=fleet_file.parent))
    service = Service(SERVE, ["--prefix", PREFIX_SERVER, "--fleet", str(fleet_file), "--data", str(data),
                              "--log-level", "WARNING", *extra_args], PREFIX_SERVER, name)
    service.data_dir = data
    return service


def start_echo() -> Service:
    return Service([sys.executable, "-m", "ffcomp.bench.service_echo"], ["--prefix", PREFIX_ECHO], PREFIX_ECHO, "echo")


def open_client(service: Service, timeout: float = WINDOW, ready_timeout: float = 120.0) -> Any:
    """A client of ``service`` once it serves (its liveliness token seen by the client too)."""
    from ffcomp.clients import CompensationClient

    service.wait_ready(ready_timeout)
    # backoff_after=0: every tick is measured, none skipped by the client's back-off
    client = CompensationClient(service.endpoint, service.prefix, timeout=timeout, backoff_after=0)
    if not client.wait_for_server(ready_timeout):
        client.close()
        raise RuntimeError(f"{service.name}: the client sees no server:\n{service.log_tail()}")
    return client


def write_fleet_file(directory: Path, min_samples: int = MIN_SAMPLES) -> Path:
    path = directory / "bench_fleet.toml"
    path.write_text(BENCH_FLEET_TOML.format(tau=TAU, min_samples=min_samples))
    return path


# --------------------------------------------------------------------------- statistics
def percentiles_us(rtts: Sequence[float]) -> dict[str, float]:
    if not len(rtts):
        return {"rtt_us_p50": math.nan, "rtt_us_p90": math.nan, "rtt_us_p99": math.nan}
    a = np.asarray(rtts) * 1e6
    p50, p90, p99 = np.percentile(a, [50, 90, 99])
    return {"rtt_us_p50": round(float(p50), 1), "rtt_us_p90": round(float(p90), 1), "rtt_us_p99": round(float(p99), 1)}


@dataclass
class Tally:
    """Outcome of a batch of predicts, judged against DEADLINE."""

    rtts: list[float]
    timeouts: int = 0  # no reply within DEADLINE (late or never)
    lost: int = 0  # no reply within WINDOW at all
    errors: int = 0  # error replies, unreadable replies
    compensating: int = 0

    def add(self, r: Any) -> None:
        if r.rtt is None or r.reason == "timeout":
            self.lost += 1
            self.timeouts += 1
            self.rtts.append(WINDOW)
            return
        self.rtts.append(r.rtt)
        if r.rtt > DEADLINE:
            self.timeouts += 1
        if r.fallback:
            self.errors += 1
        elif r.compensating:
            self.compensating += 1


# --------------------------------------------------------------------------- plant
class BenchPlant:
    """The bench robot's motion: smooth v_des, the command issued τ ago comes back as v_cmd +
    disturbance (no client: bench/learning_path.py drives it in-process)."""

    def __init__(self, index: int, hz: float) -> None:
        self.phase = 0.7 * index
        self.disturbance = (0.10 + 0.01 * index, -0.05, 0.2)
        self.lag = max(1, round(TAU * hz))
        self.sent: deque[tuple[float, list[float], int]] = deque(maxlen=self.lag + 1)

    def v_des(self, t: float) -> list[float]:
        w = 2 * math.pi * 0.2
        return [0.8 * math.sin(w * t + self.phase) + 0.2, 0.5 * math.cos(w * t + self.phase),
                2.0 * math.sin(0.5 * w * t + self.phase)]

    def commanded(self, t: float, v_cmd: Any, seq: int) -> None:
        self.sent.append((t, [float(x) for x in v_cmd], seq))

    def measurement_due(self) -> tuple[float, list[float]] | None:
        """(t_cmd + τ, v_cmd + disturbance) of the command sent ``lag`` ticks ago, once it is due."""
        if len(self.sent) <= self.lag:
            return None
        t_cmd, v_cmd, _ = self.sent.popleft()
        d = self.disturbance
        return t_cmd + TAU, [v_cmd[0] + d[0], v_cmd[1] + d[1], v_cmd[2] + d[2]]


class SimRobot(BenchPlant):
    """Bench robot: the plant, driven through a client."""

    def __init__(self, client: Any, robot_id: str, index: int, hz: float) -> None:
        super().__init__(index, hz)
        self.bot = client.robot(robot_id)

    def observe_due(self) -> bool:
        """Publish the measurement that is due (one put for this robot)."""
        m = self.measurement_due()
        return m is not None and self.bot.observe(m[1], t=m[0])


# --------------------------------------------------------------------------- single robot
def paced(n: int, hz: float):
    """0 … n−1, one every 1/hz s (a late round is not made up by a burst)."""
    period, next_tick = 1.0 / hz, time.perf_counter()
    for i in range(n):
        now = time.perf_counter()
        if now < next_tick:
            time.sleep(next_tick - now)
        next_tick = max(next_tick + period, time.perf_counter() - period)
        yield i


def single_robot(echo_client: Any, server_client: Any, n: int, warmup: int, hz: float = 1000.0) -> dict[str, Any]:
    """Interleaved echo/server predict rounds at ``hz``; the server robot learns throughout."""
    echo_bot = echo_client.robot("solo")
    sim = SimRobot(server_client, "solo", 0, 100.0)  # simulated 100 Hz stamps: pairing works at any speed
    echo, server = Tally([]), Tally([])
    t_sim = 0.0
    order = np.random.default_rng(1).integers(0, 2, size=n + warmup)
    # train past min_samples at full speed first (stamps are simulated), so predict runs the model
    for _ in range(3 * MIN_SAMPLES):
        t_sim += 0.01
        r = sim.bot.predict(sim.v_des(t_sim), t=t_sim)
        sim.commanded(t_sim, r.v_cmd, r.seq)
        sim.observe_due()
    wait_until = time.monotonic() + 5.0
    while time.monotonic() < wait_until:
        r = sim.bot.predict(sim.v_des(t_sim), t=t_sim)
        if r.compensating:
            break
        time.sleep(0.02)
    for i in paced(n + warmup, hz):
        t_sim += 0.01
        v = sim.v_des(t_sim)
        # shuffled order within a round, so neither side always goes first
        if order[i]:
            re = echo_bot.predict(v, t=t_sim)
            rs = sim.bot.predict(v, t=t_sim)
        else:
            rs = sim.bot.predict(v, t=t_sim)
            re = echo_bot.predict(v, t=t_sim)
        sim.commanded(t_sim, rs.v_cmd, rs.seq)
        sim.observe_due()
        if i >= warmup:
            echo.add(re)
            server.add(rs)
    out = {}
    for name, tally in (("echo", echo), ("server", server)):
        out[name] = {**percentiles_us(tally.rtts), "n": len(tally.rtts), "timeouts": tally.timeouts,
                     "lost": tally.lost, "errors": tally.errors}
    out["server"]["compensating_fraction"] = round(server.compensating / max(1, len(server.rtts)), 4)
    return out


# --------------------------------------------------------------------------- through a router
ROUTER_RATIO_LIMIT = 2.0  # predict p50 through one router hop at most 2x direct


def start_router(connect: str) -> Service:
    """`ffcomp router` on a free port, connected to ``connect`` (the server's endpoint)."""
    return Service([sys.executable, "-m", "ffcomp", "router"], ["--connect", connect], PREFIX_SERVER, "router")


def via_router(server: Service, n: int, warmup: int, hz: float = 1000.0) -> dict[str, Any]:
    """The same server reached directly (peer) and through one router hop (a Zenoh client of the
    router), interleaved round by round so both see the same machine."""
    import zenoh

    from ffcomp.clients import CompensationClient

    router = start_router(server.endpoint)
    direct = routed = None
    try:
        router.wait_listening(60.0)
        direct = open_client(server)
        conf = zenoh.Config()
        for key, value in (("mode", '"client"'), ("connect/endpoints", json.dumps([router.endpoint])),
                           ("scouting/multicast/enabled", "false"), ("scouting/gossip/enabled", "false")):
            conf.insert_json5(key, value)
        routed = CompensationClient(conf, server.prefix, timeout=WINDOW, backoff_after=0)
        if not routed.wait_for_server(60.0):
            raise RuntimeError(f"no server seen through the router:\n{router.log_tail()}")
        bots = {"direct": direct.robot("hop-direct"), "via_router": routed.robot("hop-routed")}
        tallies = {k: Tally([]) for k in bots}
        order = np.random.default_rng(2).integers(0, 2, size=n + warmup)
        t_sim = 0.0
        for i in paced(n + warmup, hz):
            t_sim += 0.01
            v = [0.5 * math.sin(t_sim), 0.3, 0.2]
            names = ("direct", "via_router") if order[i] else ("via_router", "direct")
            for name in names:
                r = bots[name].predict(v, t=t_sim)
                if i >= warmup:
                    tallies[name].add(r)
        out: dict[str, Any] = {name: {**percentiles_us(t.rtts), "n": len(t.rtts), "timeouts": t.timeouts,
                                      "lost": t.lost} for name, t in tallies.items()}
        ratio = out["via_router"]["rtt_us_p50"] / out["direct"]["rtt_us_p50"]
        out["ratio_p50"] = round(ratio, 3)
        out["target_max_ratio_p50"] = ROUTER_RATIO_LIMIT
        out["met"] = ratio <= ROUTER_RATIO_LIMIT
        return out
    finally:
        for c in (routed, direct):
            if c is not None:
                c.close()
        router.stop()


# --------------------------------------------------------------------------- QoS probe
def qos_probe(echo: Service, rounds: int, burst_every: int = 8, burst_robots: int = 16) -> dict[str, Any]:
    """Predict against the echo with express on and off (both at priority INTERACTIVE_HIGH), interleaved
    in shuffled order: single predicts, and every ``burst_every`` rounds a pipelined burst of
    ``burst_robots`` predicts (as the fleet load sends them). Evidence for the client's default."""
    from ffcomp.clients import CompensationClient

    configs = {"express": True, "no_express": False}
    clients = {name: CompensationClient(echo.endpoint, echo.prefix, timeout=WINDOW, express=ex, backoff_after=0)
               for name, ex in configs.items()}
    try:
        for c in clients.values():
            if not c.wait_for_server(30.0):
                raise RuntimeError(f"the QoS probe's client sees no echo:\n{echo.log_tail()}")
        single: dict[str, list[float]] = {n: [] for n in configs}
        burst: dict[str, list[float]] = {n: [] for n in configs}
        ticks: dict[str, list[float]] = {n: [] for n in configs}
        bots = {n: [c.robot(f"q{i:02d}") for i in range(burst_robots)] for n, c in clients.items()}
        rng = np.random.default_rng(2)
        names = list(configs)
        v = [0.5, 0.1, 1.0]
        warm_deadline = time.monotonic() + 10.0  # new queriers need their route first
        for bot in [b for group in bots.values() for b in group]:
            while bot.predict(v).fallback and time.monotonic() < warm_deadline:
                time.sleep(0.005)
        for i in range(rounds):
            for n in rng.permutation(names):
                r = bots[n][0].predict(v)
                single[n].append(WINDOW if r.rtt is None else r.rtt)
                time.sleep(0.0005)
            if i % burst_every == 0:
                for n in rng.permutation(names):
                    t0 = time.perf_counter()
                    results = [p.result() for p in [b.predict_begin(v) for b in bots[n]]]
                    ticks[n].append(time.perf_counter() - t0)
                    burst[n] += [WINDOW if r.rtt is None else r.rtt for r in results]
                    time.sleep(0.002)
        out: dict[str, Any] = {"priority": "INTERACTIVE_HIGH", "rounds": rounds, "burst_robots": burst_robots}
        for n in names:
            sp, bp = percentiles_us(single[n]), percentiles_us(burst[n])
            out[n] = {"single_rtt_us_p50": sp["rtt_us_p50"], "single_rtt_us_p99": sp["rtt_us_p99"],
                      "burst_rtt_us_p50": bp["rtt_us_p50"], "burst_rtt_us_p99": bp["rtt_us_p99"],
                      "burst_tick_us_p50": round(float(np.median(ticks[n])) * 1e6, 1)}
        return out
    finally:
        for c in clients.values():
            c.close()


# --------------------------------------------------------------------------- fleet load
def _tick_per_robot(robots: list[SimRobot], t: float, tally: Tally, record: bool) -> int:
    """One query and one put per robot: every predict goes out, then the replies are read."""
    pending = [sim.bot.predict_begin(sim.v_des(t), t=t) for sim in robots]
    for sim, p in zip(robots, pending):
        r = p.result()
        sim.commanded(t, r.v_cmd, r.seq)
        if record:
            tally.add(r)
    # observations after the replies: sent before them they compete with the predicts for the
    # server's GIL (docs/measurements.md)
    return sum(sim.observe_due() for sim in robots)


def _tick_batch(client: Any, robots: list[SimRobot], t: float, tally: Tally, record: bool) -> int:
    """One batch query for every robot's predict, then one batch put of the measurements due."""
    results = client.predict_batch({sim.bot.robot_id: sim.v_des(t) for sim in robots}, t=t)
    for sim in robots:
        r = results[sim.bot.robot_id]
        sim.commanded(t, r.v_cmd, r.seq)
        if record:
            tally.add(r)
    due = {sim.bot.robot_id: m for sim in robots if (m := sim.measurement_due()) is not None}
    if not due:
        return 0
    return client.observe_batch({rid: m[1] for rid, m in due.items()}, t={rid: m[0] for rid, m in due.items()})


def _fleet_run(robots: list[SimRobot], hz: float, duration: float, record: bool, batch: bool = False) -> dict[str, Any]:
    client = robots[0].bot._client
    period = 1.0 / hz
    clock = robots[0].bot._clock
    tally = Tally([])
    ticks = predicts = observes = 0
    start = time.perf_counter()
    end = start + duration
    next_tick = start
    while True:
        now = time.perf_counter()
        if now >= end:
            break
        if now < next_tick:
            time.sleep(next_tick - now)
        next_tick += period
        late = time.perf_counter() - next_tick
        if late > period:  # behind by more than a tick: skip, never burst
            next_tick += period * math.ceil(late / period)
        t = clock()
        if batch:
            observes += _tick_batch(client, robots, t, tally, record)
        else:
            observes += _tick_per_robot(robots, t, tally, record)
        ticks += 1
        predicts += len(robots)
    elapsed = time.perf_counter() - start
    return {"ticks": ticks, "elapsed": elapsed, "predicts": predicts, "observes": observes, "tally": tally}


def _server_counters(client: Any, robot_ids: Sequence[str]) -> dict[str, int]:
    out = {"samples": 0, "dropped": 0, "unpaired": 0}
    for rid in robot_ids:
        try:
            info = client.admin(rid, "info", timeout=2.0)
        except Exception:
            continue
        out["samples"] += int(info.get("samples", 0))
        counters = info.get("counters", {})
        out["dropped"] += int(counters.get("dropped", 0))
        out["unpaired"] += int(counters.get("unpaired", 0))
    return out


def _learning_pid(client: Any) -> int | None:
    """The pid of the server's learning process (``--learning process``), None for a learning thread."""
    stats = server_stats(client)
    pid = ((stats or {}).get("learning") or {}).get("pid")
    return pid if isinstance(pid, int) and Path(f"/proc/{pid}/stat").exists() else None


def server_stats(client: Any) -> dict[str, Any] | None:
    """The server's own stats (``<prefix>/server/<id>/stats``: handler times, learning queue), if it has them."""
    from ffcomp.schemas import codec

    try:
        tokens = [str(r.ok.key_expr) for r in client.session.liveliness().get(f"{client.prefix}/server/*", timeout=2.0)
                  if r.ok is not None]
        for token in tokens:
            for reply in client.session.get(f"{token}/stats", timeout=2.0):
                if reply.ok is not None:
                    return codec.decode_json(None, reply.ok.payload.to_bytes())
    except Exception:  # diagnostics only: a server without the endpoint is fine
        return None
    return None


def server_stats_of(client: Any, server_id: str) -> dict[str, Any] | None:
    """Server ``server_id``'s stats (``<prefix>/server/<id>/stats``); None if it does not answer."""
    from ffcomp.schemas import codec

    try:
        for reply in client.session.get(f"{client.prefix}/server/{server_id}/stats", timeout=2.0):
            if reply.ok is not None:
                return codec.decode_json(None, reply.ok.payload.to_bytes())
    except Exception:  # diagnostics only
        return None
    return None


def handler_brief(stats: dict[str, Any] | None) -> dict[str, Any] | None:
    if not stats:
        return None
    out = {}
    for name in ("predict_handler_us", "predict_handler_cpu_us", "observe_handler_us"):
        h = stats.get(name) or {}
        out[name] = {k: h.get(k) for k in ("mean", "p50", "p99")}
    learning = stats.get("learning") or {}
    out["learning_dropped_total"] = learning.get("dropped")
    gcp = stats.get("gc_pause_us") or {}
    out["gc_pause_us"] = {g: {k: v.get(k) for k in ("count", "p50", "max")} for g, v in gcp.items()}
    return out


def fleet_load(client: Any, server_pid: int, n_robots: int, hz: float, duration: float,
               warmup: float = 0.5, case: str = "search", counters: bool = True,
               rtts_out: list[float] | None = None, batch: bool = False) -> dict[str, Any]:
    """One fleet load: n_robots robots at hz (predict + observe each tick), learning on.
    ``batch``: one batch query and one batch put per tick for all robots (predict_batch /
    observe_batch) instead of one per robot; messages are still counted per robot.
    ``counters=False`` skips the admin queries (for the echo, which has no admin); ``rtts_out``
    receives every round trip (s) of the measured part."""
    ids = [f"{'f' if batch else 'b'}{i:02d}" for i in range(n_robots)]  # fresh models per mode
    robots = [SimRobot(client, rid, i, hz) for i, rid in enumerate(ids)]
    _fleet_run(robots, hz, warmup, record=False, batch=batch)
    none = {"samples": 0, "dropped": 0, "unpaired": 0}
    before = _server_counters(client, ids) if counters else none
    learning_pid = _learning_pid(client) if counters else None  # --learning process: its CPU apart
    lcpu0 = cpu_seconds(learning_pid) if learning_pid else 0.0
    cpu0 = cpu_seconds(server_pid)
    run = _fleet_run(robots, hz, duration, record=True, batch=batch)
    cpu1 = cpu_seconds(server_pid)
    lcpu1 = cpu_seconds(learning_pid) if learning_pid else 0.0
    after = _server_counters(client, ids) if counters else none
    tally: Tally = run["tally"]
    if rtts_out is not None:
        rtts_out += tally.rtts
    msgs = run["predicts"] + run["observes"]
    pct = percentiles_us(tally.rtts)
    entry = {
        "case": case, "mode": "batch" if batch else "per_robot", "robots": n_robots, "hz": hz,
        "achieved_hz": round(run["ticks"] / run["elapsed"], 1),
        "timeouts": tally.timeouts, "lost": tally.lost, "errors": tally.errors,
        "rtt_us_p50": pct["rtt_us_p50"], "rtt_us_p90": pct["rtt_us_p90"], "rtt_us_p99": pct["rtt_us_p99"],
        # per robot message (a predict or an observe of one robot), also in batch mode
        "server_cpu_us_per_msg": round(1e6 * (cpu1 - cpu0) / max(1, msgs), 1),
        # the learning process's (None: learning runs in the server's process, counted above)
        "learning_cpu_us_per_msg": round(1e6 * (lcpu1 - lcpu0) / max(1, msgs), 1) if learning_pid else None,
        "wire_msgs_per_tick": 2 if batch else 2 * n_robots,
        "server_cpu_fraction": round((cpu1 - cpu0) / run["elapsed"], 3),
        "duration_s": round(run["elapsed"], 2), "predicts": run["predicts"], "observes": run["observes"],
        "learned": after["samples"] - before["samples"],
        "dropped": after["dropped"] - before["dropped"],
        "unpaired": after["unpaired"] - before["unpaired"],
    }
    entry["held_p99_5ms"] = held(entry, P99_LIMIT_US)
    if counters:  # the server's own view of its handler times (its recent-window tally)
        entry["server_handlers"] = handler_brief(server_stats(client))
    return entry


def ssl_vs_echo(server: dict[str, Any], echo: dict[str, Any]) -> dict[str, float]:
    """The server against the bare echo under the same load: what the service itself costs."""
    def rate(e: dict[str, Any]) -> float:
        return e["timeouts"] / max(1, e["predicts"])

    return {"p99_ratio": round(server["rtt_us_p99"] / echo["rtt_us_p99"], 3),
            "p99_above_echo_us": round(server["rtt_us_p99"] - echo["rtt_us_p99"], 1),
            "timeout_rate_server": round(rate(server), 4), "timeout_rate_echo": round(rate(echo), 4),
            # None: the echo timed out never and the server did (a ratio without a denominator)
            "timeout_ratio": round(rate(server) / rate(echo), 3) if rate(echo) > 0 else (0.0 if rate(server) == 0 else None),
            "cpu_ratio": round(server["server_cpu_us_per_msg"] / echo["server_cpu_us_per_msg"], 3)}


def held(entry: dict[str, Any], p99_limit_us: float) -> bool:
    """The load was held: (nearly) the requested rate and p99 within the limit (timeouts included)."""
    return entry["achieved_hz"] >= 0.95 * entry["hz"] and entry["rtt_us_p99"] <= p99_limit_us


def search_max_fleet(client: Any, server_pid: int, robots_grid: Sequence[int], hz_grid: Sequence[int],
                     duration: float, progress: Any = None, attempts: int = 2,
                     batch: bool = False) -> tuple[list[dict[str, Any]], dict[str, Any] | None]:
    """Escalate hz per robot count until a load is not held; a robot count never tries an hz that a
    smaller robot count failed (more robots at the same rate cannot be easier); stop when even the
    lowest rate fails. A load that is not held is tried up to ``attempts`` times (the machine is
    shared: one burst of foreign load should not end the search); every attempt is reported."""
    entries: list[dict[str, Any]] = []
    best: dict[str, Any] | None = None
    hz_ceiling = len(hz_grid)
    for n in robots_grid:
        passed_any = False
        for j, hz in enumerate(hz_grid[:hz_ceiling]):
            for attempt in range(1, attempts + 1):
                e = fleet_load(client, server_pid, n, hz, duration, case="search", batch=batch)
                e["attempt"] = attempt
                entries.append(e)
                if progress:
                    progress(e)
                if e["held_p99_5ms"]:
                    break
            if not e["held_p99_5ms"]:
                hz_ceiling = j
                break
            passed_any = True
            if best is None or (n * hz, n) > (best["robots"] * best["hz"], best["robots"]):
                best = {"robots": n, "hz": hz, "predicts_per_s": n * hz, "rtt_us_p99": e["rtt_us_p99"],
                        "attempt": e["attempt"], "mode": e["mode"]}
        if not passed_any:
            break
    return entries, best


def start_variants(fleet_file: Path, variants: dict[str, Sequence[str]]) -> dict[str, Service]:
    """One server per variant (name -> extra ``ffcomp serve`` args), started at once."""
    return {name: start_server(fleet_file, args, name=name) for name, args in variants.items()}


def ab_fleet(servers: dict[str, Service], variants: dict[str, Sequence[str]], n_robots: int, hz: float,
             seconds: float, segments: int, modes: Sequence[bool] = (False,)) -> dict[str, Any]:
    """The same fleet load against servers that differ only in their flags (from
    :func:`start_variants`), all running at once, in alternating segments so that every variant sees
    the same machine noise. Per variant: server CPU per message over its segments, timeouts and
    round trips. Stops the servers."""
    clients: dict[str, Any] = {}
    try:
        for name, srv in servers.items():
            clients[name] = open_client(srv)
        # result name: the variant's, with "_batch" for the batch mode (modes: False = per robot)
        label = {(name, batch): name + ("_batch" if batch else "") for name in variants for batch in modes}
        runs: dict[str, list[dict[str, Any]]] = {v: [] for v in label.values()}
        rtts: dict[str, list[float]] = {v: [] for v in label.values()}
        for segment in range(segments):
            # ABBA: every other segment runs the variants in reverse order, so that a machine that
            # speeds up or slows down during a segment pair favours neither
            order = list(variants) if segment % 2 == 0 else list(variants)[::-1]
            for batch in modes:
                for name in order:
                    key = label[name, batch]
                    before = _writer_cpu_s(clients[name])
                    entry = fleet_load(clients[name], servers[name].pid, n_robots, hz, seconds / segments,
                                       case=f"ab:{key}", rtts_out=rtts[key], batch=batch)
                    after = _writer_cpu_s(clients[name])
                    entry["writer_cpu_s"] = after - before if before is not None and after is not None else None
                    runs[key].append(entry)
        out: dict[str, Any] = {"robots": n_robots, "hz": hz, "seconds_each": seconds, "segments": segments,
                               "order": "ABBA", "variants": {name: list(args) for name, args in variants.items()}}
        for name, entries in runs.items():
            msgs = sum(e["predicts"] + e["observes"] for e in entries)
            cpu_us = sum(e["server_cpu_us_per_msg"] * (e["predicts"] + e["observes"]) for e in entries)
            writer = [e["writer_cpu_s"] for e in entries]
            out[name] = {"server_cpu_us_per_msg": round(cpu_us / max(1, msgs), 1),
                         # of which the recorder's writer thread (its own clock: the least noisy part)
                         "writer_cpu_us_per_msg": (round(1e6 * sum(writer) / max(1, msgs), 2)
                                                   if None not in writer else None),
                         "segments_cpu_us_per_msg": [e["server_cpu_us_per_msg"] for e in entries],
                         "segments_timeouts": [e["timeouts"] for e in entries],
                         "timeouts": sum(e["timeouts"] for e in entries),
                         **percentiles_us(rtts[name]),
                         "learned": sum(e["learned"] for e in entries),
                         "dropped": sum(e["dropped"] for e in entries)}
        return out
    finally:
        for c in clients.values():
            c.close()
        for srv in servers.values():
            srv.stop()


RECORDING_TARGET = 0.10  # issue 5: recording may cost at most 10 % more server CPU at the SSL rate
RECORDING_VARIANTS: dict[str, Sequence[str]] = {"no_record": ["--no-record"], "record": []}
LIVEVIEW_TARGET = 0.10  # issue 15: the live view with one client may cost at most 10 % more server CPU


def liveview_variants() -> dict[str, Sequence[str]]:
    """The same server without and with ``--foxglove`` (on a free port); both record (the default)."""
    return {"no_view": [], "view": ["--foxglove", str(free_port())]}


def overhead(ab: dict[str, Any], base: str, variant: str, target: float,
             suffixes: Sequence[str] = ("", "_batch")) -> None:
    """Adds to ``ab`` (from :func:`ab_fleet`) what ``variant`` costs over ``base``, per mode suffix.

    Two estimates of the same ratio: the median over segment pairs (each pair: the two variants
    back to back, ABBA) of the pair's ratio, which a slow spell of the shared machine (+-15 % on
    single segments) does not move, and the ratio of the totals, which counts every segment's cost
    (a rare burst too). The target is met only if both are within it."""
    ab["target_max_fraction"] = target
    for suffix in suffixes:
        b = ab[base + suffix]["server_cpu_us_per_msg"]
        v = ab[variant + suffix]["server_cpu_us_per_msg"]
        pairs = zip(ab[variant + suffix]["segments_cpu_us_per_msg"], ab[base + suffix]["segments_cpu_us_per_msg"])
        per_pair = [x / y - 1.0 for x, y in pairs if y > 0]
        frac = round(float(np.median(per_pair)), 4) if per_pair else None
        ab["overhead_fraction" + suffix] = frac
        ab["overhead_fraction_quartiles" + suffix] = ([round(float(q), 4) for q in np.percentile(per_pair, [25, 75])]
                                                      if per_pair else None)
        pooled = round(v / b - 1.0, 4) if b > 0 else None
        ab["overhead_fraction_pooled" + suffix] = pooled
        ab["met" + suffix] = frac is not None and pooled is not None and max(frac, pooled) <= target
        ab["overhead_fraction_segments" + suffix] = [round(x, 4) for x in per_pair]
        for p in ("rtt_us_p50", "rtt_us_p99"):  # the predicts' round trips, same segments
            ab[f"{p}_ratio{suffix}"] = round(ab[variant + suffix][p] / ab[base + suffix][p], 3)


def recording_overhead(servers: dict[str, Service], seconds: float, segments: int) -> dict[str, Any]:
    """Server CPU per message at the SSL load (11 x 100 Hz) with recording on (the default, to a
    fresh directory) against ``--no-record``; ``servers`` from start_variants(RECORDING_VARIANTS)."""
    ab = ab_fleet(servers, RECORDING_VARIANTS, 11, 100, seconds, segments, modes=(False, True))
    overhead(ab, "no_record", "record", RECORDING_TARGET)
    for suffix in ("", "_batch"):
        base = ab["no_record" + suffix]["server_cpu_us_per_msg"]
        writer = ab["record" + suffix]["writer_cpu_us_per_msg"]
        ab["writer_fraction" + suffix] = round(writer / base, 4) if writer is not None and base > 0 else None
    return ab


def liveview_overhead(servers: dict[str, Service], variants: dict[str, Sequence[str]], seconds: float,
                      segments: int) -> dict[str, Any]:
    """Server CPU per message and predict round trips at the SSL load (11 x 100 Hz) with
    ``--foxglove`` and one Foxglove client subscribed to every channel, against the same server
    without it; ``servers`` from start_variants(liveview_variants())."""
    from ffcomp.bench.viewer import Viewer

    viewer = Viewer(int(variants["view"][-1]))
    try:
        ab = ab_fleet(servers, variants, 11, 100, seconds, segments, modes=(False, True))
        ab["viewer"] = viewer.counts()
    finally:
        viewer.close()
    overhead(ab, "no_view", "view", LIVEVIEW_TARGET)
    return ab


def _writer_cpu_s(client: Any) -> float | None:
    """CPU seconds of the server's recorder writer thread so far (None: not recording)."""
    stats = server_stats(client)
    rec = (stats or {}).get("recorder") or {}
    cpu = rec.get("writer_cpu_s")
    return float(cpu) if isinstance(cpu, (int, float)) else None


# --------------------------------------------------------------------------- report
def _fmt(x: Any) -> str:
    if isinstance(x, float):
        return f"{x:.0f}" if abs(x) >= 100 else f"{x:.3g}"
    return str(x)


def _print_overhead(ab: dict[str, Any], variant: str, base: str, title: str, part_key: str | None,
                    part_label: str) -> None:
    for suffix, label in (("", "one query per robot"), ("_batch", "batched")):
        if "overhead_fraction" + suffix not in ab:
            continue
        q1, q3 = ab["overhead_fraction_quartiles" + suffix] or (math.nan, math.nan)
        part = ab.get(part_key + suffix) if part_key else None
        print(f"{title} at 11 x 100 Hz, {label}: median over {len(ab['overhead_fraction_segments' + suffix])}"
              f" segment pairs {100 * ab['overhead_fraction' + suffix]:+.1f} % (quartiles {100 * q1:+.1f} / "
              f"{100 * q3:+.1f} %); totals {ab[variant + suffix]['server_cpu_us_per_msg']:.0f} vs "
              f"{ab[base + suffix]['server_cpu_us_per_msg']:.0f} us/msg = "
              f"{100 * ab['overhead_fraction_pooled' + suffix]:+.1f} % (target <= "
              f"{100 * ab['target_max_fraction']:.0f} % for both: {'met' if ab['met' + suffix] else 'MISSED'}); "
              f"predict p50/p99 {ab['rtt_us_p50_ratio' + suffix]:.2f}x/{ab['rtt_us_p99_ratio' + suffix]:.2f}x"
              + (f"; {part_label} {100 * part:.1f} %" if part is not None else ""))


def _print_ab_cases(res: dict[str, Any]) -> None:
    ro = res.get("recording_overhead")
    if ro:
        _print_overhead(ro, "record", "no_record", "recording overhead", "writer_fraction", "the writer thread alone")
    lv = res.get("liveview_overhead")
    if lv:
        _print_overhead(lv, "view", "no_view", "live view overhead (one Foxglove client)", None, "")
        print(f"  the viewer received {lv['viewer']['messages']} messages on {lv['viewer']['channels']} channels")


def print_report(res: dict[str, Any]) -> None:
    m = res["machine"]
    print(f"\nmachine: {m.get('cpu_model', '?')} x{m.get('cpus')}, load {m.get('loadavg')}, "
          f"PSI {(m.get('pressure_cpu') or ['?'])[0]} (shared machine: timings are noisy)")
    if res.get("only"):
        _print_ab_cases(res)
        if res.get("learning_placement"):
            from ffcomp.bench import learning_placement

            learning_placement.print_report(res["learning_placement"])
        return
    print(f"deadline {DEADLINE * 1e3:g} ms (later = timeout), wait window {WINDOW * 1e3:g} ms")
    c = res["settings"].get("contended")
    print(f"contended: a busy loop on CPU {c['service_cpus']} beside the echo and the server, clients on "
          f"{c['client_cpus']}\n" if c else "")
    for mode, cmp in (res.get("ssl_vs_echo") or {}).items():
        print(f"SSL 11 x 100 Hz {mode}: server/echo p99 {cmp['p99_ratio']:.2f}x ({cmp['p99_above_echo_us']:+.0f} us), "
              f"timeout rate {cmp['timeout_rate_server']:.3f} vs {cmp['timeout_rate_echo']:.3f}, "
              f"CPU per robot message {cmp['cpu_ratio']:.2f}x")
    print(f"{'single robot':<14}{'p50 us':>9}{'p90 us':>9}{'p99 us':>9}{'n':>7}{'timeouts':>10}")
    for name in ("echo", "server"):
        r = res[name]
        print(f"{name:<14}{_fmt(r['rtt_us_p50']):>9}{_fmt(r['rtt_us_p90']):>9}{_fmt(r['rtt_us_p99']):>9}"
              f"{r['n']:>7}{r['timeouts']:>10}")
    vr = res.get("via_router")
    if vr:
        for name in ("direct", "via_router"):
            r = vr[name]
            print(f"{name:<14}{_fmt(r['rtt_us_p50']):>9}{_fmt(r['rtt_us_p90']):>9}{_fmt(r['rtt_us_p99']):>9}"
                  f"{r['n']:>7}{r['timeouts']:>10}")
        print(f"one router hop: p50 {vr['ratio_p50']:.2f}x direct (target <= {vr['target_max_ratio_p50']:g}x: "
              f"{'met' if vr['met'] else 'MISSED'})")
    t = res["targets"]
    q = res.get("qos")
    if q:
        print(f"QoS probe (echo, priority {q['priority']}): " + "; ".join(
            f"{n}: single p50/p99 {q[n]['single_rtt_us_p50']:.0f}/{q[n]['single_rtt_us_p99']:.0f} us, "
            f"{q['burst_robots']} pipelined p50/p99 {q[n]['burst_rtt_us_p50']:.0f}/{q[n]['burst_rtt_us_p99']:.0f} us"
            for n in ("express", "no_express")))
    print(f"server/echo p50 ratio {res['ratio_server_to_echo_p50']:.2f} (target <= {SINGLE_RATIO_LIMIT}: "
          f"{'met' if t['single_p50_ratio'] else 'MISSED'}); server p99 <= 1 ms: "
          f"{'met' if t['single_p99_1ms'] else 'MISSED'}\n")
    cols = ("case", "mode", "robots", "hz", "achieved_hz", "timeouts", "rtt_us_p50", "rtt_us_p99", "server_cpu_us_per_msg",
            "learned", "dropped", "held_p99_5ms")
    heads = ("case", "mode", "robots", "hz", "achieved", "timeouts", "p50 us", "p99 us", "cpu us/msg", "learned", "dropped",
             "p99<=5ms")
    widths = [max(len(h), 8) for h in heads]
    print("  ".join(h.rjust(w) for h, w in zip(heads, widths)))
    for e in res["fleet"]:
        print("  ".join(_fmt(e[c]).rjust(w) for c, w in zip(cols, widths)))
    for key, label in (("echo_ssl", "one query per robot"), ("echo_ssl_batch", "one batch query per tick")):
        e = res.get(key)
        if e:
            print(f"echo under the same SSL load, {label}: p50 {e['rtt_us_p50']:.0f} us, p99 {e['rtt_us_p99']:.0f} us, "
                  f"timeouts {e['timeouts']} (observes unanswered: the echo has no subscriber)")
    for key, target in (("ssl", "ssl_no_timeouts_p99_2ms"), ("ssl_per_robot", "ssl_per_robot_no_timeouts_p99_2ms")):
        e = res[key]
        print(f"SSL {e['robots']} x {e['hz']} Hz, {e['mode']}, for {e['duration_s']} s: timeouts {e['timeouts']}, "
              f"p50/p99 {e['rtt_us_p50']:.0f}/{e['rtt_us_p99']:.0f} us, server CPU {e['server_cpu_us_per_msg']:.0f} "
              f"us/msg (target: 0 timeouts, p99 <= 2000 us: {'met' if t[target] else 'MISSED'})")
    ssl = res["ssl"]
    h = ssl.get("server_handlers")
    if h:
        ph, oh = h["predict_handler_us"], h["observe_handler_us"]
        print(f"  server's own handler times (recent window): predict mean/p50/p99 "
              f"{ph['mean']}/{ph['p50']}/{ph['p99']} us,"
              f" observe {oh['mean']}/{oh['p50']}/{oh['p99']} us; server CPU {ssl['server_cpu_us_per_msg']:.0f} us/msg")
    _print_ab_cases(res)
    for key, label in (("max_fleet_at_p99_5ms", "batch"), ("max_fleet_at_p99_5ms_per_robot", "per robot")):
        best = res.get(key)
        if best:
            print(f"highest load held at p99 <= 5 ms ({label}): {best['robots']} robots x {best['hz']} Hz "
                  f"({best['predicts_per_s']} predicts/s; goal 16 x 500 Hz: "
                  f"{'met' if best['predicts_per_s'] >= 16 * 500 else 'not met'})")
        else:
            print(f"highest load held at p99 <= 5 ms ({label}): none of the tried loads")


# --------------------------------------------------------------------------- main
def run(quick: bool, server_args: Sequence[str] = (), progress: bool = True, contended: bool = False,
        only: str | None = None) -> dict[str, Any]:
    global CONTENTION
    if contended:
        CONTENTION = Contention()
    try:
        res = _run_only(only, quick) if only else _run(quick, server_args, progress)
        if CONTENTION is not None:
            res["settings"]["contended"] = CONTENTION.describe()
        return res
    finally:
        if CONTENTION is not None:
            CONTENTION.stop()
            CONTENTION = None


ONLY = ("recording", "liveview", "learning")


def _run_only(case: str, quick: bool) -> dict[str, Any]:
    """One of the A/B cases alone (``--only``), with the segments of a full run."""
    res: dict[str, Any] = {"bench": "service", "version": 1, "quick": quick, "only": case, "machine": machine_note(),
                           "settings": {"deadline_ms": DEADLINE * 1e3, "window_ms": WINDOW * 1e3, "tau_s": TAU,
                                        "learner": "lwpr", "min_samples": MIN_SAMPLES, "contended": None}}
    with tempfile.TemporaryDirectory(prefix="ffcomp-bench-") as tmp:
        fleet_file = write_fleet_file(Path(tmp))
        if case == "learning":
            from ffcomp.bench import learning_placement

            res["learning_placement"] = learning_placement.run(fleet_file, *((1.0, 1) if quick else (40.0, 8)))
        elif case == "recording":
            servers = start_variants(fleet_file, RECORDING_VARIANTS)
            try:
                res["recording_overhead"] = recording_overhead(servers, *((1.0, 1) if quick else (72.0, 24)))
            finally:
                for srv in servers.values():
                    srv.stop()
        else:
            variants = liveview_variants()
            servers = start_variants(fleet_file, variants)
            try:
                res["liveview_overhead"] = liveview_overhead(servers, variants, *((1.0, 1) if quick else (48.0, 16)))
            finally:
                for srv in servers.values():
                    srv.stop()
    res["machine_after"] = {k: v for k, v in machine_note().items() if k in ("loadavg", "pressure_cpu")}
    return res


def _run(quick: bool, server_args: Sequence[str], progress: bool) -> dict[str, Any]:
    t_start = time.monotonic()

    def say(msg: str) -> None:
        if progress:
            print(f"[bench service {time.monotonic() - t_start:5.1f} s] {msg}", file=sys.stderr, flush=True)

    res: dict[str, Any] = {"bench": "service", "version": 1, "quick": quick, "machine": machine_note(),
                           "settings": {"deadline_ms": DEADLINE * 1e3, "window_ms": WINDOW * 1e3, "tau_s": TAU,
                                        "learner": "lwpr", "min_samples": MIN_SAMPLES,
                                        "server": "ffcomp serve, recording on (its default) to a fresh "
                                                  "temporary data directory",
                                        "server_args": list(server_args), "contended": None}}
    with tempfile.TemporaryDirectory(prefix="ffcomp-bench-") as tmp:
        fleet_file = write_fleet_file(Path(tmp))
        echo = start_echo()
        srv = start_server(fleet_file, server_args)
        # started now so that their start-up overlaps the measurements above; idle until then
        ab_servers = start_variants(fleet_file, RECORDING_VARIANTS)
        lv_variants = liveview_variants()
        lv_servers = start_variants(fleet_file, lv_variants)
        clients: list[Any] = []
        try:
            say("starting the echo and the server")
            echo_client = open_client(echo)
            clients.append(echo_client)
            server_client = open_client(srv)
            clients.append(server_client)
            say("both ready")
            n, warm = (300, 50) if quick else (5000, 500)
            say(f"single robot: {n} interleaved echo/server predicts")
            single = single_robot(echo_client, server_client, n, warm)
            res.update(single)
            ratio = single["server"]["rtt_us_p50"] / single["echo"]["rtt_us_p50"]
            res["ratio_server_to_echo_p50"] = round(ratio, 3)
            say(f"through a router: {n} predicts direct and via one router hop, interleaved")
            res["via_router"] = via_router(srv, n, warm)
            say("QoS probe: express on/off against the echo")
            res["qos"] = qos_probe(echo, 60 if quick else 800)
            say("echo under the SSL load, per robot and batched (the floor of the fleet numbers; echo does not learn)")
            echo_seconds = 1.5 if quick else 10.0
            res["echo_ssl"] = fleet_load(echo_client, echo.pid, 11, 100, echo_seconds, case="echo_ssl",
                                         counters=False)
            res["echo_ssl_batch"] = fleet_load(echo_client, echo.pid, 11, 100, echo_seconds, case="echo_ssl",
                                               counters=False, batch=True)
            echo_client.close()
            echo.stop()

            ssl_duration = 2.0 if quick else 60.0
            say(f"SSL case: 11 robots x 100 Hz for {ssl_duration:g} s, one batch query per tick")
            ssl = fleet_load(server_client, srv.pid, 11, 100, ssl_duration, case="ssl", batch=True)
            res["ssl"] = ssl
            say(f"SSL case: 11 robots x 100 Hz for {ssl_duration / 2:g} s, one query per robot")
            ssl_per_robot = fleet_load(server_client, srv.pid, 11, 100, ssl_duration / 2, case="ssl_per_robot")
            res["ssl_per_robot"] = ssl_per_robot
            fleet = [ssl, ssl_per_robot]
            robots_grid, hz_grid = (QUICK_SEARCH_ROBOTS, QUICK_SEARCH_HZ) if quick else (SEARCH_ROBOTS, SEARCH_HZ)
            search_duration = 0.8 if quick else 5.0
            best_by_mode: dict[str, Any] = {}
            for batch in (True, False):
                mode = "batch" if batch else "per_robot"
                say(f"search ({mode}): robots {robots_grid} x hz {hz_grid}, {search_duration:g} s each")
                entries, best_by_mode[mode] = search_max_fleet(
                    server_client, srv.pid, robots_grid, hz_grid, search_duration, attempts=1 if quick else 2,
                    batch=batch,
                    progress=lambda e: say(f"  {e['robots']:>2} x {e['hz']:>4} Hz (attempt {e['attempt']}): "
                                           f"achieved {e['achieved_hz']:.0f}, p99 {e['rtt_us_p99']:.0f} us, "
                                           f"timeouts {e['timeouts']} -> "
                                           f"{'held' if e['held_p99_5ms'] else 'not held'}"))
                fleet += entries
            res["fleet"] = fleet
            res["max_fleet_at_p99_5ms"] = best_by_mode["batch"]
            res["max_fleet_at_p99_5ms_per_robot"] = best_by_mode["per_robot"]
            res["server_process"] = {"pid": srv.pid, "cpu_s_total": round(cpu_seconds(srv.pid), 2)}
            server_client.close()
            srv.stop()
            rec_seconds, rec_segments = (1.0, 1) if quick else (72.0, 24)  # 24 pairs of 3 s per mode
            say(f"recording overhead: 11 x 100 Hz, recording on vs --no-record, {rec_segments} alternating segments")
            res["recording_overhead"] = recording_overhead(ab_servers, rec_seconds, rec_segments)
            lv_seconds, lv_segments = (1.0, 1) if quick else (48.0, 16)
            say(f"live view overhead: 11 x 100 Hz, --foxglove with a Foxglove client vs without, {lv_segments} "
                "alternating segments")
            res["liveview_overhead"] = liveview_overhead(lv_servers, lv_variants, lv_seconds, lv_segments)
        finally:
            for c in clients:
                c.close()
            for service in (echo, srv, *ab_servers.values(), *lv_servers.values()):
                service.stop()
    res["machine_after"] = {k: v for k, v in machine_note().items() if k in ("loadavg", "pressure_cpu")}
    res["ssl_vs_echo"] = {mode: ssl_vs_echo(res[server_case], res[echo_case]) for mode, server_case, echo_case in
                          (("batch", "ssl", "echo_ssl_batch"), ("per_robot", "ssl_per_robot", "echo_ssl"))}
    res["targets"] = {
        "single_p50_ratio": res["ratio_server_to_echo_p50"] <= SINGLE_RATIO_LIMIT,
        "single_p99_1ms": res["server"]["rtt_us_p99"] <= SINGLE_P99_LIMIT_US,
        "ssl_no_timeouts_p99_2ms": res["ssl"]["timeouts"] == 0 and res["ssl"]["rtt_us_p99"] <= SSL_P99_LIMIT_US,
        "ssl_per_robot_no_timeouts_p99_2ms": (res["ssl_per_robot"]["timeouts"] == 0
                                               and res["ssl_per_robot"]["rtt_us_p99"] <= SSL_P99_LIMIT_US),
        "via_router_p50_2x": res["via_router"]["met"],
        "goal_16x500": bool(res["max_fleet_at_p99_5ms"]) and
        res["max_fleet_at_p99_5ms"]["predicts_per_s"] >= 16 * 500,
    }
    return res


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="ffcomp bench service", description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="short run (seconds), for tests and smoke checks")
    p.add_argument("--json", metavar="FILE", help="write the results as JSON to FILE")
    p.add_argument("--server-arg", action="append", default=[], metavar="ARG",
                   help="extra argument for `ffcomp serve` (repeatable; e.g. --server-arg=--record ...)")
    p.add_argument("--contended", action="store_true",
                   help="a busy-loop process pinned to the CPU of the echo and the server (see Contention)")
    p.add_argument("--only", choices=ONLY, help="run only this A/B case: recording on/off, the live view "
                   "(--foxglove with one client) on/off, or learning in a thread / a process of its own "
                   "(with the echo)")
    args = p.parse_args(argv)
    res = run(args.quick, args.server_arg, contended=args.contended, only=args.only)
    print_report(res)
    write_json(args.json, res)
    return 0


def write_json(path: str | None, res: dict[str, Any]) -> None:
    """A bench's results as JSON in ``path`` (nothing if None), and a line saying so."""
    if path:
        Path(path).write_text(json.dumps(res, indent=2, allow_nan=False) + "\n")
        print(f"\nwrote {path}")


if __name__ == "__main__":
    sys.exit(main())
