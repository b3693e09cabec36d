"""Monte Carlo machinery shared by the benchmarks: a flight is a (StackConfig, seconds) pair flown on
the deterministic transport (`flight.sim.simulate`) or on the in-process zenoh stack; many flights
run in parallel on an executor (bench.executors: the local process pool or a Dask cluster; jobs
and results are plain picklable data, `fly` a top-level function). A
flight's result (`Outcome`) and a batch's timing (`Timing`) are frozen dataclasses.

Paired common random numbers: flights that differ only in estimator (or in any setting) but share
`cfg.seed` see the same noise draws, because every core draws a fixed number of randoms per step.
"""

from __future__ import annotations

import importlib.metadata
import logging
import math
import platform
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from uwbquad.bench.executors import Executor, LocalPool, default_jobs
from uwbquad.common.config import StackConfig
from uwbquad.common.errors import ConfigError
from uwbquad.flight.recorder import COLUMNS, summarize

log = logging.getLogger(__name__)



class Transport(StrEnum):
    """How a benchmark flies the graph: `flight.sim.simulate`, or the services on in-process zenoh."""

    DETERMINISTIC = "deterministic"
    ZENOH = "zenoh"


TRANSPORTS = tuple(str(t) for t in Transport)
# The columns a flight keeps for figures (Figures 4-5: x, y, psi against time).
SERIES = ("t", "true_x", "true_y", "true_psi", "est_x", "est_y", "est_psi", "fix_x", "fix_y", "mcc_weight")


def occlusion_time(cfg: StackConfig) -> float | None:
    """When the first anchor is covered (s): the first occluding event of the schedule, 0 if an anchor
    is occluded from the start, None if none ever is."""
    if cfg.uwb.occluded:
        return 0.0
    times = [ev.t for ev in cfg.uwb.occlusion_schedule if ev.occluded]
    return min(times) if times else None

# Numerical failures of a flight that has run away: recorded as a diverged flight, never hidden.
_NUMERIC_FAILURES = (np.linalg.LinAlgError, FloatingPointError, OverflowError)


@dataclass(frozen=True)
class Flight:
    """One flight to fly. `key` names what it belongs to (e.g. (row, scenario, estimator))."""

    key: tuple[str, ...]
    cfg: StackConfig
    seconds: float
    keep_series: bool = False
    transport: Transport = Transport.DETERMINISTIC
    time_scale: float = 4.0  # zenoh only: bus time runs this many times faster than the wall clock

    def __post_init__(self) -> None:
        if not self.seconds > 0:
            raise ConfigError(f"flight seconds must be > 0, got {self.seconds!r}")
        if self.transport not in TRANSPORTS:
            raise ConfigError(f"transport must be one of {TRANSPORTS}, got {self.transport!r}")
        object.__setattr__(self, "transport", Transport(self.transport))
        if not self.time_scale > 0:
            raise ConfigError(f"time_scale must be > 0, got {self.time_scale!r}")


@dataclass(frozen=True)
class Outcome:
    """What a flight gave: the recorder's summary over the whole flight and after the occlusion
    (mse_est_vs_ref m^2, mse_true_vs_ref m^2, rmse_est_vs_true m, mean_mcc_weight, diverged, ...),
    the dropped-message counts, the worker's wall time (s), the kept series, or the numerical error
    that ended the flight."""

    key: tuple[str, ...]
    seed: int
    summary: dict[str, Any]
    after_occlusion: dict[str, Any]
    dropped: dict[str, dict[str, int]]
    wall: float
    sim_seconds: float
    series: np.ndarray | None = None
    cpu: float = math.nan  # s of this process's CPU time (robust to other load on the machine)
    error: str | None = None

    @property
    def diverged(self) -> bool:
        return self.error is not None or bool(self.summary.get("diverged", True))

    def metric(self, name: str) -> float:
        value = self.summary.get(name, math.nan)
        return float(value) if value is not None else math.nan

    @property
    def dropped_total(self) -> int:
        return sum(sum(c.values()) for c in self.dropped.values())


def fly(flight: Flight) -> Outcome:
    """Fly one flight in this process. Top-level so worker processes can unpickle it."""
    t0 = time.perf_counter()
    c0 = time.process_time()
    data: np.ndarray | None = None
    dropped: dict[str, dict[str, int]] = {}
    services: dict[str, Any] = {}
    error: str | None = None
    try:
        if flight.transport == "deterministic":
            from uwbquad.flight.sim import simulate

            result = simulate(flight.cfg, flight.seconds)
            data, dropped, services = result.data, result.dropped, result.services
        else:
            data, dropped, services = fly_zenoh(flight.cfg, flight.seconds, flight.time_scale)
    except _NUMERIC_FAILURES as exc:
        error = f"{type(exc).__name__}: {exc}"
        log.warning("flight %s seed %d failed numerically: %s", flight.key, flight.cfg.seed, error)
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0
    if data is None:
        summary: dict[str, Any] = {"samples": 0, "diverged": True, "reason": error}
        after: dict[str, Any] = dict(summary)
        series = None
    else:
        summary = summarize(data)
        summary.update(pacing(data[:, COLUMNS.index("t")]))
        summary["relocks"] = relocks(services)
        t_occ = occlusion_time(flight.cfg)
        after = summarize(data, t_from=t_occ) if t_occ is not None and 0 < t_occ < flight.seconds else {}
        idx = [COLUMNS.index(c) for c in SERIES]
        series = data[:, idx].astype(np.float32) if flight.keep_series else None
    return Outcome(flight.key, flight.cfg.seed, summary, after, dropped, wall, flight.seconds, series=series,
                   error=error, cpu=cpu)


def relocks(services: dict[str, Any]) -> float:
    """How often the estimator re-initialised at the fix after the MCC-KF locked out (NaN when the
    estimator does not count them)."""
    core = getattr(services.get("estimator"), "core", None)
    n = getattr(core, "relocks", None)
    return float(n) if isinstance(n, int) else math.nan


LATE_FACTOR = 1.5  # an estimate more than this many nominal periods after the previous one came late


def pacing(t: np.ndarray) -> dict[str, float]:
    """How regularly the estimates came (s of bus time): the largest interval between two, and the
    fraction of intervals longer than LATE_FACTOR times the median one. On the deterministic
    transport these are the UWB period and 0; on zenoh they show when the machine could not keep up."""
    if len(t) < 2:
        return {"estimate_interval_max": math.nan, "late_estimate_fraction": math.nan}
    dt = np.diff(t)
    return {"estimate_interval_max": float(np.max(dt)),
            "late_estimate_fraction": float(np.mean(dt > LATE_FACTOR * np.median(dt)))}


ZENOH_WARM_UP = 0.5  # s of simulated time flown on the deterministic transport first
ZENOH_START_MARGIN = 1.0  # s of wall time to build and start the nodes before the mission starts


def fly_zenoh(cfg: StackConfig, seconds: float,
              time_scale: float) -> tuple[np.ndarray, dict[str, dict[str, int]], dict[str, Any]]:
    """Fly cfg on real zenoh in this process: `flight.inprocess.start_stack` (a router on a free
    127.0.0.1 port, one client session per service and one for a FlightRecorder, each bus spinning
    in its own thread), bus time scaled by `time_scale`, the mission starting at bus time 0 once
    every node is built. Returns the recorder's rows, the drop counts and the service objects (as
    flight.sim.simulate does)."""
    from uwbquad.common.bus.sim_bus import SimLoop
    from uwbquad.common.keys import Keys, Topic
    from uwbquad.common.messages import Setpoint
    from uwbquad.flight.inprocess import start_stack
    from uwbquad.flight.recorder import FlightRecorder
    from uwbquad.services.graph import SERVICE_NAMES, build_service

    # Build and fly the graph briefly on a throwaway deterministic loop, so every first-use cost
    # (imports, caches) is paid before the real flight's clock runs.
    warm = SimLoop(cfg.seed)
    for name in SERVICE_NAMES:
        build_service(name, warm.bus(name, Keys(cfg.root, cfg.vehicle), bus_cfg=cfg.bus), cfg)
    warm.run_until(ZENOH_WARM_UP)

    reference = cfg.controller.reference
    with start_stack(cfg, time_scale=time_scale, lead=ZENOH_START_MARGIN,
                     observers={"recorder": lambda bus: FlightRecorder(bus, reference)}) as stack:
        clock = stack.nodes["recorder"].bus
        recorder: FlightRecorder = stack.nodes["recorder"].service
        clock.publish(Topic.SETPOINT, Setpoint(stamp=clock.now(), reference=list(reference)))
        if clock.mission_time() > 0:
            log.warning("zenoh flight: the nodes took longer than %.1f s to start; they joined the mission "
                        "%.2f s of bus time late", ZENOH_START_MARGIN, clock.mission_time())
        while (left := (seconds - clock.mission_time()) / time_scale) > 0:
            time.sleep(min(left, 0.5))
        services = {n: stack.nodes[n].service for n in SERVICE_NAMES}
        dropped = {n: stack.nodes[n].bus.drop_counts() for n in SERVICE_NAMES}
    data = recorder.array()
    t = data[:, COLUMNS.index("t")] if len(data) else data
    return (data[t <= seconds] if len(data) else data), dropped, services


class Progress:
    """A one-line progress report on stderr: done/total, elapsed, and an estimate of the rest.
    On a terminal the line is redrawn; otherwise a line is written at every tenth of the work."""

    def __init__(self, total: int, label: str, stream: TextIO | None = None) -> None:
        self.total = total
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.done = 0
        self.t0 = time.perf_counter()
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._next_tenth = 1

    def update(self, n: int = 1, note: str = "") -> None:
        self.done += n
        if self._tty:
            self.stream.write("\r" + self._line(note) + "\x1b[K")
            self.stream.flush()
        elif self.total and self.done * 10 >= self._next_tenth * self.total:
            self._next_tenth = self.done * 10 // self.total + 1
            self.stream.write(self._line(note) + "\n")
            self.stream.flush()

    def _line(self, note: str) -> str:
        elapsed = time.perf_counter() - self.t0
        rest = elapsed / self.done * (self.total - self.done) if self.done else math.nan
        tail = f"  {note}" if note else ""
        return f"[{self.label}] {self.done}/{self.total} flights  {elapsed:6.1f} s  (about {rest:5.0f} s left){tail}"

    def close(self) -> None:
        if self._tty:
            self.stream.write("\n")
            self.stream.flush()


def check_run(seeds: int, seconds: float, jobs: int) -> None:
    """Refuse, before anything flies, a Monte Carlo run that cannot give an interval or cannot run."""
    if seeds < 2:
        raise ConfigError(f"--seeds must be >= 2 for an interval over seeds, got {seeds}")
    if not (math.isfinite(seconds) and seconds > 0):
        raise ConfigError(f"--seconds must be a finite number > 0, got {seconds}")
    if jobs < 1:
        raise ConfigError(f"--jobs must be >= 1, got {jobs}")


def run_flights(flights: Sequence[Flight], jobs: int | None = None, *, label: str = "flights",
                progress: bool = True, executor: Executor | None = None) -> list[Outcome]:
    """Fly every flight on `executor` (default: the local pool of `jobs` worker processes, one per core
    when None); results in the order of `flights`. A flight that fails numerically comes back
    diverged with its error."""
    ex = executor if executor is not None else LocalPool(default_jobs() if jobs is None else jobs)
    bar = Progress(len(flights), label) if progress else None
    diverged = 0

    def done(o: Outcome) -> None:
        nonlocal diverged
        diverged += o.diverged
        if bar:
            bar.update(1, f"{diverged} diverged" if diverged else "")

    out = ex.map(fly, flights, done)
    if bar:
        bar.close()
    return out


@dataclass(frozen=True)
class Timing:
    """Wall time of a batch (s, start-up and every worker included) and what it bought; the
    flight_* figures are measured inside one worker (cpu: that process's CPU time, unaffected by
    other load on the machine)."""

    wall_s: float
    flights: int
    simulated_s: float
    simulated_s_per_wall_s: float
    flight_wall_s_mean: float
    flight_wall_s_median: float
    flight_wall_s_max: float
    flight_cpu_s_mean: float
    jobs: int
    where: str = "local process pool"  # bench.executors: the local pool or the Dask cluster the flights ran on

    @classmethod
    def of(cls, wall: float, outcomes: Sequence[Outcome], jobs: int, where: str = "local process pool") -> Timing:
        w = np.array([o.wall for o in outcomes] or [math.nan])
        cpus = [o.cpu for o in outcomes]
        sim = float(sum(o.sim_seconds for o in outcomes))
        return cls(wall_s=wall, flights=len(outcomes), simulated_s=sim,
                   simulated_s_per_wall_s=sim / wall if wall > 0 else math.nan,
                   flight_wall_s_mean=float(np.mean(w)), flight_wall_s_median=float(np.median(w)),
                   flight_wall_s_max=float(np.max(w)),
                   flight_cpu_s_mean=float(np.mean(cpus)) if cpus else math.nan, jobs=jobs, where=where)


def timed_run(flights: Sequence[Flight], jobs: int, label: str, progress: bool = True,
              executor: Executor | None = None) -> tuple[list[Outcome], Timing]:
    """run_flights, timed; with an executor, its workers are the run's jobs."""
    t0 = time.perf_counter()
    outcomes = run_flights(flights, jobs, label=label, progress=progress, executor=executor)
    where = executor.where if executor is not None else LocalPool.where
    return outcomes, Timing.of(time.perf_counter() - t0, outcomes, executor.workers if executor else jobs, where)


def workers_text(t: Timing) -> str:
    """"2 worker(s)", and where they were when not in the local pool."""
    return f"{t.jobs} worker(s)" + ("" if t.where == LocalPool.where else f" of the {t.where}")


def timing_line(t: Timing) -> str:
    """One line of text for a Timing."""
    return (f"wall time {t.wall_s:.1f} s for {t.flights} flights ({t.simulated_s:.0f} simulated s) on "
            f"{workers_text(t)}: {t.simulated_s_per_wall_s:.0f} simulated s per wall s; one flight "
            f"{t.flight_wall_s_mean:.2f} s mean, {t.flight_wall_s_max:.2f} s max, {t.flight_cpu_s_mean:.2f} s CPU")


def check_output_dir(out: Path) -> None:
    """Create `out` (and parents) and make sure a file can be written there, before anything is flown."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".uwbquad-write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise ConfigError(f"cannot write to the output folder {str(out)!r}: {exc.strerror or exc}") from None


def group(outcomes: Iterable[Outcome]) -> dict[tuple[str, ...], list[Outcome]]:
    """Outcomes by key, each list sorted by seed (so two groups pair seed by seed)."""
    by: dict[tuple[str, ...], list[Outcome]] = {}
    for o in outcomes:
        by.setdefault(o.key, []).append(o)
    for v in by.values():
        v.sort(key=lambda o: o.seed)
    return by


def values(outcomes: Sequence[Outcome], name: str, fn: Callable[[Outcome], float] | None = None) -> np.ndarray:
    return np.array([fn(o) if fn else o.metric(name) for o in outcomes], dtype=float)


def versions() -> dict[str, str]:
    """Versions of the interpreter, the packages the results depend on, and the source tree."""
    out = {"python": sys.version.split()[0], "platform": platform.platform()}
    for dist in ("uwbquad", "numpy", "scipy", "control", "eclipse-zenoh", "msgspec", "matplotlib"):
        try:
            out[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            out[dist] = "not installed"
    root = Path(__file__).resolve().parent.parent
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=5, check=False).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain"], capture_output=True, text=True,
                               timeout=5, check=False).stdout.strip()
    except (OSError, subprocess.TimeoutExpired):
        head, dirty = "", ""
    out["git_commit"] = head or "unknown"
    out["git_dirty"] = "yes" if dirty else "no"
    return out
