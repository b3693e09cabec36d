"""A headless closed-loop flight of the whole service graph on the deterministic transport."""

from __future__ import annotations

import json
import logging
import multiprocessing
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path
from typing import Any, TypeVar

import msgspec
import numpy as np

from uwbquad.common.bus.sim_bus import SimLoop
from uwbquad.common.config import StackConfig
from uwbquad.common.constraints import SIM_WORKERS
from uwbquad.common.errors import ConfigError
from uwbquad.common.keys import Keys, Topic
from uwbquad.common.messages import Setpoint
from uwbquad.flight.recorder import FlightRecorder, summarize, write_csv
from uwbquad.services.graph import SERVICE_NAMES, build_service, link_seed

log = logging.getLogger(__name__)


@dataclass
class SimResult:
    data: np.ndarray               # FlightRecorder rows (see flight.recorder.COLUMNS)
    summary: dict[str, Any]
    dropped: dict[str, dict[str, int]]  # per service: "topic/reason" -> count
    services: dict[str, Any]  # the live service objects; empty for a vehicle flown in a worker process


def simulate(cfg: StackConfig, seconds: float = 60.0, *, record: str | Path | None = None) -> SimResult:
    """Fly cfg for `seconds` of simulated time; bit-for-bit repeatable for a given cfg (and seed).
    record: also write every payload of the flight to this MCAP file (flight.mcap_io), from the
    recorder's own thread; the flight is the same with or without it. The file is closed (complete,
    with its summary) however the flight ends, Ctrl-C included."""
    if not seconds > 0:
        raise ConfigError(f"seconds must be > 0, got {seconds!r}")
    if cfg.vehicles:
        raise ConfigError("simulate flies one vehicle; a configuration with vehicles flies with simulate_fleet")
    keys = Keys(cfg.root, cfg.vehicle)
    loop = SimLoop(cfg.seed)
    return _recorded(cfg, loop, keys, record, lambda: _fly(cfg, seconds, keys, loop))


T = TypeVar("T")


def _recorded(cfg: StackConfig, loop: SimLoop, keys: Keys | list[Keys], record: str | Path | None,
              fly: Callable[[], T]) -> T:
    """fly(), with every payload put on `loop` written to `record` (an MCAP file of the vehicle(s) of
    `keys`) when given; the file is closed however the flight ends."""
    if record is None:
        return fly()
    from uwbquad.flight.mcap_io import McapRecorder, config_metadata

    # overflow "wait": the simulated loop has no deadline, so it waits for the writer rather than lose data.
    with McapRecorder(record, keys, metadata=config_metadata(cfg, loop.mission_start), overflow="wait") as recorder:
        loop.tap(recorder.put)
        return fly()


def _fly(cfg: StackConfig, seconds: float, keys: Keys, loop: SimLoop) -> SimResult:
    buses = {name: loop.bus(name, keys, links=cfg.links, bus_cfg=cfg.bus) for name in SERVICE_NAMES}
    services = {name: build_service(name, buses[name], cfg) for name in SERVICE_NAMES}
    recorder_bus = loop.bus("recorder", keys, bus_cfg=cfg.bus)
    recorder = FlightRecorder(recorder_bus, cfg.controller.reference)
    recorder_bus.publish(Topic.SETPOINT, Setpoint(stamp=0.0, reference=list(cfg.controller.reference)))
    loop.run_until(seconds)
    data = recorder.array()
    dropped = {name: bus.drop_counts() for name, bus in buses.items()}
    summary = summarize(data)
    summary["dropped"] = dropped
    return SimResult(data, summary, dropped, services)


def simulate_fleet(cfg: StackConfig, seconds: float = 60.0, *, record_rows: bool = True,
                   record: str | Path | None = None, workers: int = 1) -> dict[str, SimResult]:
    """Fly every vehicle of cfg (StackConfig.fleet()) on one SimLoop for `seconds` of simulated time:
    each its own four services (own plant, ranging, estimator and controller state; random streams
    and link Generators from (seed, vehicle index), services.graph) on its own Keys, the tags sharing
    the UWB period (UwbService). Vehicle id -> its result, in fleet order (record_rows False: no
    recorder, empty data and summary, for timing the services alone). Bit-for-bit repeatable; vehicle
    0 flies exactly as fleet()[0] flown alone by `simulate` (the vehicles share nothing that changes a
    draw).
    record: also write every payload of every vehicle to this MCAP file, a fleet recording
    (flight.mcap_io), as `simulate` does for one; the flight is the same with or without it.
    workers: > 1 cuts the fleet into min(workers, vehicles) contiguous groups of (nearly) equal size,
    each flown on its own SimLoop in a worker process of its own (SIM_WORKERS bounds it). Each vehicle
    keeps its index in the whole fleet and the fleet's size (its streams, link seeds and UWB tag
    slot), so its data, summary and drop counts are those of the one-loop flight, bit for bit; only
    the buses' boot ids (drawn per loop, which nothing a vehicle computes reads) differ. Such results
    have no live `services` (they stay in their process), and `record` is refused (one recording is
    one loop's wire)."""
    if not seconds > 0:
        raise ConfigError(f"seconds must be > 0, got {seconds!r}")
    SIM_WORKERS.check("workers", workers)
    if workers > 1 and record is not None:
        raise ConfigError(f"record= writes one loop's messages: a fleet recording needs workers = 1, got {workers}")
    fleet = cfg.fleet()
    groups = min(workers, len(fleet))
    if groups > 1:
        return _fly_fleet_in_workers(cfg, len(fleet), seconds, record_rows, groups)
    loop = SimLoop(cfg.seed)
    return _recorded(cfg, loop, [Keys(vcfg.root, vcfg.vehicle) for vcfg in fleet], record,
                     lambda: _fly_fleet(cfg, fleet, seconds, loop, record_rows))


def _fly_fleet(cfg: StackConfig, fleet: tuple[StackConfig, ...], seconds: float, loop: SimLoop,
               record_rows: bool, members: range | None = None) -> dict[str, SimResult]:
    """Fly fleet[k] for k in `members` (default: all) on `loop`, each as vehicle k of the whole fleet."""
    flown = []
    for k in range(len(fleet)) if members is None else members:
        vcfg = fleet[k]
        keys = Keys(vcfg.root, vcfg.vehicle)
        buses = {name: loop.bus(name, keys, links=vcfg.links, bus_cfg=vcfg.bus, link_seed=link_seed(cfg.seed, k))
                 for name in SERVICE_NAMES}
        services = {name: build_service(name, buses[name], vcfg, vehicle=k, fleet=len(fleet))
                    for name in SERVICE_NAMES}
        recorder = None
        if record_rows:
            recorder_bus = loop.bus("recorder", keys, bus_cfg=vcfg.bus)
            recorder = FlightRecorder(recorder_bus, vcfg.controller.reference)
            recorder_bus.publish(Topic.SETPOINT, Setpoint(stamp=0.0, reference=list(vcfg.controller.reference)))
        flown.append((vcfg, buses, services, recorder))
    loop.run_until(seconds)
    results = {}
    for vcfg, buses, services, recorder in flown:
        data = recorder.array() if recorder is not None else np.zeros((0, 0))
        dropped = {name: bus.drop_counts() for name, bus in buses.items()}
        summary = summarize(data) if recorder is not None else {}
        summary["dropped"] = dropped
        results[vcfg.vehicle] = SimResult(data, summary, dropped, services)
    return results


def fleet_groups(vehicles: int, groups: int) -> list[range]:
    """`vehicles` fleet indices cut into `groups` contiguous ranges, the first vehicles % groups of
    them one vehicle longer: 3 over 2 -> [range(0, 2), range(2, 3)]."""
    size, extra = divmod(vehicles, groups)
    starts = [i * size + min(i, extra) for i in range(groups + 1)]
    return [range(a, b) for a, b in pairwise(starts)]


def _fly_fleet_in_workers(cfg: StackConfig, vehicles: int, seconds: float, record_rows: bool,
                          groups: int) -> dict[str, SimResult]:
    # Each worker rebuilds the fleet from cfg and flies its own range of it.
    ctx = _worker_context()
    level = logging.getLogger().getEffectiveLevel()
    pool = ProcessPoolExecutor(max_workers=groups, mp_context=ctx, initializer=_init_worker, initargs=(level,))
    try:
        futures = [pool.submit(_fly_group, cfg, members, seconds, record_rows)
                   for members in fleet_groups(vehicles, groups)]
        results: dict[str, SimResult] = {}
        for fut in futures:  # in fleet order
            results.update(fut.result())
    except BaseException:
        # Ctrl-C (or a worker's error): stop the other workers' flights now rather than wait them out.
        # ProcessPoolExecutor has no public way to (Python 3.14's terminate_workers).
        for process in list(getattr(pool, "_processes", {}).values()):
            process.terminate()
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown(wait=True)
    return results


def _worker_context() -> multiprocessing.context.BaseContext:
    """forkserver where there is one, else spawn; never fork, as the caller may hold threads (a
    recorder's, a dashboard's) that fork does not carry over safely. The forkserver (one per process;
    its preload list is set here before it starts) imports the services once (about 0.8 s) and forks
    every later worker from that (0.01 s); a spawned worker imports them itself (about 0.9 s each)."""
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload([__name__, *(f"uwbquad.services.{name}.service" for name in SERVICE_NAMES)])
    return ctx


def _init_worker(level: int) -> None:
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(processName)s %(name)s: %(message)s")


def _fly_group(cfg: StackConfig, members: range, seconds: float, record_rows: bool) -> dict[str, SimResult]:
    """A worker's share of simulate_fleet: fleet()[k] for k in `members` on a loop of its own; the live
    services stay here."""
    flown = _fly_fleet(cfg, cfg.fleet(), seconds, SimLoop(cfg.seed), record_rows, members)
    return {vehicle: SimResult(r.data, r.summary, r.dropped, {}) for vehicle, r in flown.items()}


def write_outputs(result: SimResult, out: Path, cfg: StackConfig, seconds: float) -> None:
    """out/flight.csv (flight.recorder.COLUMN_DOCS) and out/summary.json: the metrics, the seconds flown
    and the whole configuration flown under "config", as a --config file would give it."""
    out.mkdir(parents=True, exist_ok=True)
    write_csv(result.data, out / "flight.csv")
    summary = dict(result.summary, seconds=seconds, seed=cfg.seed, estimator=str(cfg.estimator.kind),
                   config=msgspec.to_builtins(cfg))
    (out / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")
