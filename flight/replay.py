"""Replaying a recording through the estimator service on the deterministic transport.

Two kinds of recording:
- an MCAP recording of this project (flight.mcap_io): its recorded IMU, command, UWB fix, estimator
  command and link command payloads are put back on the bus, byte for byte, each at the bus time it
  was recorded, so the estimator service (the recorded kind and tuning, or another) runs on exactly
  the flight that was flown; the recorded truth is what its estimates are scored against. The order
  is the one the live estimator took them in (`live_order`): each recorded Estimate and AnchorHealthSet
  names the latest IMU sample and command it was made with, so an IMU sample or command that reached
  the recorder on the other side of a fix (or range set) than it reached the estimator is moved
  across it; the fixes from before its start fix, which may go back before the range set recorded
  before it, are left out (`live_start`); and a fix range_mcc re-started at having heard it before its
  range set is found by comparing the replay's AnchorHealthSets with the recorded ones (`_fix_races`);
- a range log (flight.rangelog): the ranges are gathered into epochs of one UWB period (the latest
  range of each anchor in (t - h, t], epochs at t0 + k h, h = 1 / uwb.rate_hz) and each epoch is
  published as a RangeSet and multilaterated (services.uwb.multilateration: 3d, or 2.5d at the
  truth's median height, else the anchors' mean height, when the anchors are coplanar) into the
  UwbFix the paper's estimators take; the anchors are published as an AnchorLayout first (TDoA rows:
  flight.tdoa_replay, each difference at its stamp and a TDoA fix per epoch). A range log
  has no IMU or command: the attitude is taken as level with yaw 0 and the command as 0, so what is
  evaluated is the horizontal position. The range estimator (range_mcc) runs on the generic
  constant-velocity model, in 2D at the fix's altitude when the fix is 2.5D, else in 3D
  (`range_log_config`); without a configuration it is tuned for real, uncalibrated radios
  (RANGE_LOG_TUNING). The per-epoch fixes are scored against the truth beside the estimates.

Either way the replay runs on a SimLoop: `time_scale` None runs as fast as the CPU allows (--fast),
a number paces the loop to the wall clock (bus s per wall s), which a dashboard needs to follow it.
A gap in the recording longer than IDLE_SKIP is skipped over, neither ticked through nor waited for.
The score is the horizontal error |p_est - p_true| (m) at each estimate's stamp, the truth
interpolated linearly in time.
"""

from __future__ import annotations

import bisect
import csv
import itertools
import json
import logging
import math
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from uwbquad.common.bus.sim_bus import SimBus, SimLoop
from uwbquad.common.config import StackConfig, from_dict
from uwbquad.common.errors import ConfigError, GeometryError, MessageError
from uwbquad.common.keys import Keys, Topic
from uwbquad.common.messages import (
    SCHEMA_VERSION,
    AnchorHealthSet,
    AnchorLayout,
    Command,
    Estimate,
    ImuSample,
    Message,
    RangeSet,
    TdoaSet,
    TruthState,
    UwbFix,
    decode,
)
from uwbquad.common.model import PSI, X_DOT, Y_DOT, X, Y
from uwbquad.common.vocabulary import EstimatorKind, FixMode, RangeMotion
from uwbquad.flight.mcap_io import WIRE_ENCODING, is_fleet_recording, read_recording, recorded_vehicles, topic_of
from uwbquad.flight.rangelog import RangeLog, RecordingError, is_range_log, read_range_log
from uwbquad.services.estimator.service import period_index
from uwbquad.services.graph import build_service

log = logging.getLogger(__name__)

# What goes back on the bus: the estimator's inputs (ranges and anchors too, for a range-domain
# estimator), and the truth and setpoint for a dashboard following the replay. Estimates are the replay's own.
REPLAYED = (Topic.IMU, Topic.CMD, Topic.FIX, Topic.RANGES, Topic.TDOA, Topic.ANCHORS, Topic.ESTIMATOR_CMD,
            Topic.LINK_CMD, Topic.TRUTH, Topic.SETPOINT)
PACE_STEP = 0.05  # s of bus time between two looks at the wall clock when paced
FAST_STEP = 10.0  # s of bus time between two looks at `stop` when not paced (Ctrl-C ends a long --fast run)
IDLE_SKIP = 5.0  # s: a gap with nothing to replay longer than this is skipped over (_run)
IDLE_MARGIN = 1.0  # s of such a gap run as usual first (a dashboard sees the last messages age)

ESTIMATE_COLUMNS = ("t", "est_x", "est_y", "est_psi", "est_x_dot", "est_y_dot", "mcc_weight", "nis", "accepted",
                    "true_x", "true_y", "error")
ESTIMATE_UNITS = ("s", "m", "m", "rad", "m/s", "m/s", "1", "1", "0/1", "m", "m", "m")


@dataclass
class ReplayResult:
    """source "mcap" or "rangelog"; estimates (n, len(ESTIMATE_COLUMNS)) (truth and error NaN without
    truth); summary: the metrics and what was skipped (JSON-ready)."""

    source: str
    estimator: str
    estimates: np.ndarray
    summary: dict[str, Any]
    skipped: dict[str, int] = field(default_factory=dict)


class _Collector:
    def __init__(self, bus: SimBus) -> None:
        self.rows: list[Estimate] = []
        bus.subscribe(Topic.ESTIMATE, Estimate, self.rows.append)


def _error_metrics(err: np.ndarray) -> dict[str, float | int]:
    e = err[np.isfinite(err)]
    if len(e) == 0:
        return {"n": 0}
    return {"n": len(e), "rmse_m": float(np.sqrt(np.mean(e * e))), "median_m": float(np.median(e)),
            "p95_m": float(np.percentile(e, 95)), "max_m": float(np.max(e))}


def _table(estimates: list[Estimate], truth: tuple[np.ndarray, np.ndarray] | None) -> np.ndarray:
    rows = np.full((len(estimates), len(ESTIMATE_COLUMNS)), np.nan)
    for i, e in enumerate(estimates):
        s = e.state
        rows[i, :9] = (e.stamp, s[X], s[Y], s[PSI], s[X_DOT], s[Y_DOT], e.mcc_weight, e.nis, float(e.accepted))
    if truth is not None and len(rows):
        tt, pp = truth
        inside = (rows[:, 0] >= tt[0]) & (rows[:, 0] <= tt[-1])  # no extrapolation
        rows[inside, 9] = np.interp(rows[inside, 0], tt, pp[:, 0])
        rows[inside, 10] = np.interp(rows[inside, 0], tt, pp[:, 1])
        rows[:, 11] = np.hypot(rows[:, 1] - rows[:, 9], rows[:, 2] - rows[:, 10])
    return rows


def _run(loop: SimLoop, end: float, time_scale: float | None, stop: threading.Event | None,
         busy: Iterable[float] = ()) -> None:
    """Run `loop` to `end` (s, bus time): as fast as the CPU allows (time_scale None) or paced (bus s per
    wall s). Over a gap of more than IDLE_SKIP s between two `busy` times (when the replay puts something
    on the bus) it skips ahead: IDLE_MARGIN s past the first as usual, then to the second at once, without
    ticking the timers through the gap (SimLoop.skip_to) or waiting for the wall clock."""
    times = sorted(busy)
    for a, b in itertools.pairwise(times):
        if b - a > IDLE_SKIP and a + IDLE_MARGIN > loop.now:
            _pace(loop, min(a + IDLE_MARGIN, end), time_scale, stop)
            if stop is not None and stop.is_set():
                return
            loop.skip_to(min(b, end))
    _pace(loop, end, time_scale, stop)


def _pace(loop: SimLoop, end: float, time_scale: float | None, stop: threading.Event | None) -> None:
    if time_scale is None:
        while True:
            loop.run_until(min(end, loop.now + FAST_STEP))
            if loop.now >= end or (stop is not None and stop.is_set()):
                return
    t0_bus, t0_wall = loop.now, time.monotonic()
    t = loop.now
    while t < end and not (stop is not None and stop.is_set()):
        t = min(end, t + PACE_STEP)
        loop.run_until(t)
        wait = t0_wall + (t - t0_bus) / time_scale - time.monotonic()
        if wait > 0:
            (stop or threading.Event()).wait(wait)


def _with_estimator(cfg: StackConfig, estimator: str | None) -> StackConfig:
    if estimator is None:
        return cfg
    try:
        kind = EstimatorKind(estimator)
    except ValueError:
        raise ConfigError(f"unknown estimator {estimator!r}") from None
    return replace(cfg, estimator=replace(cfg.estimator, kind=kind))


Observer = Callable[[SimBus, StackConfig], Any]

# The range estimator's tuning for a range log replayed without a configuration: recorded ranges come
# from real radios, not from the stack's emulator (whose defaults say a calibrated line-of-sight link).
# range_std: the LIAS links' robust noise against motion capture is 0.054 to 0.072 m; range_accel_noise:
# a hand-pushed trolley or a walking person, not a hovering vehicle; range_bias_prior_std: uncalibrated
# radios read 0.1 to 0.3 m long per link (antenna delays), so each bias starts at N(0, 0.3^2) m^2, which
# is also what lets the start's fix check (range_core.py) accept a fix whose ranges all read long.
# These are the settings of tests/unit/test_range_filter_real_data.py, chosen before its errors were
# measured (its docstring gives the sensitivity); docs/RECORDINGS.md.
RANGE_LOG_TUNING: dict[str, Any] = {"range_std": 0.06, "range_accel_noise": 1.0, "range_bias_prior_std": 0.3}


M = TypeVar("M")  # a multilaterator type
W = TypeVar("W", bound=Message)  # a wire message type


def log_multilaterator(rl: RangeLog, anchor_xyz: np.ndarray, kind: Callable[..., M], what: str) -> tuple[M, float]:
    """The log's multilaterator (`kind`: Multilaterator or TdoaMultilaterator) and the altitude it
    assumes: 3D where the anchors allow it, else 2.5D at the truth's median altitude (without truth, the
    anchors' mean; nan in 3D). A layout giving neither is a RecordingError naming anchors.csv."""
    try:
        return kind(anchor_xyz, str(FixMode.THREE_D)), math.nan
    except GeometryError:
        altitude = float(np.median(rl.truth[1][:, 2])) if rl.truth is not None else float(anchor_xyz[:, 2].mean())
        try:
            return kind(anchor_xyz, str(FixMode.TWO_HALF_D), known_altitude=altitude), altitude
        except GeometryError as exc:
            raise RecordingError(f"{rl.folder / 'anchors.csv'}: no {what} possible from these anchors ({exc})"
                                 ) from None


def range_log_config(cfg: StackConfig | None, fix_mode: str, altitude: float) -> StackConfig:
    """The configuration a range log is replayed with: `cfg` (default: the stack's defaults with
    RANGE_LOG_TUNING), its range estimator on the constant-velocity model (a log has no IMU), in 2D at
    `altitude` (m) for a 2.5D fix, else in 3D."""
    base = cfg or StackConfig()
    tuning = {} if cfg is not None else RANGE_LOG_TUNING
    two_d = fix_mode == FixMode.TWO_HALF_D
    est = replace(base.estimator, **tuning, range_motion=RangeMotion.CONSTANT_VELOCITY, range_dim=2 if two_d else 3,
                  range_altitude=altitude if two_d else base.estimator.range_altitude)
    return replace(base, estimator=est)


def replay_mcap(path: str | Path, *, estimator: str | None = None, time_scale: float | None = None,
                cfg: StackConfig | None = None, observe: Observer | None = None,
                stop: threading.Event | None = None, vehicle: str | None = None) -> ReplayResult:
    """Re-run the estimator service on the MCAP recording at `path` (module docstring). estimator: another
    kind than the recorded one (then the recorded estimator commands are left out); cfg: the stack
    configuration (default: the one stored in the recording); observe(bus, cfg): a node built on the
    replay's loop (the dashboard); vehicle: the one vehicle of a fleet's recording to replay (required
    for one; for a one-vehicle recording, its own id or None). A configuration listing vehicles (the
    recorded fleet's, or cfg) gives the chosen vehicle's own (StackConfig.fleet())."""
    rec = read_recording(path)
    meta = rec.metadata
    try:
        present = recorded_vehicles(meta)
    except ConfigError as exc:
        raise RecordingError(f"{rec.path}: {exc}") from None
    if "root" not in meta or not present:
        raise RecordingError(f"{rec.path}: an MCAP file, but not a uwbquad recording (no 'uwbquad' metadata)")
    if meta.get("schema_version") != str(SCHEMA_VERSION):
        raise RecordingError(f"{rec.path}: recorded with message schema {meta.get('schema_version', '?')}; this "
                             f"uwbquad reads schema {SCHEMA_VERSION} only (common/messages.py): record it again")
    fleet = is_fleet_recording(meta)
    chosen = _choose_vehicle(rec.path, present, fleet, vehicle)
    keys = Keys(meta["root"], chosen)
    try:
        recorded_cfg = from_dict(StackConfig, json.loads(meta["config"])) if "config" in meta else StackConfig()
    except ValueError as exc:  # ConfigError is one too
        raise RecordingError(f"{rec.path}: metadata 'config' is not a stack configuration ({exc})") from None
    recorded_cfg = _vehicle_config(recorded_cfg, chosen, f"{rec.path}: its recorded configuration's")
    cfg = _with_estimator(recorded_cfg if cfg is None else _vehicle_config(cfg, chosen, "the configuration's"),
                          estimator)
    replayed = {keys.key(t) for t in REPLAYED if not (t is Topic.ESTIMATOR_CMD and estimator is not None)}
    wire = [m for m in rec.messages if m.encoding == WIRE_ENCODING]
    if fleet:  # the chosen vehicle's own channels: the others' share no key with it
        fleet_wire, wire = wire, [m for m in wire if m.channel.startswith(keys.prefix + "/")]
        if fleet_wire and not wire:
            raise RecordingError(f"{rec.path}: a fleet recording of {', '.join(present)} with no messages of "
                                 f"{chosen} (only the others')")
    if not wire:
        why = "cut short before its first complete chunk" if rec.cut else "empty"
        raise RecordingError(f"{rec.path}: {why}: no messages recorded")
    start = min(m.log_time for m in wire) / 1e9
    mission_start = float(meta.get("mission_start", start))
    truth_t: list[float] = []
    truth_p: list[list[float]] = []
    recorded: list[Estimate] = []
    recorded_health: list[AnchorHealthSet] = []
    skipped: dict[str, int] = {}
    live = live_start(wire, keys, recorded_cfg.estimator.rate_hz)
    schedule: list[tuple[Any, float]] = []  # (message, bus time s) put back on the bus, in order
    moved = 0
    for m, t, was_moved in live_order(live.wire, keys):
        topic, msg_type = topic_of(keys, m.channel)
        if m.channel in replayed and id(m) not in live.left_out:
            schedule.append((m, t))
            moved += was_moved
        if msg_type in (TruthState, Estimate, AnchorHealthSet):
            try:
                msg = decode(m.data, msg_type)
            except MessageError:
                skipped[f"{topic}/undecodable"] = skipped.get(f"{topic}/undecodable", 0) + 1
                continue
            if isinstance(msg, TruthState):
                if truth_t and msg.stamp <= truth_t[-1]:
                    continue
                truth_t.append(msg.stamp)
                truth_p.append(msg.position)
            elif isinstance(msg, Estimate):
                recorded.append(msg)
            else:
                recorded_health.append(msg)  # type: ignore[arg-type]
    if not any(m.channel == keys.key(Topic.FIX) for m in rec.messages):
        raise RecordingError(f"{rec.path}: no UWB fixes recorded on {keys.key(Topic.FIX)}: nothing to replay")
    end = max([start] + [t for _, t in schedule])

    found: _Pass | None = None
    races = passes = 0
    if recorded_health and recorded[:1] and recorded[0].estimator == EstimatorKind.RANGE_MCC:
        rcfg = _with_estimator(recorded_cfg, str(EstimatorKind.RANGE_MCC))  # the live estimator's
        if time_scale is not None or observe is not None:  # the watched replay waits for this search
            log.info("matching the recording's fixes to its range sets first (headless, at most %d passes)",
                     MAX_RACE_PASSES)
        schedule, found, races, passes = _fix_races(schedule, keys, recorded_health, lambda sched: _replay_pass(
            sched, keys, rcfg, start, mission_start, end, None, stop, None), stop)
    if found is None or found.cfg != cfg or time_scale is not None or observe is not None:
        found = _replay_pass(schedule, keys, cfg, start, mission_start, end, time_scale, stop, observe)
    for reason, n in found.drops.items():
        if not reason.startswith(("health/", "link_cmd/")):
            skipped[reason] = skipped.get(reason, 0) + n
    truth = (np.array(truth_t), np.array(truth_p)) if len(truth_t) >= 2 else None
    table = _table(found.estimates, truth)
    summary: dict[str, Any] = {
        "source": "mcap", "recording": str(rec.path), "estimator": str(cfg.estimator.kind),
        "recorded_estimator": meta.get("estimator", ""), "estimates": len(table),
        "horizontal_error": _error_metrics(table[:, 11]) if truth is not None else None,
        "skipped": skipped, "cut": rec.cut, "dropped_by_recorder": rec.dropped_by_recorder,
        "fixes_before_the_recorded_start": live.fixes_before_start,
        "start_fix_taken_before_its_range_set": live.fix_moved,
        "fixes_taken_before_their_range_set": races, "fix_race_passes": passes,
        "reordered_as_consumed": moved, "vs_recorded": _vs_recorded(found.estimates, recorded),
    }
    if fleet:
        summary["vehicle"] = chosen
    return ReplayResult("mcap", str(cfg.estimator.kind), table, summary, skipped)


def _choose_vehicle(path: Path, present: tuple[str, ...], fleet: bool, vehicle: str | None) -> str:
    """The vehicle to replay: `vehicle`, which must be one the recording holds; None is the one
    vehicle of a one-vehicle recording, and refused for a fleet's."""
    if vehicle is None:
        if fleet:
            raise RecordingError(f"{path}: a fleet recording of {', '.join(present)}; choose one with --vehicle ID")
        return present[0]
    if vehicle not in present:
        raise RecordingError(f"--vehicle {vehicle}: {path} records {'vehicles' if fleet else 'only'} "
                             f"{', '.join(present)}")
    return vehicle


def _vehicle_config(cfg: StackConfig, vehicle: str, whose: str) -> StackConfig:
    """cfg itself, or with vehicles, the configuration of its vehicle `vehicle` (StackConfig.fleet());
    whose: the error's start ("<file>: its recorded configuration's")."""
    if not cfg.vehicles:
        return cfg
    if (vcfg := cfg.vehicle_config(vehicle)) is not None:
        return vcfg
    raise RecordingError(f"{whose} vehicles ({', '.join(v.id for v in cfg.vehicles)}) do not "
                         f"include the recorded vehicle {vehicle}")


MAX_RACE_PASSES = 8  # headless replays looking for fixes that reached the estimator before their range set


@dataclass
class _Pass:
    """One run of the estimator on a recording's schedule: its configuration, estimates and range
    estimator health in the order published, and the drops of its bus ("topic/reason" -> n)."""

    cfg: StackConfig
    estimates: list[Estimate]
    health: list[AnchorHealthSet]
    drops: dict[str, int]


def _replay_pass(schedule: list[tuple[Any, float]], keys: Keys, cfg: StackConfig, start: float,
                 mission_start: float, end: float, time_scale: float | None, stop: threading.Event | None,
                 observe: Observer | None) -> _Pass:
    loop = SimLoop(cfg.seed, mission_start=mission_start)
    loop.run_until(start)  # a recording in Unix time: its timers start with it, not at bus time 0
    bus = loop.bus("estimator", keys, links=cfg.links, bus_cfg=cfg.bus)
    build_service("estimator", bus, cfg)
    collector_bus = loop.bus("replay", keys, bus_cfg=cfg.bus)
    collector = _Collector(collector_bus)
    health: list[AnchorHealthSet] = []
    collector_bus.subscribe(Topic.ANCHOR_HEALTH, AnchorHealthSet, health.append)
    if observe is not None:
        observe(loop.bus("dashboard", keys, bus_cfg=cfg.bus), cfg)
    for m, t in schedule:
        loop.schedule(t, loop.inject, m.channel, m.data)
    _run(loop, end + 1e-9, time_scale, stop, [t for _, t in schedule])
    return _Pass(cfg, collector.rows, health, bus.drop_counts())


def _health_key(h: AnchorHealthSet) -> tuple[Any, ...]:
    return (h.stamp, h.anchor_ids, h.weight, h.mean_weight, h.bias, h.bias_std, h.nlos, h.causes, h.updates)


def _fix_races(schedule: list[tuple[Any, float]], keys: Keys, recorded: list[AnchorHealthSet],
               run: Callable[[list[tuple[Any, float]]], _Pass], stop: threading.Event | None = None,
               ) -> tuple[list[tuple[Any, float]], _Pass, int, int]:
    """Put back the fixes that reached the live range estimator before the range set of their instant,
    published just before them (on zenoh the two race to an estimator that has just joined or is loaded;
    only a start or a re-start at a fix is changed by it, seen where the replay's AnchorHealthSets first
    differ from the recorded ones, at the set of stamp t or the next): the fix of stamp t, else the fix
    before that set, is moved before its set if the replay then agrees further on (at most
    MAX_RACE_PASSES runs; none after `stop` is set). Returns (the schedule, its run, the fixes moved, the
    runs made)."""
    fix_key, set_keys = keys.key(Topic.FIX), (keys.key(Topic.RANGES), keys.key(Topic.TDOA))
    uwb = (fix_key, *set_keys)

    def first_mismatch(p: _Pass) -> int | None:
        n = next((n for n, (g, r) in enumerate(zip(p.health, recorded, strict=False)) if _health_key(g)
                  != _health_key(r)), None)
        return n if n is not None or len(p.health) >= len(recorded) else len(p.health)

    def own_set(j: int) -> int | None:
        """Index of the set just before the fix at j in the schedule when it is of the fix's instant."""
        i = next((i for i in range(j - 1, -1, -1) if schedule[i][0].channel in uwb), None)
        if i is None or schedule[i][0].channel == fix_key:
            return None
        return i if _stamp(schedule[i][0], _set_type(keys, schedule[i][0])) == _stamp(schedule[j][0], UwbFix) else None

    best = run(schedule)
    worst = first_mismatch(best)
    moved = 0
    passes = 1
    while worst is not None and passes < MAX_RACE_PASSES and not (stop is not None and stop.is_set()):
        t = recorded[worst].stamp
        at = next((i for i, (m, _) in enumerate(schedule) if m.channel in set_keys
                   and _stamp(m, _set_type(keys, m)) == t), None)
        if at is None:
            break
        after = next((j for j in range(at + 1, len(schedule)) if schedule[j][0].channel in uwb), None)
        before = next((j for j in range(at - 1, -1, -1) if schedule[j][0].channel == fix_key), None)
        tried = False
        for j in (after, before):
            if j is None or schedule[j][0].channel != fix_key or passes >= MAX_RACE_PASSES:
                continue
            i = own_set(j)
            if i is None:
                continue
            trial = [*schedule[:i], (schedule[j][0], schedule[i][1]), *schedule[i:j], *schedule[j + 1:]]
            p = run(trial)
            passes += 1
            if stop is not None and stop.is_set():  # a run cut short: not evidence either way
                break
            n = first_mismatch(p)
            if n is None or n > worst:
                schedule, best, worst, moved, tried = trial, p, n, moved + 1, True
                break
        if not tried:
            break
    return schedule, best, moved, passes


def _set_type(keys: Keys, m: Any) -> type[Any]:
    return RangeSet if m.channel == keys.key(Topic.RANGES) else TdoaSet


def _stamp(m: Any, msg_type: type[Any]) -> float | None:
    try:
        return float(decode(m.data, msg_type).stamp)
    except MessageError:
        return None


def live_order(wire: list[Any], keys: Keys) -> list[tuple[Any, float, bool]]:
    """The recorded wire messages in the order the live estimator consumed them, as (message, bus time s,
    moved): the recorder's order, except that each IMU sample and command is put on the side of each
    fix or range set that the estimator took it on. An Estimate names the latest IMU sample
    (imu_stamp) and command (cmd_stamp) it was made with and its fix or range set (fix_stamp; a range
    set, or a TDoA set in TDoA mode, for range_mcc); an AnchorHealthSet names the range or TDoA set it
    follows (its stamp) and its imu_stamp. The bounds are kept along their longest non-decreasing run
    (_never_back), so a forged or corrupt stamp costs its own trigger's bound only.
    So an IMU sample of stamp s goes after every such trigger made with an older sample and before
    every one made with s or a newer one; one already there stays where it was recorded. Bus times are
    the log times, made non-decreasing along the new order (a moved message is delivered at its
    neighbour's time: the estimator reads the stamps, not the clock)."""
    imu_key, cmd_key = keys.key(Topic.IMU), keys.key(Topic.CMD)
    fix_key, ranges_key, tdoa_key = keys.key(Topic.FIX), keys.key(Topic.RANGES), keys.key(Topic.TDOA)
    # range_mcc's estimates and health follow a RangeSet or, in TDoA mode, a TdoaSet: one trigger kind
    range_types = {ranges_key: RangeSet, tdoa_key: TdoaSet}
    est_key, health_key = keys.key(Topic.ESTIMATE), keys.key(Topic.ANCHOR_HEALTH)
    position: dict[tuple[str, float], int] = {}  # (trigger key, stamp) -> index in wire
    stamps: dict[int, float] = {}  # index -> stamp of the IMU samples and commands
    records: list[tuple[str, float, float, float | None]] = []  # (trigger key, its stamp, imu stamp, cmd stamp)
    for i, m in enumerate(wire):
        if m.channel == fix_key or m.channel in range_types:
            st = _stamp(m, UwbFix if m.channel == fix_key else range_types[m.channel])
            if st is not None:
                position.setdefault((fix_key if m.channel == fix_key else ranges_key, st), i)
        elif m.channel in (imu_key, cmd_key):
            st = _stamp(m, ImuSample if m.channel == imu_key else Command)
            if st is not None:
                stamps[i] = st
        elif m.channel == est_key:
            try:
                e = decode(m.data, Estimate)
            except MessageError:
                continue
            trigger = ranges_key if e.estimator == EstimatorKind.RANGE_MCC else fix_key
            records.append((trigger, e.fix_stamp, e.imu_stamp, e.cmd_stamp))
        elif m.channel == health_key:
            try:
                h = decode(m.data, AnchorHealthSet)
            except MessageError:
                continue
            records.append((ranges_key, h.stamp, h.imu_stamp, None))
    keyed: dict[int, tuple[int, int, int]] = {}
    for stream, imu in ((imu_key, True), (cmd_key, False)):
        bounds: dict[int, float] = {}
        for trigger, stamp, imu_bound, cmd_bound in records:
            at, bound = position.get((trigger, stamp)), imu_bound if imu else cmd_bound
            if at is not None and bound is not None:
                bounds[at] = bound
        at_list = _never_back(sorted(bounds), bounds)
        bound_list = [bounds[at] for at in at_list]
        for i, m in enumerate(wire):
            if m.channel != stream or i not in stamps:
                continue
            j = bisect.bisect_left(bound_list, stamps[i])  # the first trigger made with this sample or a newer one
            lo = at_list[j - 1] if j > 0 else -1
            hi = at_list[j] if j < len(at_list) else len(wire)
            if i > hi:
                keyed[i] = (hi, -1, i)
            elif i < lo:
                keyed[i] = (lo, 1, i)
    order = sorted(range(len(wire)), key=lambda i: keyed.get(i, (i, 0, i)))
    out: list[tuple[Any, float, bool]] = []
    t = -math.inf
    for i in order:
        t = max(t, wire[i].log_time / 1e9)
        out.append((wire[i], t, i in keyed))
    return out


def _never_back(order: list[int], bounds: dict[int, float]) -> list[int]:
    """The longest subsequence of `order` along which bounds[at] never goes back (the live estimator took
    its inputs in order): a forged or corrupt bound (an imu_stamp far ahead) is left out, where keeping
    the first bound seen would let it push every later one out."""
    tails: list[float] = []  # tails[n]: the smallest last bound of a kept run of length n + 1
    tail_at: list[int] = []  # index in `order` of that last bound
    before: list[int] = []  # index in `order` of the previous element of the run ending here (-1: none)
    for n, at in enumerate(order):
        j = bisect.bisect_right(tails, bounds[at])
        before.append(tail_at[j - 1] if j > 0 else -1)
        if j == len(tails):
            tails.append(bounds[at])
            tail_at.append(n)
        else:
            tails[j] = bounds[at]
            tail_at[j] = n
    kept: list[int] = []
    n = tail_at[-1] if tail_at else -1
    while n >= 0:
        kept.append(order[n])
        n = before[n]
    return kept[::-1]


@dataclass
class LiveStart:
    """Where the live estimator started, as its recorded outputs show it (`live_start`). wire: the recorded
    wire messages, the start fix moved to where the estimator took it; left_out: id() of the fixes before
    its start fix (it joined later, or they failed its start check); fixes_before_start: how many;
    fix_moved: the start fix reached it before the range (or TDoA) set recorded before it."""

    wire: list[Any]
    left_out: set[int]
    fixes_before_start: int
    fix_moved: bool


def live_start(wire: list[Any], keys: Keys, rate_hz: float) -> LiveStart:
    """The inputs the live estimator started from (`wire` in the recorder's order, `rate_hz` its recorded
    estimator.rate_hz). The start fix: for range_mcc, its first AnchorHealthSet follows the first range
    (or TDoA) set it fused, S1, and its first Estimate the first set of a later estimator period than the
    start fix (EstimatorService), S_e; so the start fix is the last real fix recorded before S1 if its
    period allows that (every set from S1 to before S_e in its period or an earlier one, S_e in a later
    one), else a real fix recorded after S1 and stamped no later than it, which then reached the estimator
    before S1 (on zenoh an estimator that has just joined can hear two publications of the uwb service in
    the other order than the recorder did) and is moved before it. For the fix kinds the start rule takes
    a fix and the one before it (EstimatorCore): the one before its first estimate's fix. The fixes
    recorded before the start fix are left out (the live estimator joined later, or they failed its start
    check; the other inputs before it are given, as they may have reached it: an estimator's first health
    can say it had received nothing while its queue already held them)."""
    wire = list(wire)
    start, moved_from = _range_start(wire, keys, rate_hz)
    if start is None:
        start = _first_fix_used(wire, keys)
    elif moved_from is not None:
        wire.insert(start, wire.pop(moved_from))
    fix_key = keys.key(Topic.FIX)
    fixes = {id(m) for m in wire[:start] if m.channel == fix_key}
    return LiveStart(wire, fixes, len(fixes), moved_from is not None)


def _first(wire: list[Any], key: str, msg_type: type[W],
           accept: Callable[[W], bool] = lambda _: True) -> tuple[int, W] | None:
    """(index, message) of the first decodable message on `key` in `wire` that `accept` takes."""
    for i, m in enumerate(wire):
        if m.channel == key:
            try:
                msg = decode(m.data, msg_type)
            except MessageError:
                continue
            if accept(msg):
                return i, msg
    return None


def _first_estimate(wire: list[Any], keys: Keys) -> tuple[int, Estimate] | None:
    """(index, message) of the first decodable Estimate in `wire` made at or after its fix (or range set):
    EstimatorService stamps each so; one stamped before its fix_stamp is forged or corrupt, and taking it
    for the first would leave out every fix before its fix_stamp."""
    return _first(wire, keys.key(Topic.ESTIMATE), Estimate, lambda e: e.fix_stamp <= e.stamp)


def _range_start(wire: list[Any], keys: Keys, rate_hz: float) -> tuple[int | None, int | None]:
    """(index in `wire` of range_mcc's start fix, index it is to be moved from, else None) (live_start);
    (None, None) when the recorded estimator did not start as range_mcc in the recording."""
    health = _first(wire, keys.key(Topic.ANCHOR_HEALTH), AnchorHealthSet)
    first = _first_estimate(wire, keys)
    if health is None or first is None or first[1].estimator != EstimatorKind.RANGE_MCC:
        return None, None
    fix_key = keys.key(Topic.FIX)
    set_types = {keys.key(Topic.RANGES): RangeSet, keys.key(Topic.TDOA): TdoaSet}
    sets: list[tuple[int, float]] = []  # (index, stamp) of the range and TDoA sets
    fixes: list[tuple[int, float]] = []  # (index, stamp) of the real fixes
    for i, m in enumerate(wire):  # a stamp of no estimator period (a forged 1e308) is left out of both
        if m.channel in set_types and (st := _stamp(m, set_types[m.channel])) is not None:
            if math.isfinite(st * rate_hz):
                sets.append((i, st))
        elif m.channel == fix_key:
            try:
                fix = decode(m.data, UwbFix)
            except MessageError:
                continue
            if fix.n_used > 0 and math.isfinite(fix.stamp * rate_hz):
                fixes.append((i, fix.stamp))
    s1 = next((i for i, st in sets if st == health[1].stamp and i < health[0]), None)
    se = next((i for i, st in sets if st == first[1].fix_stamp and s1 is not None and s1 <= i < first[0]), None)
    if s1 is None or se is None:
        return None, None
    quiet = [period_index(st, rate_hz) for i, st in sets if s1 <= i < se]  # sets that gave no Estimate
    lo, hi = max(quiet, default=-math.inf), period_index(first[1].fix_stamp, rate_hz)

    def fits(stamp: float) -> bool:
        return lo <= period_index(stamp, rate_hz) < hi

    before = [(i, st) for i, st in fixes if i < s1]
    if before and fits(before[-1][1]):
        return before[-1][0], None
    late = next((i for i, st in fixes if s1 < i < se and st <= health[1].stamp and fits(st)), None)
    if late is not None:
        return s1, late
    return (before[-1][0] if before else None), None


def _first_fix_used(wire: list[Any], keys: Keys) -> int:
    """Index in `wire` of the first fix the recorded estimator can have started from: the one before the
    fix of its first estimate (the start rule takes a fix and the one before it, EstimatorCore); 0 when
    nothing was estimated."""
    fix_key = keys.key(Topic.FIX)
    first = _first_estimate(wire, keys)
    if first is None:
        return 0
    previous = 0
    for i, m in enumerate(wire):
        if m.channel != fix_key:
            continue
        stamp = _stamp(m, UwbFix)
        if stamp is None:
            continue
        if stamp >= first[1].fix_stamp:
            return previous
        previous = i
    return previous


def _vs_recorded(replayed: list[Estimate], recorded: list[Estimate]) -> dict[str, Any]:
    """How far the replayed estimates are from the recorded ones of the same stamp and fix (or range set)
    stamp (range_mcc stamps two estimates alike when no IMU sample came between their range sets):
    max_abs_diff_m in x and y (m), max_abs_state_diff over the whole 10-state and its covariance (their
    units). `replayed` counts the replayed estimates up to the last recorded one; those after it (the
    recording stopped before the live estimator answered its last inputs) are counted apart."""
    by_stamp = {(e.stamp, e.fix_stamp): e for e in recorded}
    last = max((e.stamp for e in recorded), default=-math.inf)
    after = sum(1 for e in replayed if e.stamp > last)
    pairs = [(e, r) for e in replayed if (r := by_stamp.get((e.stamp, e.fix_stamp))) is not None]
    diffs = [max(abs(e.state[X] - r.state[X]), abs(e.state[Y] - r.state[Y])) for e, r in pairs]
    state = [max(max(abs(a - b) for a, b in zip(e.state, r.state, strict=True)),
                 max(abs(a - b) for a, b in zip(e.covariance, r.covariance, strict=True))) for e, r in pairs]
    return {"matched": len(diffs), "recorded": len(recorded), "replayed": len(replayed) - after,
            "replayed_after_the_recorded_end": after,
            "max_abs_diff_m": float(max(diffs)) if diffs else None,
            "max_abs_state_diff": float(max(state)) if state else None}


def _epochs(rl: RangeLog, period: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(epoch stamps (m,), ranges (m, anchors) m, valid (m, anchors)): per epoch (t - period, t] the
    latest range of each anchor, the non-empty epochs only (epoch k at t0 + k period, so a gap in the
    stamps costs nothing)."""
    ids = list(rl.anchors)
    col = {a: i for i, a in enumerate(ids)}
    t0 = float(rl.t[0])
    k = np.ceil((rl.t - t0) / period - 1e-9).astype(np.int64)  # epoch index: t in (t0 + (k-1) h, t0 + k h]
    index, row = np.unique(k, return_inverse=True)
    ranges = np.zeros((len(index), len(ids)))
    valid = np.zeros((len(index), len(ids)), dtype=bool)
    for ri, a, r in zip(row.tolist(), rl.anchor.tolist(), rl.r.tolist(), strict=True):
        ranges[ri, col[a]] = r
        valid[ri, col[a]] = True
    return t0 + index * period, ranges, valid


def no_estimate_reason(kind: str, epochs: int, fixes: int, fix_kind: str, mode: str, need: int) -> str:
    """Why a range log's replay gave no estimate, in one line (the summary's "no_estimate")."""
    if fixes == 0:
        return (f"no estimate: none of the {epochs} epochs gave a {fix_kind} fix (a {mode} {fix_kind} fix needs "
                f"{need} anchors in one UWB period), so {kind} never started")
    return (f"no estimate: {kind} never started from the {fixes} fixes (its start checks each fix against the "
            "measurements: see the estimator's tuning, docs/RECORDINGS.md)")


def _check_not_before_zero(rl: RangeLog) -> None:
    # The replay's clock starts at 0 s (SimLoop): a log's stamps are only relative, but must be >= 0.
    for name, t in (("ranges.csv", rl.t), ("tdoa.csv", rl.tdoa_t)):
        if len(t) and t[0] < 0:
            raise RecordingError(f"{rl.folder / name}: stamp {float(t[0]):g} s is before 0 s: a range log's "
                                 "stamps must be >= 0 s (shift them; docs/RECORDINGS.md)")


def replay_range_log(folder: str | Path, *, estimator: str | None = None, time_scale: float | None = None,
                     cfg: StackConfig | None = None, observe: Observer | None = None,
                     stop: threading.Event | None = None) -> ReplayResult:
    """Run the estimator service on the range log in `folder` (module docstring)."""
    from uwbquad.services.uwb.multilateration import Multilaterator

    rl = read_range_log(folder)
    _check_not_before_zero(rl)
    if len(rl.tdoa_t):  # TDoA rows (tdoa.csv): flight/tdoa_replay.py
        from uwbquad.flight.tdoa_replay import replay_tdoa_log

        result: ReplayResult = replay_tdoa_log(rl, cfg, estimator=estimator, time_scale=time_scale,
                                               observe=observe, stop=stop)
        return result
    ids = list(rl.anchors)
    anchor_xyz = np.array([rl.anchors[a] for a in ids])
    ml, altitude = log_multilaterator(rl, anchor_xyz, Multilaterator, "fix")
    cfg = _with_estimator(range_log_config(cfg, ml.mode, altitude), estimator)
    keys = Keys(cfg.root, cfg.vehicle)
    period = 1.0 / cfg.uwb.rate_hz
    stamps, ranges, valid = _epochs(rl, period)
    loop = SimLoop(cfg.seed, mission_start=float(stamps[0]))
    loop.run_until(float(stamps[0]) - period if stamps[0] - period > 0 else 0.0)
    bus = loop.bus("estimator", keys, links=cfg.links, bus_cfg=cfg.bus)
    build_service("estimator", bus, cfg)
    source = loop.bus("uwb", keys, bus_cfg=cfg.bus)
    collector = _Collector(loop.bus("replay", keys, bus_cfg=cfg.bus))
    if observe is not None:
        observe(loop.bus("dashboard", keys, bus_cfg=cfg.bus), cfg)
    n = len(ids)
    layout = AnchorLayout(stamp=loop.now, anchor_ids=ids, positions=anchor_xyz.ravel().tolist(),
                          occluded=[False] * n, nlos_bias=[0.0] * n, nlos_spread=[0.0] * n,
                          nlos_dropout=[0.0] * n, heavy_tail=[False] * n)
    source.publish(Topic.ANCHORS, layout)
    failed = 0
    fixes: list[tuple[float, float, float]] = []  # (t s, x m, y m) of the real fixes

    def epoch(k: int) -> None:
        nonlocal failed
        t = float(stamps[k])
        r, v = ranges[k], valid[k]
        source.publish(Topic.RANGES, RangeSet(stamp=t, anchor_ids=ids, ranges=r.tolist(), valid=v.tolist(),
                                              nlos=[False] * n))
        fix = ml.solve(r, v)
        if fix.ok:
            fixes.append((t, float(fix.position[0]), float(fix.position[1])))
            source.publish(Topic.FIX, UwbFix(stamp=t, position=fix.position.tolist(), n_used=fix.n_used,
                                             residual_rms=fix.residual_rms, filtered=False))
        else:  # published as zeros, as the Pozyx does; the estimator coasts
            failed += 1
            source.publish(Topic.FIX, UwbFix(stamp=t, position=[0.0, 0.0, 0.0], n_used=0, residual_rms=0.0,
                                             filtered=False))

    busy = [float(stamps[k]) for k in range(len(stamps)) if valid[k].any()]
    for k in range(len(stamps)):
        if valid[k].any():
            loop.schedule(float(stamps[k]), epoch, k)
    if observe is not None and rl.truth is not None:  # for the dashboard: the truth as the plant's
        def truth(p: list[float]) -> None:
            source.publish(Topic.TRUTH, TruthState(stamp=loop.now, position=p, velocity=[0.0] * 3,
                                                   attitude=[0.0] * 3, rates=[0.0] * 3))
        for ti, p in zip(rl.truth[0].tolist(), rl.truth[1].tolist(), strict=True):
            if ti >= loop.now:
                loop.schedule(ti, truth, p)
                busy.append(ti)
    _run(loop, float(stamps[-1]) + 1e-9, time_scale, stop, busy)
    table = _table(collector.rows, rl.truth)
    summary: dict[str, Any] = {
        "source": "rangelog", "recording": str(rl.folder), "estimator": str(cfg.estimator.kind),
        "measurements": len(rl.t), "epochs": int(valid.any(axis=1).sum()), "failed_fixes": failed,
        "fix_mode": ml.mode, "estimates": len(table),
        "no_estimate": None if len(table) else no_estimate_reason(
            str(cfg.estimator.kind), int(valid.any(axis=1).sum()), len(fixes), "two-way", ml.mode, ml.min_anchors),
        "horizontal_error": _error_metrics(table[:, 11]) if rl.truth is not None else None,
        "fix_error": _fix_error(fixes, rl.truth) if rl.truth is not None else None,
        "skipped": dict(rl.skipped), "first_skipped": rl.first_skip or None,
    }
    return ReplayResult("rangelog", str(cfg.estimator.kind), table, summary, dict(rl.skipped))


def _fix_error(fixes: list[tuple[float, float, float]], truth: tuple[np.ndarray, np.ndarray]) -> dict[str, float | int]:
    """The horizontal error of the per-epoch least-squares fixes against the truth (as _table's)."""
    f = np.array(fixes, dtype=float).reshape(-1, 3)
    tt, pp = truth
    f = f[(f[:, 0] >= tt[0]) & (f[:, 0] <= tt[-1])]
    ex, ey = f[:, 1] - np.interp(f[:, 0], tt, pp[:, 0]), f[:, 2] - np.interp(f[:, 0], tt, pp[:, 1])
    return _error_metrics(np.hypot(ex, ey))


def replay(path: str | Path, **kw: Any) -> ReplayResult:
    """Replay `path`: an MCAP file or a range-log folder; RecordingError for anything else."""
    p = Path(path)
    if not p.exists():
        raise RecordingError(f"{p}: no such file or folder")
    if is_range_log(p):
        if kw.pop("vehicle", None) is not None:
            raise RecordingError(f"--vehicle: {p} is a range log, which holds one vehicle and names none")
        return replay_range_log(p, **kw)
    if p.is_file():
        with open(p, "rb") as f:
            magic = f.read(8)
        if magic == b"\x89MCAP0\r\n":
            return replay_mcap(p, **kw)
    raise RecordingError(f"{p}: unknown format (expected an MCAP recording or a range-log folder with "
                         "anchors.csv and ranges.csv or tdoa.csv, optional truth.csv)")


def write_replay_outputs(result: ReplayResult, out: Path) -> list[Path]:
    """out/estimates.csv, out/summary.json and, with truth, out/error.png and out/trajectory.png."""
    out.mkdir(parents=True, exist_ok=True)
    written = [out / "estimates.csv", out / "summary.json"]
    with open(written[0], "w", newline="") as f:
        w = csv.writer(f)
        w.writerow([f"{c} [{u}]" for c, u in zip(ESTIMATE_COLUMNS, ESTIMATE_UNITS, strict=True)])
        for row in result.estimates.tolist():
            w.writerow(["" if isinstance(v, float) and math.isnan(v) else f"{v:.6f}" for v in row])
    written[1].write_text(json.dumps(result.summary, indent=2, sort_keys=True) + "\n")
    data = result.estimates
    if result.summary.get("horizontal_error") and np.isfinite(data[:, 11]).any():
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(8, 3.5))
        ax.plot(data[:, 0] - data[0, 0], data[:, 11], lw=0.8)
        ax.set_xlabel("time since the first estimate, s")
        ax.set_ylabel("horizontal error, m")
        ax.set_title(f"{result.estimator}: error against the recorded truth")
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(out / "error.png", dpi=120)
        plt.close(fig)
        fig, ax = plt.subplots(figsize=(6, 6))
        ax.plot(data[:, 9], data[:, 10], "k-", lw=1.0, label="truth")
        ax.plot(data[:, 1], data[:, 2], "-", lw=0.8, label=f"estimate ({result.estimator})")
        ax.set_xlabel("x (east), m")
        ax.set_ylabel("y (north), m")
        ax.set_aspect("equal", adjustable="datalim")
        ax.legend()
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(out / "trajectory.png", dpi=120)
        plt.close(fig)
        written += [out / "error.png", out / "trajectory.png"]
    return written
