"""`uwbquad bench nlos`: the robust-estimation benchmark, a paired Monte Carlo over seeds
on the deterministic transport: a matrix of UWB scenarios (line of sight, one or two anchors NLOS,
failed fixes as zeros, one anchor per slot, every anchor lost for 5 s, 100 ms delay) flown with every
estimator on the same noise (one seed: one noise, whatever the estimator; services/uwb/core.py).

Estimators: the paper's KF and MCC-KF and the gated KF on the multilaterated fix (services/estimator/
filters.py), the range estimator "range_mcc" (services/estimator/range_filter.py, docs/RANGE_FILTER.md),
and a published robust baseline, a chi-square-gated range EKF: the same range-domain EKF with every
weight 1 (kernel off, `range_kernel_efficiency` 1), no bias states, its innovation gated by the
chi-square validation gate of Bar-Shalom, Li and Kirubarajan, "Estimation with Applications to
Tracking and Navigation" (Wiley, 2001), section 2.5.3 (range_gate_prob 1e-4). It keeps the range
filter's covariance inflation when too many anchors are rejected (the gate alone can lock out).

Per flight, from the recorded estimates (20 Hz) against the plant's truth (horizontal, m): RMSE over
the flight, RMSE over the NLOS (or outage) interval, p95 of the error, the true position's distance
to the setpoint at the end, whether it diverged (flight.recorder) and whether it locked out (an
estimate error above LOCKOUT_ERROR through the last LOCKOUT_WINDOW s). The outage cell also gives the
largest error during the outage and the error RECOVERY_TIME s after the anchors return.
Intervals: 95 % Student t over seeds (bench/stats.py).
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from uwbquad.bench import stats
from uwbquad.bench.executors import Executor
from uwbquad.bench.montecarlo import SERIES, Flight, Outcome, check_run, group, timed_run, versions
from uwbquad.bench.paper import json_safe
from uwbquad.common.config import LinkConfig, OcclusionEvent, StackConfig
from uwbquad.common.errors import ConfigError
from uwbquad.common.keys import Topic
from uwbquad.common.vocabulary import EstimatorKind, RangingSchedule

log = logging.getLogger(__name__)

DEFAULT_SEEDS = 30
SECONDS = 60.0
NLOS_T = 27.0           # s, an anchor goes NLOS (as in the paper's experiment)
NLOS_ANCHORS = (2, 0)   # the first, then the second occluded anchor
OUTAGE = (30.0, 35.0)   # s, every anchor lost
DELAY = 0.1             # s on the estimator's ranges and fix
ZERO_FIX_PROB = 0.2     # failed fixes, published as zeros, in the "zeros" cell
RECOVERY_TIME = 3.0     # s after the outage: back within RECOVERY_ERROR
RECOVERY_ERROR = 0.1    # m
LOCKOUT_ERROR = 0.5     # m
LOCKOUT_WINDOW = 5.0    # s

ROBUST = "range_mcc"
BASELINE = "range_gated_ekf"
ESTIMATORS = ("kf", "mcc_kf", "gated_kf", ROBUST, BASELINE)
ESTIMATOR_LABEL = {"kf": "KF", "mcc_kf": "MCC-KF", "gated_kf": "gated KF", ROBUST: "range MCC (new)",
                   BASELINE: "gated range EKF"}


@dataclass(frozen=True)
class Scenario:
    name: str
    label: str
    change: Callable[[StackConfig], StackConfig]
    interval: tuple[float, float] | None  # s, the NLOS or outage interval (None: line of sight throughout)


def _uwb(**changes: Any) -> Callable[[StackConfig], StackConfig]:
    def change(cfg: StackConfig) -> StackConfig:
        return replace(cfg, uwb=replace(cfg.uwb, **changes))
    return change


def _occluded(anchors: Sequence[int], **changes: Any) -> Callable[[StackConfig], StackConfig]:
    return _uwb(occlusion_schedule=tuple(OcclusionEvent(NLOS_T, a) for a in anchors), **changes)


def _outage(cfg: StackConfig) -> StackConfig:
    ids = [a.id for a in cfg.uwb.anchors]
    events = (*(OcclusionEvent(OUTAGE[0], a) for a in ids), *(OcclusionEvent(OUTAGE[1], a, False) for a in ids))
    return replace(cfg, uwb=replace(cfg.uwb, occlusion_schedule=events, nlos_dropout=1.0))


def _delayed(cfg: StackConfig) -> StackConfig:
    links = tuple(LinkConfig(service="estimator", topic=t.value, delay=DELAY) for t in (Topic.RANGES, Topic.FIX))
    return replace(cfg, uwb=replace(cfg.uwb, occlusion_schedule=()), links=(*cfg.links, *links))


def scenarios() -> list[Scenario]:
    los = _uwb(occlusion_schedule=())
    nlos = (NLOS_T, SECONDS)
    out = [Scenario("los", "line of sight", los, None)]
    for bias in (0.3, 1.0):
        for heavy in (False, True):
            tail = "heavy-tailed (t3)" if heavy else "Gaussian"
            out.append(Scenario(f"nlos1_b{bias:g}_{'t3' if heavy else 'gauss'}",
                                f"one anchor NLOS, bias {bias:g} m, {tail} excess",
                                _occluded(NLOS_ANCHORS[:1], nlos_bias=bias, nlos_heavy_tail=heavy), nlos))
    out += [
        Scenario("nlos2", "two anchors NLOS (bias 0.6 m, Gaussian)", _occluded(NLOS_ANCHORS), nlos),
        Scenario("zeros", f"failed fixes as zeros (p = {ZERO_FIX_PROB:g})",
                 _uwb(occlusion_schedule=(), fix_fail_prob=ZERO_FIX_PROB, zero_on_failure=True), None),
        Scenario("slot", "one anchor per slot", _uwb(occlusion_schedule=(), schedule=RangingSchedule.SLOT), None),
        Scenario("outage", f"all anchors lost {OUTAGE[0]:g}-{OUTAGE[1]:g} s", _outage, OUTAGE),
        Scenario("delay", f"{DELAY * 1000:g} ms delay on the ranges and fix", _delayed, None),
    ]
    return out


def estimator_config(cfg: StackConfig, name: str) -> StackConfig:
    """cfg flown by estimator `name` (ESTIMATORS); the kind is always set explicitly."""
    e = cfg.estimator
    if name == BASELINE:
        e = replace(e, kind=EstimatorKind.RANGE_MCC, range_kernel_efficiency=1.0, range_estimate_biases=False)
    else:
        e = replace(e, kind=EstimatorKind(name))
    return replace(cfg, estimator=e)


def build_flights(base: StackConfig, cells: Sequence[Scenario], estimators: Sequence[str], seeds: Sequence[int],
                  seconds: float) -> list[Flight]:
    return [Flight((sc.name, est), replace(estimator_config(sc.change(base), est), seed=seed), seconds,
                   keep_series=True)
            for sc in cells for est in estimators for seed in seeds]


def _col(series: np.ndarray, name: str) -> np.ndarray:
    return np.asarray(series[:, SERIES.index(name)], dtype=float)


def flight_metrics(o: Outcome, sc: Scenario, seconds: float) -> dict[str, float]:
    """The per-flight figures of the module docstring (m; lockout and diverged 0/1)."""
    nan = math.nan
    m = {"rmse": nan, "rmse_interval": nan, "p95": nan, "final_vs_setpoint": nan, "diverged": 1.0, "lockout": 0.0,
         "outage_max": nan, "recovered_error": nan}
    s = o.series
    if s is None or len(s) == 0 or o.error is not None:
        return m
    t = _col(s, "t")
    err = np.hypot(_col(s, "est_x") - _col(s, "true_x"), _col(s, "est_y") - _col(s, "true_y"))
    ok = np.isfinite(err)
    m["rmse"] = float(np.sqrt(np.mean(err[ok] ** 2))) if ok.any() else nan
    m["p95"] = float(np.percentile(err[ok], 95)) if ok.any() else nan
    if sc.interval is not None:
        w = ok & (t >= sc.interval[0]) & (t <= sc.interval[1])
        m["rmse_interval"] = float(np.sqrt(np.mean(err[w] ** 2))) if w.any() else nan
    m["final_vs_setpoint"] = o.metric("final_position_error")
    m["diverged"] = float(o.diverged)
    tail = ok & (t >= seconds - LOCKOUT_WINDOW)
    m["lockout"] = float(bool(tail.any()) and bool(np.all(err[tail] > LOCKOUT_ERROR)))
    if sc.name == "outage":
        during = ok & (t >= OUTAGE[0]) & (t <= OUTAGE[1])
        m["outage_max"] = float(np.max(err[during])) if during.any() else nan
        m["recovered_error"] = float(np.interp(OUTAGE[1] + RECOVERY_TIME, t, err))
    return m


METRICS = ("rmse", "rmse_interval", "p95", "final_vs_setpoint", "outage_max", "recovered_error")


def analyse(outcomes: Sequence[Outcome], cells: Sequence[Scenario], seconds: float) -> dict[str, Any]:
    by = group(outcomes)
    res: dict[str, Any] = {}
    for sc in cells:
        row: dict[str, Any] = {}
        for est in ESTIMATORS:
            outs = by.get((sc.name, est), [])
            if not outs:
                continue
            per = [flight_metrics(o, sc, seconds) for o in outs]
            cell: dict[str, Any] = {"seeds": [o.seed for o in outs]}
            for name in METRICS:
                x = np.array([p[name] for p in per])
                if np.all(np.isnan(x)):
                    continue
                cell[name] = stats.t_interval(x).as_dict()
                cell[name]["max"] = float(np.nanmax(x))
                cell[name]["values"] = x.tolist()
            cell["divergences"] = int(sum(p["diverged"] for p in per))
            cell["lockouts"] = int(sum(p["lockout"] for p in per))
            row[est] = cell
        res[sc.name] = {"label": sc.label, "interval": sc.interval, "estimators": row}
    return res


def goals(cells: dict[str, Any]) -> list[dict[str, Any]]:
    """The issue's goals for the new estimator, each with the measured value and whether it is met."""
    def mean(cell: str, metric: str, est: str = ROBUST) -> float:
        c = cells.get(cell, {}).get("estimators", {}).get(est, {}).get(metric)
        return float(c["value"]) if c else math.nan

    def worst(metric: str, names: Sequence[str], est: str = ROBUST) -> float:
        return max((mean(n, metric, est) for n in names if n in cells), default=math.nan)

    nlos1 = [n for n in cells if n.startswith("nlos1_")]
    los = mean("los", "rmse")
    out: list[dict[str, Any]] = [
        {"goal": "one anchor NLOS (+0.3 to +1.0 m): RMSE during the occlusion <= 0.03 m (worst cell, mean)",
         "measured": worst("rmse_interval", nlos1), "limit": 0.03},
        {"goal": "two anchors NLOS: RMSE during the occlusion <= 0.04 m", "measured": mean("nlos2", "rmse_interval"),
         "limit": 0.04},
        {"goal": "line of sight: RMSE <= 0.025 m", "measured": los, "limit": 0.025},
    ]
    for name in ("zeros", "delay", "slot"):
        out.append({"goal": f"{cells[name]['label'] if name in cells else name}: RMSE <= 1.3 x line of sight "
                            f"({1.3 * los:.4f} m)", "measured": mean(name, "rmse"), "limit": 1.3 * los})
    rec = cells.get("outage", {}).get("estimators", {}).get(ROBUST, {}).get("recovered_error")
    out.append({"goal": f"all anchors lost 5 s: within {RECOVERY_ERROR:g} m of the truth {RECOVERY_TIME:g} s "
                        "after they return (every seed: largest)",
                "measured": float(rec["max"]) if rec else math.nan, "limit": RECOVERY_ERROR})
    drift = cells.get("outage", {}).get("estimators", {}).get(ROBUST, {}).get("outage_max")
    out.append({"goal": "all anchors lost 5 s: bounded drift (largest error during the outage, every seed) <= 1 m",
                "measured": float(drift["max"]) if drift else math.nan, "limit": 1.0})
    robust = [c["estimators"].get(ROBUST, {}) for c in cells.values()]
    bad = sum(r.get("divergences", 0) + r.get("lockouts", 0) for r in robust)
    out.append({"goal": "zero divergences and lock-outs over every cell and seed", "measured": float(bad),
                "limit": 0.0})
    for g in out:
        g["met"] = bool(math.isfinite(g["measured"]) and g["measured"] <= g["limit"])
    out.append({"goal": "LIAS recording: 2D RMSE <= 0.6 x the per-epoch least-squares fix", "measured": math.nan,
                "limit": 0.6, "met": None,
                "note": "not flown here: pinned by tests/unit/test_range_filter_real_data.py (docs/RANGE_FILTER.md)"})
    return out


def _fmt(c: dict[str, Any] | None, digits: int = 3) -> str:
    if not c:
        return "-"
    v, lo, hi = c["value"], c["lo"], c["hi"]
    if not math.isfinite(lo):
        return f"{v:.{digits}f}"
    return f"{v:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def table_md(results: dict[str, Any]) -> str:
    cells = results["cells"]
    lines = [f"# bench nlos: {results['n_seeds']} paired seeds, {results['seconds']:g} s flights, deterministic "
             "transport", "",
             "Horizontal error of the estimate against the truth (m), mean over seeds with its 95 % t interval; "
             "NLOS RMSE over the NLOS or outage interval; final: true position to the setpoint at the end; "
             "div/lock: divergences and lock-outs over the seeds.", "",
             "| scenario | estimator | RMSE flight | RMSE NLOS | p95 | final vs setpoint | div | lock |",
             "|---|---|---|---|---|---|---|---|"]
    for cell in cells.values():
        for est, c in cell["estimators"].items():
            lines.append(f"| {cell['label']} | {ESTIMATOR_LABEL[est]} | {_fmt(c.get('rmse'))} | "
                         f"{_fmt(c.get('rmse_interval'))} | {_fmt(c.get('p95'))} | {_fmt(c.get('final_vs_setpoint'))} "
                         f"| {c['divergences']} | {c['lockouts']} |")
    if "outage" in cells:
        lines += ["", f"Outage {OUTAGE[0]:g}-{OUTAGE[1]:g} s: largest error during it, and the error "
                      f"{RECOVERY_TIME:g} s after the anchors return (mean [95 % t], max over seeds):", "",
                  "| estimator | largest during | after return | max after return |", "|---|---|---|---|"]
        for est, c in cells["outage"]["estimators"].items():
            rec = c.get("recovered_error")
            lines.append(f"| {ESTIMATOR_LABEL[est]} | {_fmt(c.get('outage_max'))} | {_fmt(rec)} | "
                         f"{rec['max']:.3f} |" if rec else f"| {ESTIMATOR_LABEL[est]} | - | - | - |")
    lines += ["", "## Goals (the new estimator, range MCC)", "", "| goal | measured | limit | met |",
              "|---|---|---|---|"]
    for g in results["goals"]:
        measured = "-" if not math.isfinite(g["measured"]) else f"{g['measured']:.4g}"
        met = {True: "yes", False: "**no**", None: g.get("note", "-")}[g["met"]]
        lines.append(f"| {g['goal']} | {measured} | {g['limit']:.4g} | {met} |")
    return "\n".join(lines) + "\n"


def error_figure(outcomes: Sequence[Outcome], cells: Sequence[Scenario], seconds: float, path: Path) -> None:
    """Median over seeds of the horizontal estimate error (m) against t (s), one panel per scenario."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    by = group(outcomes)
    cols = 2
    rows = math.ceil(len(cells) / cols)
    fig = Figure(figsize=(11.0, 2.4 * rows))
    grid = np.arange(0.0, seconds, 0.05)
    for k, sc in enumerate(cells):
        ax = fig.add_subplot(rows, cols, k + 1)
        for est in ESTIMATORS:
            runs = [o.series for o in by.get((sc.name, est), []) if o.series is not None and len(o.series)]
            if not runs:
                continue
            errs = np.stack([np.interp(grid, _col(r, "t"), np.hypot(_col(r, "est_x") - _col(r, "true_x"),
                                                                    _col(r, "est_y") - _col(r, "true_y")),
                                       left=np.nan, right=np.nan) for r in runs])
            seen = np.any(np.isfinite(errs), axis=0)  # before the first estimate: nothing to draw
            ax.plot(grid[seen], np.nanmedian(errs[:, seen], axis=0), lw=0.8, label=ESTIMATOR_LABEL[est])
        if sc.interval is not None:
            ax.axvspan(*sc.interval, color="0.9")
        ax.set_yscale("log")
        ax.set_ylim(5e-3, 2.0)
        ax.set_title(sc.label, fontsize=8)
        ax.tick_params(labelsize=7)
        if k == 0:
            ax.legend(fontsize=6)
        if k % cols == 0:
            ax.set_ylabel("error (m)", fontsize=7)
    fig.tight_layout()
    FigureCanvasAgg(fig).print_png(str(path))


def health_series(cfg: StackConfig, seconds: float) -> tuple[np.ndarray, list[int], np.ndarray, np.ndarray,
                                                                np.ndarray]:
    """One flight of cfg (kind range_mcc) recording the AnchorHealthSet stream: (t (n,), anchor ids,
    weight (n, m), bias m (n, m), nlos (n, m))."""
    from uwbquad.common.bus.sim_bus import SimLoop
    from uwbquad.common.keys import Keys
    from uwbquad.common.messages import AnchorHealthSet, Setpoint
    from uwbquad.services.graph import SERVICE_NAMES, build_service

    keys = Keys(cfg.root, cfg.vehicle)
    loop = SimLoop(cfg.seed)
    for name in SERVICE_NAMES:
        build_service(name, loop.bus(name, keys, links=cfg.links, bus_cfg=cfg.bus), cfg)
    probe = loop.bus("probe", keys, bus_cfg=cfg.bus)
    got: list[AnchorHealthSet] = []
    probe.subscribe(Topic.ANCHOR_HEALTH, AnchorHealthSet, got.append)
    probe.publish(Topic.SETPOINT, Setpoint(stamp=0.0, reference=list(cfg.controller.reference)))
    loop.run_until(seconds)
    ids = list(got[0].anchor_ids) if got else []
    return (np.array([m.stamp for m in got]), ids, np.array([m.weight for m in got]),
            np.array([m.bias for m in got]), np.array([m.nlos for m in got]))


def health_figure(base: StackConfig, sc: Scenario, seconds: float, path: Path) -> None:
    """Per-anchor weight and bias estimate of the new estimator against t, one flight (seed 0) of `sc`."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    t, ids, w, b, _ = health_series(replace(estimator_config(sc.change(base), ROBUST), seed=0), seconds)
    fig = Figure(figsize=(9.0, 5.0))
    ax1, ax2 = fig.add_subplot(2, 1, 1), fig.add_subplot(2, 1, 2)
    for k, a in enumerate(ids):
        # The weights are a 0-1 series at 20 Hz per anchor: a 1 s moving mean reads better.
        kernel = np.ones(20) / 20
        ax1.plot(t, np.convolve(w[:, k], kernel, mode="same"), lw=0.8, label=f"anchor {a}")
        ax2.plot(t, b[:, k], lw=0.8, label=f"anchor {a}")
    for ax in (ax1, ax2):
        if sc.interval is not None:
            ax.axvspan(*sc.interval, color="0.92")
        ax.tick_params(labelsize=7)
    ax1.set_ylabel("weight (1 s mean)", fontsize=8)
    ax2.set_ylabel("bias estimate (m)", fontsize=8)
    ax2.set_xlabel("t (s)", fontsize=8)
    ax1.legend(fontsize=6, ncol=3)
    ax1.set_title(f"range MCC, {sc.label}, seed 0", fontsize=9)
    fig.tight_layout()
    FigureCanvasAgg(fig).print_png(str(path))


def run(base: StackConfig, seeds: Sequence[int], seconds: float, *, jobs: int, out: Path,
        only: Sequence[str] = (), progress: bool = True, executor: Executor | None = None) -> dict[str, Any]:
    cells = [sc for sc in scenarios() if not only or sc.name in only]
    flights = build_flights(base, cells, ESTIMATORS, seeds, seconds)
    outcomes, timing = timed_run(flights, jobs, "nlos", progress, executor)
    analysed = analyse(outcomes, cells, seconds)
    results: dict[str, Any] = {
        "seeds": list(seeds), "n_seeds": len(seeds), "seconds": seconds, "jobs": jobs,
        "estimators": {e: ESTIMATOR_LABEL[e] for e in ESTIMATORS}, "cells": analysed, "goals": goals(analysed),
        "timing": asdict(timing), "config": asdict(base), "versions": versions(),
        "method": {"interval": "95 % Student t over seeds", "paired": "every estimator flies each seed's noise",
                   "lockout": f"error > {LOCKOUT_ERROR:g} m through the last {LOCKOUT_WINDOW:g} s",
                   "baseline": "chi-square-gated range EKF (Bar-Shalom, Li, Kirubarajan 2001, sec. 2.5.3): "
                               "range_mcc with kernel_efficiency 1 and no bias states"},
    }
    out.mkdir(parents=True, exist_ok=True)
    error_figure(outcomes, cells, seconds, out / "error_over_time.png")
    figures = ["error_over_time.png"]
    shown = next((sc for sc in cells if sc.name == "nlos1_b1_gauss"), None)
    if shown is not None:
        health_figure(base, shown, seconds, out / "anchor_health.png")
        figures.append("anchor_health.png")
    results["figures"] = figures
    (out / "results.json").write_text(json.dumps(json_safe(results), indent=1) + "\n")
    (out / "table.md").write_text(table_md(results))
    return results


def run_nlos(seeds: int, out: Path, jobs: int, *, seconds: float = 60.0, only: Sequence[str] = (),
             config: StackConfig | None = None, progress: bool = True,
             executor: Executor | None = None) -> dict[str, Any]:
    """Fly seeds 0..seeds-1 of every scenario (or those named in `only`) with every estimator on `jobs`
    worker processes (or on `executor`, bench.executors), and write results.json, table.md and the
    figures to `out`; checked first."""
    known = [sc.name for sc in scenarios()]
    unknown = [s for s in only if s not in known]
    if unknown:
        raise ConfigError(f"--only names unknown scenarios {unknown}; scenarios are {known}")
    check_run(seeds, seconds, jobs)
    return run(config if config is not None else StackConfig(), list(range(seeds)), seconds, jobs=jobs, out=out,
               only=only, progress=progress, executor=executor)


def report(results: dict[str, Any], out: Path) -> str:
    t = results["timing"]
    return "\n".join([table_md(results).rstrip("\n"),
                      f"wall time {t['wall_s']:.1f} s for {t['flights']} flights on {results['jobs']} worker(s)",
                      f"wrote {out / 'results.json'}, {out / 'table.md'} and {', '.join(results['figures'])}"])
