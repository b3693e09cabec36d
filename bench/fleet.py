"""`uwbquad bench fleet`: how many vehicles one machine flies, measured, each figure beside its goal.

(a) Real time over zenoh: a router process and the four service processes, each hosting every vehicle
    (`uwbquad run NODE --vehicles N`, as `uwbquad up --vehicles N` starts them, bundling as the
    configuration's bus says; no dashboard), at time scale 1, for N stepped up through `steps` with a
    short flight each. This process listens beside them (raw zenoh subscribers on the vehicles' keys and
    the bundles' that only keep the payloads, unpacked and decoded after the flight) to every
    vehicle's ranges, commands and health. N holds real time when, over the window, no UWB period
    was missed (a gap between two RangeSets of one vehicle longer than 1.5 periods counts the
    periods it skipped) and the fix-to-command p99 (from a fix's stamp to the command computed from
    it arriving here, as `bench perf` measures the chain) is within one UWB period. Goal GOAL_ZENOH_N.
    The machine is shared, so an N that does not hold is flown once more and the better flight
    (fewer missed periods, then lower p99) is the one reported (`tries`); stepping stops after the
    first N that does not hold twice.
(b) Deterministic speed: simulated s per wall s of N vehicles (common.config.grid_fleet), no
    recorder: on one SimLoop in this process (the loop's run alone), and cut over `workers` processes
    (default: the cores; flight.sim.simulate_fleet workers=K, the whole call: the pool, each worker
    building its share, the flights, the results back). The two flights are the same, bit for bit.
    Goal: GOAL_SIM_N vehicles at GOAL_SIM_SPEED x or faster, judged on the faster of the two. The
    workers' start-up is measured apart: a flight of almost nothing, the first in this process (the
    forkserver starts and imports the services) and once more (the pool alone).
(c) Growth: CPU of each service process (% of one core over the window) and the messages published
    per second (from every bus's ServiceHealth counters) against N.

Results are frozen dataclasses (`FleetResults`); `report` renders them; `fleet_json` for --json.
"""

from __future__ import annotations

import cProfile
import io
import json
import logging
import math
import os
import pstats
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import msgspec
import numpy as np

from uwbquad.bench.paper import json_safe
from uwbquad.common.bus.bundle import bundle_key, flatten
from uwbquad.common.config import StackConfig, grid_fleet
from uwbquad.common.constraints import VEHICLES
from uwbquad.common.errors import ConfigError
from uwbquad.common.messages import Command, RangeSet, ServiceHealth, decode
from uwbquad.services.graph import SERVICE_NAMES

log = logging.getLogger(__name__)

GOAL_ZENOH_N = 50       # vehicles holding real time over zenoh on this machine
GOAL_SIM_N = 50         # vehicles on the deterministic transport ...
GOAL_SIM_SPEED = 5.0    # ... at this many simulated s per wall s or faster
STEPS = (1, 2, 5, 10, 20, 50, 100)
SIM_STEPS = (1, 5, 10, 20, 50)
WINDOW = 10.0           # s of wall time measured per zenoh step
WARM_UP = 3.0           # s after the mission start before the window opens (start-up transients)
MISSED_GAP = 1.5        # a gap of more than this many UWB periods between two RangeSets missed periods
LEAD_BASE = 4.0         # s from launch to the mission start: the processes start and build meanwhile
LEAD_PER_VEHICLE = 0.1  # s more per vehicle (each process builds N services)
CLK_TCK = os.sysconf("SC_CLK_TCK")


@dataclass(frozen=True)
class ZenohStep:
    """One real-time flight of n vehicles over zenoh (s, ms, % of one core, messages/s)."""

    n: int
    window_s: float
    periods_expected: int    # UWB periods of every vehicle in the window
    periods_missed: int
    ranges_seen: int
    fix_to_cmd_p50_ms: float
    fix_to_cmd_p99_ms: float
    computed_p99_ms: float   # fix stamp to the command's own stamp (the controller's publish): the chain alone
    commands_seen: int
    cpu_percent: dict[str, float]  # service (and "router") -> % of one core
    published_per_s: float         # every service bus of every vehicle, health included
    uwb_period_ms: float
    tries: int = 1

    @property
    def holds(self) -> bool:
        return (self.periods_missed == 0 and self.commands_seen > 0
                and self.fix_to_cmd_p99_ms <= self.uwb_period_ms)

    @property
    def cpu_total(self) -> float:
        return float(sum(self.cpu_percent.values()))


@dataclass(frozen=True)
class SimStep:
    """n vehicles flown `seconds` simulated s on the deterministic transport: wall and CPU s."""

    n: int
    seconds: float
    wall_s: float
    cpu_s: float
    published: int  # messages published on the loop

    @property
    def speed(self) -> float:
        return self.seconds / self.wall_s

    @property
    def published_per_sim_s(self) -> float:
        return self.published / self.seconds


@dataclass(frozen=True)
class SplitStep:
    """n vehicles flown `seconds` simulated s over `workers` processes: wall s of the whole call."""

    n: int
    workers: int
    seconds: float
    wall_s: float

    @property
    def speed(self) -> float:
        return self.seconds / self.wall_s


@dataclass(frozen=True)
class FleetResults:
    zenoh: tuple[ZenohStep, ...]
    sim: tuple[SimStep, ...]
    profile: str  # the deterministic GOAL_SIM_N flight's top functions, when asked or when it fell short
    cores: int
    load_before: float
    load_after: float
    sim_split: tuple[SplitStep, ...] = ()  # the same flights over worker processes
    split_start_s: tuple[float, float] = (math.nan, math.nan)  # workers' start-up, s: first pool, a later one

    @property
    def zenoh_largest_holding(self) -> int:
        held = [s.n for s in self.zenoh if s.holds]
        return max(held) if held else 0

    def sim_speed_at(self, n: int) -> float:
        """One process."""
        return next((s.speed for s in self.sim if s.n == n), math.nan)

    def split_speed_at(self, n: int) -> float:
        return next((s.speed for s in self.sim_split if s.n == n), math.nan)

    @property
    def sim_goal(self) -> tuple[float, str]:
        """The faster GOAL_SIM_N speed and where it was flown ("one process", "2 processes")."""
        one, split = self.sim_speed_at(GOAL_SIM_N), self.split_speed_at(GOAL_SIM_N)
        if split > one or (math.isnan(one) and not math.isnan(split)):
            workers = next(s.workers for s in self.sim_split if s.n == GOAL_SIM_N)
            return split, f"{workers} processes"
        return one, "one process"


def _cpu_ticks(pid: int) -> int:
    """utime + stime of process `pid`, clock ticks (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return int(fields[11]) + int(fields[12])


def service_env() -> dict[str, str]:
    """The environment of the service processes: this one's, with one BLAS thread each unless set (the
    filters' products are 10 x 10 at most, and an idle BLAS thread spinning after each one took a
    share of the two cores from the other four processes; the flights are the same either way)."""
    return {**os.environ, "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS", "1")}


def service_config_file(cfg: StackConfig, root: str) -> str:
    """A temporary --config file for the service processes: the whole of `cfg` (the bench's --config)
    under the flight's own `root`; they lay out the fleet from it with --vehicles, as `up` does."""
    with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as f:
        json.dump(msgspec.to_builtins(replace(cfg, root=root)), f)
    return f.name


def measure_zenoh(n: int, window: float = WINDOW, cfg: StackConfig | None = None) -> ZenohStep:
    """Fly n vehicles in real time over zenoh (module docstring, (a)) and measure the window."""
    import zenoh

    from uwbquad.common.bus.zenoh_config import make_config
    from uwbquad.flight.inprocess import free_tcp_port

    base_cfg = cfg or StackConfig()
    root = f"bench/fleet{os.getpid()}x{int(time.time())}"
    fleet_cfg = grid_fleet(replace(base_cfg, root=root), n)
    period = 1.0 / fleet_cfg.uwb.rate_hz
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    cfg_path = service_config_file(base_cfg, root)
    epoch = 0.0  # bus time = Unix time
    mission_start = time.time() + LEAD_BASE + LEAD_PER_VEHICLE * n
    cli = [sys.executable, "-m", "uwbquad.app.cli", "--log-level", "ERROR"]
    env = service_env()
    router = subprocess.Popen([*cli, "router", "--listen", endpoint], env=env)
    procs = {name: subprocess.Popen([*cli, "run", name, "--connect", endpoint, "--config", cfg_path,
                                     "--vehicles", str(n), "--epoch", repr(epoch),
                                     "--mission-start", repr(mission_start)], env=env) for name in SERVICE_NAMES}
    ranges: list[tuple[str, bytes]] = []
    cmds: list[tuple[float, str, bytes]] = []
    health: list[tuple[str, bytes]] = []
    lock = threading.Lock()
    window_open = threading.Event()
    try:
        conf = make_config(mode="client", connect=[endpoint], wait_for_router=True)
        with zenoh.open(conf) as session:
            def keep(into: list[tuple[str, bytes]]) -> Callable[[zenoh.Sample], None]:
                def on_sample(sample: zenoh.Sample) -> None:  # zenoh's thread: keep the bytes only
                    if window_open.is_set():
                        item = (str(sample.key_expr), sample.payload.to_bytes())
                        with lock:
                            into.append(item)
                return on_sample

            def on_cmd(sample: zenoh.Sample) -> None:
                if window_open.is_set():
                    item = (time.time() - epoch, str(sample.key_expr), sample.payload.to_bytes())
                    with lock:
                        cmds.append(item)

            # Each topic on every vehicle's key and in the fleet processes' bundles (common/bus/bundle.py).
            subs = [session.declare_subscriber(key, callback) for topic, callback in
                    (("uwb/ranges", keep(ranges)), ("cmd", on_cmd), ("health/*", keep(health)))
                    for key in (f"{root}/*/{topic}", bundle_key(root, topic))]
            opens = mission_start + WARM_UP
            time.sleep(max(0.0, opens - time.time()))
            cpu0 = {name: _cpu_ticks(p.pid) for name, p in {**procs, "router": router}.items()}
            t0 = time.time()
            window_open.set()
            time.sleep(window)
            window_open.clear()
            t1 = time.time()
            cpu1 = {name: _cpu_ticks(p.pid) for name, p in {**procs, "router": router}.items()}
            for sub in subs:
                sub.undeclare()
        dead = [name for name, p in procs.items() if p.poll() is not None]
        if dead:
            raise ConfigError(f"bench fleet: {', '.join(dead)} exited during the flight of {n} vehicles")
    finally:
        for p in (*procs.values(), router):
            if p.poll() is None:
                p.terminate()
        for p in (*procs.values(), router):
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        Path(cfg_path).unlink(missing_ok=True)
    span = t1 - t0
    # (a) missed periods: per vehicle, gaps between consecutive RangeSet stamps.
    stamps: dict[str, list[float]] = {}
    for key, payload in unbundled(ranges):
        stamps.setdefault(key, []).append(decode(payload, RangeSet).stamp)
    missed = 0
    for series in stamps.values():
        gaps = np.diff(np.sort(np.array(series))) / period
        missed += int(np.sum(np.round(gaps[gaps > MISSED_GAP]) - 1))
    missed += sum(1 for v in fleet_cfg.fleet() if f"{root}/{v.vehicle}/uwb/ranges" not in stamps) * int(span / period)
    latencies, computed = [], []
    for arrival, key, bundled in cmds:
        for _, payload in flatten(key, bundled):
            cmd = decode(payload, Command)
            if cmd.fix_stamp >= 0:
                latencies.append(arrival - cmd.fix_stamp)
                computed.append(cmd.stamp - cmd.fix_stamp)
    lat = np.array(latencies) * 1e3 if latencies else np.array([math.nan])
    comp = np.array(computed) * 1e3 if computed else np.array([math.nan])
    # (c) published messages per second: each bus's counter, first and last health of the window.
    first: dict[str, ServiceHealth] = {}
    last: dict[str, ServiceHealth] = {}
    for key, payload in unbundled(health):
        h = decode(payload, ServiceHealth)
        first.setdefault(key, h)
        last[key] = h
    rate = sum((last[k].published - first[k].published) / (last[k].stamp - first[k].stamp)
               for k in first if last[k].stamp > first[k].stamp)
    cpu = {name: 100.0 * (cpu1[name] - cpu0[name]) / CLK_TCK / span for name in cpu0}
    return ZenohStep(n, span, n * int(span / period), missed, len(ranges), float(np.percentile(lat, 50)),
                     float(np.percentile(lat, 99)), float(np.percentile(comp, 99)), len(latencies), cpu, float(rate),
                     1e3 * period)


def unbundled(samples: list[tuple[str, bytes]]) -> list[tuple[str, bytes]]:
    """(key, payload) of every message of `samples`, a bundle's entries each under its own key."""
    return [message for key, payload in samples for message in flatten(key, payload)]


def measure_sim(n: int, seconds: float = 10.0, cfg: StackConfig | None = None,
                profile: bool = False) -> tuple[SimStep, str]:
    """Fly n vehicles `seconds` simulated s on the deterministic transport; (timing, profile text)."""
    from uwbquad.common.bus.sim_bus import SimLoop
    from uwbquad.common.keys import Keys
    from uwbquad.services.graph import build_service, link_seed

    fleet = grid_fleet(cfg or StackConfig(), n).fleet()
    loop = SimLoop(fleet[0].seed)
    buses = []
    for k, vcfg in enumerate(fleet):
        keys = Keys(vcfg.root, vcfg.vehicle)
        for name in SERVICE_NAMES:
            bus = loop.bus(name, keys, links=vcfg.links, bus_cfg=vcfg.bus, link_seed=link_seed(vcfg.seed, k))
            build_service(name, bus, vcfg, vehicle=k, fleet=n)
            buses.append(bus)
    prof = cProfile.Profile() if profile else None
    wall0, cpu0 = time.perf_counter(), time.process_time()
    if prof is not None:
        prof.enable()
    loop.run_until(seconds)
    if prof is not None:
        prof.disable()
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    text = ""
    if prof is not None:
        out = io.StringIO()
        pstats.Stats(prof, stream=out).sort_stats("tottime").print_stats(15)
        text = out.getvalue()
    return SimStep(n, seconds, wall, cpu, sum(b.published for b in buses)), text


def measure_split(n: int, workers: int, seconds: float = 10.0, cfg: StackConfig | None = None) -> SplitStep:
    """Fly n vehicles `seconds` simulated s over `workers` processes (simulate_fleet); the whole call timed."""
    from uwbquad.flight.sim import simulate_fleet

    fleet_cfg = grid_fleet(cfg or StackConfig(), n)
    wall0 = time.perf_counter()
    simulate_fleet(fleet_cfg, seconds, record_rows=False, workers=workers)
    return SplitStep(n, workers, seconds, time.perf_counter() - wall0)


def measure_split_start(workers: int, cfg: StackConfig | None = None) -> tuple[float, float]:
    """Wall s of a `workers`-vehicle flight of one UWB period over `workers` processes: the first in
    this process (the forkserver starts), then once more (a new pool of forks)."""
    base = cfg or StackConfig()
    period = 1.0 / base.uwb.rate_hz
    first, again = (measure_split(workers, workers, period, base).wall_s for _ in range(2))
    return first, again


def run_fleet(steps: tuple[int, ...] = STEPS, sim_steps: tuple[int, ...] = SIM_STEPS, *, window: float = WINDOW,
              sim_seconds: float = 10.0, profile: bool = False, zenoh: bool = True,
              cfg: StackConfig | None = None, workers: int | None = None) -> FleetResults:
    """(a) zenoh steps until one does not hold, (b) deterministic steps, each on one process and over
    `workers` (default os.cpu_count(); fewer than 2: one process only), alternated; the profile of the
    one-process GOAL_SIM_N deterministic flight when asked or when both fall short of GOAL_SIM_SPEED."""
    for n in (*steps, *sim_steps):
        VEHICLES.check("bench fleet steps", n)
    load_before = os.getloadavg()[0]
    zsteps: list[ZenohStep] = []
    if zenoh:
        for n in steps:
            step = measure_zenoh(n, window, cfg)
            if not step.holds:  # a shared machine: fly it once more, keep the better flight
                again = measure_zenoh(n, window, cfg)
                better = min((step, again), key=lambda s: (s.periods_missed, s.fix_to_cmd_p99_ms))
                step = replace(better, tries=2)
            log.info("bench fleet: zenoh N=%d holds=%s missed=%d p99=%.1f ms", n, step.holds,
                     step.periods_missed, step.fix_to_cmd_p99_ms)
            zsteps.append(step)
            if not step.holds:
                break
    ssteps: list[SimStep] = []
    splits: list[SplitStep] = []
    text = ""
    workers = (os.cpu_count() or 1) if workers is None else workers
    start = measure_split_start(workers, cfg) if workers > 1 and sim_steps else (math.nan, math.nan)
    for n in sim_steps:
        timed, _ = measure_sim(n, sim_seconds, cfg)
        ssteps.append(timed)
        if workers > 1:
            splits.append(measure_split(n, workers, sim_seconds, cfg))
    res = FleetResults(tuple(zsteps), tuple(ssteps), "", os.cpu_count() or 0, load_before, os.getloadavg()[0],
                       tuple(splits), start)
    speed, _ = res.sim_goal
    if profile or speed < GOAL_SIM_SPEED:
        _, text = measure_sim(GOAL_SIM_N, min(sim_seconds, 5.0), cfg, profile=True)
    return replace(res, profile=text)


def fleet_json(res: FleetResults) -> dict[str, object]:
    data: dict[str, object] = json_safe(res)
    data["zenoh_largest_holding"] = res.zenoh_largest_holding
    data["goals"] = {"zenoh_n": GOAL_ZENOH_N, "sim_n": GOAL_SIM_N, "sim_speed": GOAL_SIM_SPEED}
    speed, where = res.sim_goal
    data["sim_speed_at_goal_n"] = speed  # the faster of one process and the worker processes
    data["sim_goal_flown_on"] = where
    data["sim_speed_at_goal_n_one_process"] = res.sim_speed_at(GOAL_SIM_N)
    data["sim_speed_at_goal_n_split"] = res.split_speed_at(GOAL_SIM_N)
    return data


def write_json(res: FleetResults, path: Path) -> None:
    path.write_text(json.dumps(fleet_json(res), indent=2, sort_keys=True) + "\n")


def _goal(ok: bool) -> str:
    return "met" if ok else "NOT met"


def report(res: FleetResults) -> str:
    lines = [f"bench fleet on {res.cores} cores (1-min load {res.load_before:.1f} before, {res.load_after:.1f} after)",
             ""]
    if res.zenoh:
        names = [*SERVICE_NAMES, "router"]
        lines.append("(a, c) real time over zenoh: router + 4 service processes, each hosting every vehicle")
        head = (f"{'N':>4} {'tries':>5} {'holds':>5} {'missed':>7} {'of':>6} {'p50 ms':>7} {'p99 ms':>7} "
                f"{'ctl p99':>7} " + " ".join(f"{n[:5] + ' %':>8}" for n in names) + f" {'CPU %':>7} {'msg/s':>8}")
        lines.append(head)
        for s in res.zenoh:
            lines.append(f"{s.n:>4} {s.tries:>5} {('yes' if s.holds else 'no'):>5} {s.periods_missed:>7} "
                         f"{s.periods_expected:>6} {s.fix_to_cmd_p50_ms:>7.1f} {s.fix_to_cmd_p99_ms:>7.1f} "
                         f"{s.computed_p99_ms:>7.1f} "
                         + " ".join(f"{s.cpu_percent.get(n, math.nan):>8.0f}" for n in names)
                         + f" {s.cpu_total:>7.0f} {s.published_per_s:>8.0f}")
        lines.append(f"holding: no UWB period missed and fix-to-command p99 (to arrival here) <= one UWB period "
                     f"({res.zenoh[0].uwb_period_ms:.0f} ms); ctl p99: to the command's own stamp (the chain "
                     "without the last hop); CPU in % of one core over the window")
        lines.append("")
    if res.sim:
        split = {s.n: s for s in res.sim_split}
        workers = res.sim_split[0].workers if res.sim_split else 0
        lines.append("(b, c) deterministic transport: one process (the loop's run), and the same flights over "
                     + (f"{workers} worker processes (the whole call)" if workers else "worker processes: not flown"))
        lines.append(f"{'N':>4} {'sim s/wall s':>12} {'vehicle-s/wall s':>16} {'sim s/CPU s':>11} {'msg/sim s':>10}"
                     + (f" {f'{workers} procs':>8} {'vehicle-s/wall s':>16}" if workers else ""))
        for sim in res.sim:
            line = (f"{sim.n:>4} {sim.speed:>12.2f} {sim.speed * sim.n:>16.1f} {sim.seconds / sim.cpu_s:>11.2f} "
                    f"{sim.published_per_sim_s:>10.0f}")
            if sim.n in split:
                line += f" {split[sim.n].speed:>8.2f} {split[sim.n].speed * sim.n:>16.1f}"
            lines.append(line)
        if workers:
            first, again = res.split_start_s
            lines.append(f"{workers} procs: sim s per wall s of simulate_fleet(workers={workers}), start-up included "
                         f"(N < {workers}: one worker per vehicle; N = 1: this process); the workers' start-up (a "
                         f"flight of one UWB period): {first:.2f} s the first in this process, {again:.2f} s later")
        lines.append("")
    largest = res.zenoh_largest_holding
    speed, where = res.sim_goal
    if res.zenoh:
        lines.append(f"goal: largest N holding real time over zenoh >= {GOAL_ZENOH_N}: measured {largest} "
                     f"(steps tried {', '.join(str(s.n) for s in res.zenoh)}) -> {_goal(largest >= GOAL_ZENOH_N)}")
    lines.append(f"goal: N = {GOAL_SIM_N} on the deterministic transport at >= {GOAL_SIM_SPEED:g}x: measured "
                 f"{speed:.2f}x -> {_goal(speed >= GOAL_SIM_SPEED)} (the faster flight: {where})")
    if res.profile:
        lines += ["", f"profile of the deterministic N = {GOAL_SIM_N} flight (top functions by own time):",
                  res.profile.strip()]
    return "\n".join(lines)
