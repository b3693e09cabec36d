"""`uwbquad bench perf`: end-to-end speed, each figure next to its goal, measured in one run.

- deterministic speed: simulated seconds per wall second (and per CPU second) of a 60 s flight of the
  full graph at the default configuration, in this process (one core); goal GOAL_SIM_SPEED;
- `uwbquad bench paper` at its defaults (30 seeds, deterministic transport) on two worker processes,
  timed as a command (a subprocess: start-up, flights, analysis, figures and files); goal GOAL_PAPER_WALL_S;
- chain latency over zenoh, services as separate processes through a router: from a UWB fix's stamp to
  the command computed from it arriving at a subscriber beside the plant, against one raw zenoh hop
  between two other processes through the same router, measured in the same window (so both see the
  same load); goal GOAL_CHAIN_VS_HOP_P99 on the ratio of the p99s;
- secondary: one multilateration with 6 anchors, and one predict+update of our KF, MCC-KF and gated
  KF against filterpy's KalmanFilter on the same data (only when filterpy, a test extra, is installed).

Results are frozen dataclasses (`PerfResults`); `report` renders them as text.
"""

from __future__ import annotations

import importlib.util
import json
import logging
import math
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import timeit
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from uwbquad.bench.montecarlo import check_output_dir
from uwbquad.bench.paper import json_safe
from uwbquad.common.config import EstimatorConfig, StackConfig, UwbConfig
from uwbquad.common.vocabulary import EstimatorKind

log = logging.getLogger(__name__)

GOAL_SIM_SPEED = 150.0        # simulated s per wall s, one 60 s flight on one core
GOAL_PAPER_WALL_S = 30.0      # s, default `bench paper` on two cores
GOAL_CHAIN_VS_HOP_P99 = 3.0   # chain p99 / raw hop p99
GOAL_MULTILATERATION_US = 50.0
PAPER_JOBS = 2
SIM_SECONDS = 60.0
CHAIN_WARM_UP = 5.0  # s of bus time before chain samples count (start-up transients)
HOP_PERIOD = 0.01    # s between two raw-hop samples


@dataclass(frozen=True)
class SimSpeed:
    """One deterministic flight of `seconds` simulated s; the best of `runs` (the least disturbed
    by other load), wall and CPU time in s."""

    seconds: float
    runs: int
    wall_s: float
    cpu_s: float

    @property
    def per_wall_s(self) -> float:
        return self.seconds / self.wall_s

    @property
    def per_cpu_s(self) -> float:
        return self.seconds / self.cpu_s


@dataclass(frozen=True)
class PaperTiming:
    """`uwbquad bench paper --seeds N --jobs J` as a command: its wall time (s), and from its
    results.json the flights' own wall time and the mean CPU time of one flight."""

    seeds: int
    jobs: int
    flights: int
    command_wall_s: float
    flights_wall_s: float
    flight_cpu_s_mean: float
    default: bool  # the default seed count (else --quick's)


@dataclass(frozen=True)
class Latency:
    """Percentiles of a latency sample, microseconds."""

    median_us: float
    p99_us: float
    n: int

    @classmethod
    def of(cls, seconds: list[float]) -> Latency:
        if not seconds:
            return cls(math.nan, math.nan, 0)
        a = np.array(seconds) * 1e6
        return cls(float(np.median(a)), float(np.percentile(a, 99)), len(a))


@dataclass(frozen=True)
class ChainLatency:
    chain: Latency
    raw_hop: Latency
    seconds: float  # s of measurement window

    @property
    def p99_ratio(self) -> float:
        return self.chain.p99_us / self.raw_hop.p99_us if self.raw_hop.p99_us > 0 else math.nan


@dataclass(frozen=True)
class StepTimes:
    """One predict+update, microseconds (median over batches of the mean per call)."""

    mcc_kf_us: float
    kf_us: float
    gated_kf_us: float
    filterpy_kf_us: float


@dataclass(frozen=True)
class PerfResults:
    sim: SimSpeed
    paper: PaperTiming | None
    chain: ChainLatency
    multilateration_us: float
    filters: StepTimes | None  # None when filterpy is not installed
    filters_note: str = ""
    load_before: float = math.nan  # 1-minute load average when the run started and ended: other work
    load_after: float = math.nan   # on the machine slows every figure here
    cores: int = 0


def _per_call_us(fn: Callable[[], object], number: int, repeat: int) -> float:
    """Median over `repeat` batches of the mean time of one call, in microseconds."""
    times = timeit.repeat(fn, number=number, repeat=repeat)
    return statistics.median(times) / number * 1e6


def measure_sim_speed(seconds: float = SIM_SECONDS, runs: int = 3) -> SimSpeed:
    """The best of `runs` deterministic flights of the default configuration (after a 1 s warm-up
    flight that takes imports and first-call costs out of the measurement)."""
    from uwbquad.flight.sim import simulate

    simulate(StackConfig(), 1.0)
    walls, cpus = [], []
    for _ in range(runs):
        t0, c0 = time.perf_counter(), time.process_time()
        simulate(StackConfig(), seconds)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return SimSpeed(seconds, runs, min(walls), min(cpus))


def measure_paper(seeds: int | None, jobs: int = PAPER_JOBS) -> PaperTiming:
    """`uwbquad bench paper` (default seeds when `seeds` is None) as a subprocess, into a temporary folder."""
    from uwbquad.bench.paper import DEFAULT_SEEDS

    n = DEFAULT_SEEDS if seeds is None else seeds
    with tempfile.TemporaryDirectory(prefix="uwbquad-perf-paper-") as tmp:
        cmd = [sys.executable, "-m", "uwbquad.app.cli", "--log-level", "WARNING", "bench", "paper",
               "--seeds", str(n), "--jobs", str(jobs), "--out", tmp]
        t0 = time.perf_counter()
        done = subprocess.run(cmd, capture_output=True, text=True, check=False)
        wall = time.perf_counter() - t0
        if done.returncode != 0:
            raise RuntimeError(f"bench paper failed ({done.returncode}): {done.stderr.strip()[-2000:]}")
        saved = json.loads((Path(tmp) / "results.json").read_text())
    t = saved["timing"]
    return PaperTiming(n, jobs, int(t["flights"]), wall, float(t["wall_s"]), float(t["flight_cpu_s_mean"]),
                       default=seeds is None)


def measure_multilateration(number: int, repeat: int) -> float:
    from uwbquad.services.uwb.multilateration import Multilaterator

    anchors = np.array([a.position for a in UwbConfig().anchors])
    rng = np.random.default_rng(1)
    tag = np.array([2.0, 4.0, 1.0])
    ranges = np.linalg.norm(anchors - tag, axis=1)[None, :] + rng.normal(0, 0.05, size=(number, len(anchors)))
    valid = np.ones(len(anchors), dtype=bool)
    solver = Multilaterator(anchors, "3d")
    counter = [0]

    def solve() -> None:
        k = counter[0] % number
        solver.solve(ranges[k], valid)
        counter[0] = k + 1

    return _per_call_us(solve, number, repeat)


def _estimator_data(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """n (u, y) pairs around the paper's hover, with 5% zero fixes."""
    u = rng.normal(0.0, 0.05, size=(n, 3))
    y = np.column_stack([rng.normal(0, 0.01, n), rng.normal(0, 0.01, n), rng.normal(0, 0.01, n),
                         rng.normal(2.0, 0.05, n), rng.normal(4.0, 0.05, n)])
    y[rng.random(n) < 0.05, 3:] = 0.0
    return u, y


def filterpy_available() -> bool:
    return importlib.util.find_spec("filterpy") is not None


def measure_filters(number: int, repeat: int) -> StepTimes:
    """Our filters' step against filterpy's KalmanFilter predict+update on the same data (needs filterpy)."""
    from filterpy.kalman import KalmanFilter as FilterpyKF

    from uwbquad.common.model import measurement_matrix
    from uwbquad.services.estimator.core import EstimatorCore
    from uwbquad.services.estimator.filters import GatedKalmanFilter, KalmanFilter, LinearModel, MccKalmanFilter

    cfg = EstimatorConfig(kind=EstimatorKind.MCC_KF)  # the paper's filters (the stack default is range_mcc)
    model: LinearModel = EstimatorCore(cfg).model
    u, y = _estimator_data(number, np.random.default_rng(0))
    x0 = np.array(cfg.initial_state)
    P0 = cfg.p0 * np.eye(10)

    def ours(filt: KalmanFilter) -> Callable[[], None]:
        belief = [x0.copy(), P0.copy()]
        counter = [0]

        def step() -> None:
            k = counter[0] % number
            belief[0], belief[1], _ = filt.step(belief[0], belief[1], u[k], y[k])
            counter[0] = k + 1
        return step

    mcc_us = _per_call_us(ours(MccKalmanFilter(model, cfg.sigma)), number, repeat)
    kf_us = _per_call_us(ours(KalmanFilter(model)), number, repeat)
    gated_us = _per_call_us(ours(GatedKalmanFilter(model, cfg.gate_probability)), number, repeat)

    fp = FilterpyKF(dim_x=10, dim_z=5, dim_u=3)
    fp.F, fp.B, fp.H = np.array(model.Phi), np.array(model.Gamma), measurement_matrix()
    fp.Q, fp.R = np.array(model.Q), np.array(model.R)
    fp.x, fp.P = x0.reshape(10, 1).copy(), P0.copy()
    counter = [0]

    def filterpy_step() -> None:
        k = counter[0] % number
        fp.predict(u=u[k].reshape(3, 1))
        fp.update(y[k].reshape(5, 1))
        counter[0] = k + 1

    return StepTimes(mcc_us, kf_us, gated_us, _per_call_us(filterpy_step, number, repeat))


_HOP_PUBLISHER = """
import sys, time, struct, zenoh
from uwbquad.common.bus.zenoh_config import make_config
conf = make_config(mode="client", connect=[sys.argv[1]], wait_for_router=True)
with zenoh.open(conf) as s:
    pub = s.declare_publisher(sys.argv[2], congestion_control=zenoh.CongestionControl.BLOCK)
    time.sleep(1.0)
    end = time.time() + float(sys.argv[3])
    while time.time() < end:
        pub.put(struct.pack("<d", time.time()) + bytes(192))
        time.sleep(float(sys.argv[4]))
"""


def measure_chain(seconds: float) -> ChainLatency:
    """Router and services as processes at time scale 1; fix stamp -> command arrival here, and in the
    same window a raw hop (200-byte messages every HOP_PERIOD s) between a publisher process and a
    subscriber in this process, through the same router."""
    import struct

    import zenoh

    from uwbquad.common.bus.zenoh_bus import ZenohBus
    from uwbquad.common.bus.zenoh_config import make_config
    from uwbquad.common.keys import Keys, Topic
    from uwbquad.common.messages import Command
    from uwbquad.flight.inprocess import free_tcp_port
    from uwbquad.services.graph import SERVICE_NAMES

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    root = f"bench/{int(time.time())}"
    hop_key = f"{root}/rawhop"
    cfg_path = Path(tempfile.gettempdir()) / f"uwbquad-bench-{int(time.time())}.json"
    cfg_path.write_text(json.dumps({"root": root}))
    epoch = time.time()
    base = [sys.executable, "-m", "uwbquad.app.cli", "--log-level", "WARNING"]
    router = subprocess.Popen([*base, "router", "--listen", endpoint])
    procs = [subprocess.Popen([*base, "run", name, "--connect", endpoint, "--config", str(cfg_path),
                               "--epoch", repr(epoch)]) for name in SERVICE_NAMES]
    chain: list[float] = []
    hop: list[float] = []
    publisher: subprocess.Popen[bytes] | None = None
    try:
        conf = make_config(mode="client", connect=[endpoint], wait_for_router=True)
        with ZenohBus("bench", Keys(root, "uav0"), conf=conf, epoch=epoch) as bus:
            def on_cmd(cmd: Command) -> None:
                if cmd.fix_stamp >= 0 and bus.now() > CHAIN_WARM_UP:
                    chain.append(bus.now() - cmd.fix_stamp)

            def on_hop(sample: zenoh.Sample) -> None:  # zenoh's thread, as a raw subscriber sees it
                if bus.now() > CHAIN_WARM_UP:
                    hop.append(time.time() - struct.unpack("<d", bytes(sample.payload.to_bytes())[:8])[0])

            bus.subscribe(Topic.CMD, Command, on_cmd)
            hop_sub = bus.session.declare_subscriber(hop_key, on_hop)
            publisher = subprocess.Popen([sys.executable, "-c", _HOP_PUBLISHER, endpoint, hop_key,
                                          repr(seconds + CHAIN_WARM_UP), repr(HOP_PERIOD)])
            stop = threading.Event()
            timer = threading.Timer(seconds + CHAIN_WARM_UP, stop.set)
            timer.start()
            try:
                bus.spin(stop)
            finally:
                timer.cancel()
                hop_sub.undeclare()
    finally:
        for p in (*procs, router, *((publisher,) if publisher else ())):
            p.terminate()
        for p in (*procs, router, *((publisher,) if publisher else ())):
            p.wait(timeout=10)
        cfg_path.unlink(missing_ok=True)
    return ChainLatency(Latency.of(chain), Latency.of(hop), seconds)


def run_perf(quick: bool = False, json_out: Path | None = None, *, paper: bool = True) -> PerfResults:
    """Every measurement of the module docstring; `quick`: fewer repetitions, a shorter chain window
    and a 4-seed `bench paper`; `paper=False` skips the `bench paper` timing. Writes the results as
    JSON to `json_out` when given (its folder is checked first)."""
    if json_out is not None:
        check_output_dir(json_out.parent)
    load_before = os.getloadavg()[0]
    number, repeat = (300, 5) if quick else (2000, 9)
    log.info("perf: deterministic %.0f s flight", SIM_SECONDS)
    sim = measure_sim_speed(runs=1 if quick else 3)
    log.info("perf: multilateration")
    ml = measure_multilateration(number, repeat)
    filters: StepTimes | None = None
    note = ""
    if filterpy_available():
        log.info("perf: filter steps against filterpy")
        filters = measure_filters(number, repeat)
    else:
        note = "filterpy not installed (a test extra: pip install -e '.[test]'): filter step comparison skipped"
    log.info("perf: chain latency over zenoh processes")
    chain = measure_chain(10.0 if quick else 30.0)
    paper_t: PaperTiming | None = None
    if paper:
        log.info("perf: bench paper on %d workers", PAPER_JOBS)
        paper_t = measure_paper(4 if quick else None)
    res = PerfResults(sim, paper_t, chain, ml, filters, note, load_before, os.getloadavg()[0], os.cpu_count() or 0)
    if json_out is not None:
        json_out.write_text(json.dumps(perf_json(res), indent=2, sort_keys=True) + "\n")
    return res


def perf_json(res: PerfResults) -> dict[str, object]:
    doc = dict(json_safe(res))
    doc["derived"] = {"sim_speed": res.sim.per_wall_s, "sim_speed_cpu": res.sim.per_cpu_s,
                      "chain_p99_vs_hop_p99": res.chain.p99_ratio}
    return doc


def _goal(ok: bool) -> str:
    return "met" if ok else "NOT met"


def report(res: PerfResults) -> str:
    """The lines `uwbquad bench perf` prints."""
    s = res.sim
    lines = [f"deterministic {s.seconds:.0f} s flight (best of {s.runs}): {s.wall_s:.2f} s wall = "
             f"{s.per_wall_s:.0f} simulated s per wall s (goal >= {GOAL_SIM_SPEED:.0f}: "
             f"{_goal(s.per_wall_s >= GOAL_SIM_SPEED)}); {s.cpu_s:.2f} s CPU = {s.per_cpu_s:.0f} per CPU s"]
    if res.paper is not None:
        p = res.paper
        which = "default" if p.default else "quick, not the default"
        lines.append(f"bench paper, {p.seeds} seeds ({which}), {p.flights} flights on {p.jobs} workers: "
                     f"{p.command_wall_s:.1f} s wall for the command (goal <= {GOAL_PAPER_WALL_S:.0f}: "
                     f"{_goal(p.command_wall_s <= GOAL_PAPER_WALL_S) if p.default else 'n/a'}); flights "
                     f"{p.flights_wall_s:.1f} s, one flight {p.flight_cpu_s_mean:.2f} s CPU")
    c, h = res.chain.chain, res.chain.raw_hop
    lines += [f"chain fix -> estimate -> cmd over zenoh processes: median {c.median_us:.0f} us, "
              f"p99 {c.p99_us:.0f} us (n={c.n})",
              f"raw zenoh hop through the same router, same window: median {h.median_us:.0f} us, "
              f"p99 {h.p99_us:.0f} us (n={h.n})",
              f"chain p99 / hop p99 = {res.chain.p99_ratio:.1f} (goal <= {GOAL_CHAIN_VS_HOP_P99:.0f}: "
              f"{_goal(res.chain.p99_ratio <= GOAL_CHAIN_VS_HOP_P99)})",
              f"multilateration, 6 anchors, 3D: {res.multilateration_us:.1f} us "
              f"(goal < {GOAL_MULTILATERATION_US:.0f} us)"]
    if res.filters is not None:
        f = res.filters
        lines.append(f"filter step (10 states, 5 measurements): MCC-KF {f.mcc_kf_us:.1f} us, KF {f.kf_us:.1f} us, "
                     f"gated KF {f.gated_kf_us:.1f} us; filterpy KF {f.filterpy_kf_us:.1f} us "
                     f"(MCC-KF / filterpy = {f.mcc_kf_us / f.filterpy_kf_us:.2f})")
    else:
        lines.append(f"filter step: {res.filters_note}")
    lines.append(f"load average {res.load_before:.1f} at the start, {res.load_after:.1f} at the end, on {res.cores} "
                 "cores: work beside this run slows every figure above")
    return "\n".join(lines)

