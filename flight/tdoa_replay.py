"""Replaying a range log with TDoA rows (flight.rangelog, tdoa.csv) through the estimator service.

Each TDoA row is published as a TdoaSet of one difference at its own stamp (as the TDoA emulator does,
services/uwb/tdoa.py), so the range estimator ("range_mcc", the default) fuses every difference at its
stamp, on the configuration of a two-way log's replay (flight.replay.range_log_config: the
constant-velocity model, and without a configuration the tuning for real, uncalibrated radios). The
rows are also gathered into epochs of one UWB period (h = 1 / uwb.rate_hz: epoch k at
t0 + k h holds the latest difference of each anchor pair in (t0 + (k-1) h, t0 + k h]) and each epoch is
multilaterated (services/uwb/multilateration.py, TdoaMultilaterator: 3d, or 2.5d when the anchors are
coplanar, at the truth's median height, else the anchors' mean height) into the UwbFix that starts the
range estimator and that the paper's estimators take; a failed fix is published as zeros with n_used 0.
The two-way ranges of a log that has both are published as RangeSets in epochs as flight.replay does.
Scoring and outputs are flight.replay's.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from uwbquad.common.bus.sim_bus import SimLoop
from uwbquad.common.config import StackConfig
from uwbquad.common.keys import Keys, Topic
from uwbquad.common.messages import AnchorLayout, RangeSet, TdoaSet, TruthState, UwbFix
from uwbquad.flight.rangelog import RangeLog
from uwbquad.services.graph import build_service
from uwbquad.services.uwb.multilateration import MIN_ANCHORS, TdoaMultilaterator


def tdoa_epochs(rl: RangeLog, period: float, t0: float) -> tuple[np.ndarray, list[dict[tuple[int, int], float]]]:
    """(epoch stamps (m,) s, per epoch {(anchor_i, anchor_j): latest difference m}) of rl's TDoA rows,
    epoch k (at t0 + k period) holding the rows in (t0 + (k-1) period, t0 + k period]: the non-empty
    epochs only, so a gap in the stamps costs nothing."""
    k = np.ceil((rl.tdoa_t - t0) / period - 1e-9).astype(np.int64)
    index, row = np.unique(k, return_inverse=True)
    epochs: list[dict[tuple[int, int], float]] = [{} for _ in range(len(index))]
    for ri, i, j, d in zip(row.tolist(), rl.tdoa_i.tolist(), rl.tdoa_j.tolist(), rl.tdoa_d.tolist(), strict=True):
        epochs[ri][(i, j)] = d
    return t0 + index * period, epochs


def replay_tdoa_log(rl: RangeLog, cfg: StackConfig | None, *, estimator: str | None = None,
                    time_scale: float | None = None, observe: Any = None, stop: threading.Event | None = None) -> Any:
    """Run the estimator service on `rl` (a range log with TDoA rows; module docstring) with the
    configuration of a range log's replay (flight.replay.range_log_config: `cfg`, or the stack's with
    the tuning for real radios; the constant-velocity model), estimator kind `estimator` if given:
    a flight.replay.ReplayResult."""
    from uwbquad.flight.replay import (
        ReplayResult,
        _Collector,
        _epochs,
        _error_metrics,
        _fix_error,
        _run,
        _table,
        _with_estimator,
        log_multilaterator,
        no_estimate_reason,
        range_log_config,
    )

    ids = list(rl.anchors)
    col = {a: k for k, a in enumerate(ids)}
    anchor_xyz = np.array([rl.anchors[a] for a in ids])
    ml, altitude = log_multilaterator(rl, anchor_xyz, TdoaMultilaterator, "TDoA fix")
    cfg = _with_estimator(range_log_config(cfg, ml.mode, altitude), estimator)
    keys = Keys(cfg.root, cfg.vehicle)
    period = 1.0 / cfg.uwb.rate_hz
    t0 = float(min(rl.tdoa_t[0], rl.t[0])) if len(rl.t) else float(rl.tdoa_t[0])
    stamps, epochs = tdoa_epochs(rl, period, t0)
    loop = SimLoop(cfg.seed, mission_start=t0)
    loop.run_until(t0 - period if t0 - period > 0 else 0.0)
    build_service("estimator", loop.bus("estimator", keys, links=cfg.links, bus_cfg=cfg.bus), cfg)
    source = loop.bus("uwb", keys, bus_cfg=cfg.bus)
    collector = _Collector(loop.bus("replay", keys, bus_cfg=cfg.bus))
    if observe is not None:
        observe(loop.bus("dashboard", keys, bus_cfg=cfg.bus), cfg)
    n = len(ids)
    source.publish(Topic.ANCHORS, AnchorLayout(
        stamp=loop.now, anchor_ids=ids, positions=anchor_xyz.ravel().tolist(), occluded=[False] * n,
        nlos_bias=[0.0] * n, nlos_spread=[0.0] * n, nlos_dropout=[0.0] * n, heavy_tail=[False] * n))
    failed = 0
    fixes: list[tuple[float, float, float]] = []  # (t s, x m, y m) of the real fixes

    def row(i: int, j: int, d: float) -> None:
        source.publish(Topic.TDOA, TdoaSet(stamp=loop.now, anchor_i=[i], anchor_j=[j], differences=[d],
                                           valid=[True], nlos=[False]))

    def epoch(k: int) -> None:
        nonlocal failed
        t = float(stamps[k])
        pairs = epochs[k]
        fix = ml.solve([col[i] for i, _ in pairs], [col[j] for _, j in pairs], list(pairs.values()),
                       [True] * len(pairs))
        if fix.ok:
            fixes.append((t, float(fix.position[0]), float(fix.position[1])))
            source.publish(Topic.FIX, UwbFix(stamp=t, position=fix.position.tolist(), n_used=fix.n_used,
                                             residual_rms=fix.residual_rms, filtered=False))
        else:
            failed += 1
            source.publish(Topic.FIX, UwbFix(stamp=t, position=[0.0, 0.0, 0.0], n_used=0, residual_rms=0.0,
                                             filtered=False))

    busy: list[float] = []  # bus times something is put on the bus (_run skips the gaps between)
    for ti, i, j, d in zip(rl.tdoa_t.tolist(), rl.tdoa_i.tolist(), rl.tdoa_j.tolist(), rl.tdoa_d.tolist(),
                           strict=True):
        loop.schedule(ti, row, i, j, d)
        busy.append(ti)
    for k in range(len(stamps)):
        if epochs[k]:
            loop.schedule(float(stamps[k]) + 1e-9, epoch, k)  # after the epoch's own rows
    end = float(stamps[-1])
    if len(rl.t):  # two-way ranges too: their epochs as RangeSets
        r_stamps, ranges, valid = _epochs(rl, period)
        for k in range(len(r_stamps)):
            if valid[k].any():
                busy.append(float(r_stamps[k]))
                loop.schedule(float(r_stamps[k]), lambda k=k: source.publish(Topic.RANGES, RangeSet(
                    stamp=float(r_stamps[k]), anchor_ids=ids, ranges=ranges[k].tolist(), valid=valid[k].tolist(),
                    nlos=[False] * n)))
        end = max(end, float(r_stamps[-1]))
    if observe is not None and rl.truth is not None:
        def truth(p: list[float]) -> None:
            source.publish(Topic.TRUTH, TruthState(stamp=loop.now, position=p, velocity=[0.0] * 3,
                                                   attitude=[0.0] * 3, rates=[0.0] * 3))
        for ti, p in zip(rl.truth[0].tolist(), rl.truth[1].tolist(), strict=True):
            if ti >= loop.now:
                loop.schedule(ti, truth, p)
                busy.append(ti)
    _run(loop, end + 1e-6, time_scale, stop, busy)
    table = _table(collector.rows, rl.truth)
    summary: dict[str, Any] = {
        "source": "rangelog", "recording": str(rl.folder), "estimator": str(cfg.estimator.kind),
        "measurements": len(rl.t) + len(rl.tdoa_t), "tdoa_measurements": len(rl.tdoa_t),
        "epochs": sum(1 for e in epochs if e), "failed_fixes": failed, "fix_mode": ml.mode, "fix": "tdoa",
        "estimates": len(table),
        "no_estimate": None if len(table) else no_estimate_reason(
            str(cfg.estimator.kind), sum(1 for e in epochs if e), len(fixes), "TDoA", ml.mode,
            MIN_ANCHORS[ml.mode] + 1),
        "horizontal_error": _error_metrics(table[:, 11]) if rl.truth is not None else None,
        "fix_error": _fix_error(fixes, rl.truth) if rl.truth is not None else None,
        "skipped": dict(rl.skipped), "first_skipped": rl.first_skip or None,
    }
    return ReplayResult("rangelog", str(cfg.estimator.kind), table, summary, dict(rl.skipped))
