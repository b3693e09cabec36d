"""A headless closed-loop flight of the whole service graph on the deterministic transport."""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from uwbquad.common.bus.sim_bus import SimLoop
from uwbquad.common.config import StackConfig
from uwbquad.common.errors import ConfigError
from uwbquad.common.keys import Keys, Topic
from uwbquad.common.messages import Setpoint
from uwbquad.flight.recorder import FlightRecorder, summarize, write_csv
from uwbquad.services.graph import SERVICE_NAMES, build_service

log = logging.getLogger(__name__)


@dataclass
class SimResult:
    data: np.ndarray               # FlightRecorder rows (see flight.recorder.COLUMNS)
    summary: dict[str, Any]
    dropped: dict[str, dict[str, int]]  # per service: "topic/reason" -> count
    services: dict[str, Any]


def simulate(cfg: StackConfig, seconds: float = 60.0, *, record: str | Path | None = None) -> SimResult:
    """Fly cfg for `seconds` of simulated time; bit-for-bit repeatable for a given cfg (and seed).
    record: also write every payload of the flight to this MCAP file (flight.mcap_io), from the
    recorder's own thread; the flight is the same with or without it. The file is closed (complete,
    with its summary) however the flight ends, Ctrl-C included."""
    if not seconds > 0:
        raise ConfigError(f"seconds must be > 0, got {seconds!r}")
    keys = Keys(cfg.root, cfg.vehicle)
    loop = SimLoop(cfg.seed)
    if record is None:
        return _fly(cfg, seconds, keys, loop)
    from uwbquad.flight.mcap_io import McapRecorder, config_metadata

    # overflow "wait": the simulated loop has no deadline, so it waits for the writer rather than lose data.
    with McapRecorder(record, keys, metadata=config_metadata(cfg, loop.mission_start), overflow="wait") as recorder:
        loop.tap(recorder.put)
        return _fly(cfg, seconds, keys, loop)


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


def write_outputs(result: SimResult, out: Path, cfg: StackConfig, seconds: float) -> None:
    """out/flight.csv (flight.recorder.COLUMN_DOCS) and out/summary.json: the metrics, the seconds flown
    and the whole configuration flown under "config", as a --config file would give it."""
    out.mkdir(parents=True, exist_ok=True)
    write_csv(result.data, out / "flight.csv")
    summary = dict(result.summary, seconds=seconds, seed=cfg.seed, estimator=str(cfg.estimator.kind),
                   config=msgspec.to_builtins(cfg))
    (out / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")
