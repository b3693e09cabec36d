"""`uwbquad bench paper`: the paper's experiment (section VI-B, Table II, Figures 4-5) as a paired
Monte Carlo over seeds, on the deterministic transport (default) or on the in-process zenoh stack.

Hover at r = (2 m, 4 m, 0 rad) from (3 m, 3 m); the Pozyx-like fix at 20 Hz (a) through the moving
median of the last 5 fixes, (b) unfiltered, a failed fix arriving as (0, 0, 0); one anchor occluded
from t = 27 s; KF against MCC-KF. The KF and MCC-KF flights of a seed share cfg.seed and so see the
same noise (common random numbers), which makes the paired decrease far tighter than two
independent samples would.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from enum import Enum
from pathlib import Path
from typing import Any

import numpy as np

from uwbquad.bench import stats
from uwbquad.bench.executors import Executor
from uwbquad.bench.montecarlo import (
    LATE_FACTOR,
    Flight,
    Outcome,
    Timing,
    Transport,
    check_output_dir,
    check_run,
    group,
    occlusion_time,
    timed_run,
    values,
    versions,
    workers_text,
)
from uwbquad.common.config import LinkConfig, StackConfig
from uwbquad.common.errors import ConfigError
from uwbquad.common.keys import Topic
from uwbquad.common.vocabulary import Eq13Denominator, EstimatorKind

log = logging.getLogger(__name__)

SCENARIOS = {
    "median": "moving median of the last 5 fixes (Pozyx 'average median')",
    "none": "no pre-filter; a failed fix arrives as (0, 0, 0)",
}
SCENARIO_LABEL = {"median": "average median", "none": "none"}
ESTIMATORS = ("kf", "mcc_kf")
ESTIMATOR_LABEL = {"kf": "KF", "mcc_kf": "MCC-KF"}
METRICS = ("mse_est_vs_ref", "mse_true_vs_ref", "rmse_est_vs_true")
METRIC_LABEL = {
    "mse_est_vs_ref": "MSE est. vs ref. (m²) [paper's metric]",
    "mse_true_vs_ref": "MSE true vs ref. (m²)",
    "rmse_est_vs_true": "RMSE est. vs true (m)",
}
# Table II of the paper: MSE of the estimated (x, y) against the reference, m^2, and the decrease.
PAPER_TABLE_II = {
    "median": {"kf": 0.066, "mcc_kf": 0.057, "decrease": 0.136},
    "none": {"kf": 0.107, "mcc_kf": 0.048, "decrease": 0.551},
}
MEDIAN_WINDOW = 5
UWB_PERIOD = 0.05  # s, one Pozyx sample at 20 Hz
BOOT_SEED = 20200710
N_BOOT = 10_000
ZENOH_DEFAULT_SEEDS = 4
DEFAULT_SEEDS = 30


def paper_config(cfg: StackConfig) -> StackConfig:
    """cfg as the paper flew it where our defaults differ: the paper's controller (eq. 17) has no
    anti-windup, so the "paper" row runs without it and an extra row shows it on."""
    return replace(cfg, controller=replace(cfg.controller, anti_windup=False))


def scenario_config(cfg: StackConfig, scenario: str) -> StackConfig:
    """cfg with the pre-filter of `scenario` ("median" or "none"); failed fixes are published as
    zeros in both, as the Pozyx firmware does; the median then sees them among its 5 fixes."""
    if scenario == "median":
        return replace(cfg, uwb=replace(cfg.uwb, median_window=MEDIAN_WINDOW, zero_on_failure=True))
    if scenario == "none":
        return replace(cfg, uwb=replace(cfg.uwb, median_window=0, zero_on_failure=True))
    raise ConfigError(f"scenario must be one of {tuple(SCENARIOS)}, got {scenario!r}")


def estimator_config(cfg: StackConfig, kind: str) -> StackConfig:
    return replace(cfg, estimator=replace(cfg.estimator, kind=EstimatorKind(kind)))


def _with_fix_delay(delay: float) -> Callable[[StackConfig], StackConfig]:
    def change(cfg: StackConfig) -> StackConfig:
        others = tuple(lk for lk in cfg.links if not (lk.service == "estimator" and lk.topic == Topic.FIX.value))
        return replace(cfg, links=(*others, LinkConfig(service="estimator", topic=Topic.FIX.value, delay=delay)))
    return change


@dataclass(frozen=True)
class Row:
    """One line of the results: a change to the base configuration, flown for the given scenarios
    and estimators. An estimator a row does not fly (the change does not touch it) is paired with
    the same seeds' flights of the "paper" row."""

    name: str
    label: str
    change: Callable[[StackConfig], StackConfig]
    settings: dict[str, Any] = field(default_factory=dict)
    estimators: tuple[str, ...] = ESTIMATORS
    scenarios: tuple[str, ...] = tuple(SCENARIOS)


def paper_row(base: StackConfig) -> Row:
    e, c = base.estimator, base.controller
    label = (f"paper (r_xy {e.r_xy:g} m², eq. 13 denominator {e.mcc_denominator}, sigma {e.sigma:g}, "
             f"anti-windup {'on' if c.anti_windup else 'off'})")
    return Row("paper", label, lambda cfg: cfg, {})


def extra_rows(base: StackConfig) -> list[Row]:
    """The other reading of R (mm² vs as typed), the other eq. 13 denominator, the fix delayed by
    1-3 UWB samples (with and without the median), anti-windup toggled, and the readings of
    docs/FIDELITY.md that can change a result: the paper's start at x0 without re-lock, eq. 17 on the
    a-priori estimate, eq. 13's norm as ||A v|| (at the default sigma and at the sigma that keeps the
    kernel's width on the position channels), and the attitude entry "1" read in the other unit.
    The yaw loop's order and the augmented system of the gain have no row (FIDELITY.md says why)."""
    from uwbquad.common.config import EstimatorConfig

    e, c = base.estimator, base.controller
    rows: list[Row] = []
    start_x0 = not e.init_from_first_fix and e.relock_after == 0  # the base already starts as the paper
    relock = EstimatorConfig().relock_after if start_x0 else 0
    rows.append(Row("start_first_fix" if start_x0 else "start_x0",
                    f"start at two agreeing fixes, re-lock after {relock} steps" if start_x0
                    else "start at x0 (3, 3) as the paper, no re-lock",
                    lambda cfg: replace(cfg, estimator=replace(
                        cfg.estimator, init_from_first_fix=start_x0, relock_after=relock)),
                    {"estimator.init_from_first_fix": start_x0, "estimator.relock_after": relock}))
    prior = not c.prior_estimate
    rows.append(Row(f"eq17_{'prior' if prior else 'posterior'}",
                    f"eq. 17 on the {'a-priori estimate x_k|k-1' if prior else 'posterior x_k|k'}",
                    lambda cfg: replace(cfg, controller=replace(cfg.controller, prior_estimate=prior)),
                    {"controller.prior_estimate": prior}))
    product = not e.mcc_product_norm
    norm = "||R^-1 v|| (the paper's notation)" if product else "sqrt(v' R^-1 v)"
    # ||R^-1 v|| = |v| / r_xy on a position channel where sqrt(v' R^-1 v) = |v| / sqrt(r_xy).
    width = 1.0 / math.sqrt(e.r_xy) if product else math.sqrt(e.r_xy)
    def with_norm(sig: float) -> Callable[[StackConfig], StackConfig]:
        return lambda cfg: replace(cfg, estimator=replace(cfg.estimator, mcc_product_norm=product, sigma=sig))

    for name, sig in (("", e.sigma), ("_sigma_scaled", e.sigma * width)):
        rows.append(Row(f"eq13_norm_{'product' if product else 'mahalanobis'}{name}",
                        f"eq. 13 norm {norm}, sigma {sig:.4g}", with_norm(sig),
                        {"estimator.mcc_product_norm": product, "estimator.sigma": sig}, estimators=("mcc_kf",)))
    deg2, rad2 = (math.pi / 180.0) ** 2, 1.0
    other_att = rad2 if math.isclose(e.r_attitude, deg2) else deg2
    unit = "rad2" if other_att == rad2 else "deg2"
    rows.append(Row(f"r_attitude_{unit}",
                    f"r_attitude = {other_att:.3g} rad² (the paper's 1 read as {unit.replace('2', '²')})",
                    lambda cfg: replace(cfg, estimator=replace(cfg.estimator, r_attitude=other_att)),
                    {"estimator.r_attitude": other_att}))
    mm2, typed = 500e-6, 500.0
    other_r = typed if math.isclose(e.r_xy, mm2) else mm2
    rows.append(Row(f"r_xy_{other_r:g}",
                    f"r_xy = {other_r:g} m² ({'500 as typed' if other_r == typed else '500 read as mm²'})",
                    lambda cfg: replace(cfg, estimator=replace(cfg.estimator, r_xy=other_r)),
                    {"estimator.r_xy": other_r}))
    other_d = Eq13Denominator.LITERAL if e.mcc_denominator == Eq13Denominator.IZANLOO else Eq13Denominator.IZANLOO
    rows.append(Row(f"denominator_{other_d}", f"eq. 13 denominator {other_d}",
                    lambda cfg: replace(cfg, estimator=replace(cfg.estimator, mcc_denominator=other_d)),
                    {"estimator.mcc_denominator": other_d}, estimators=("mcc_kf",)))
    for k in (1, 2, 3):
        d = round(k * UWB_PERIOD, 6)
        rows.append(Row(f"delay_{k}", f"fix delayed {k} sample{'s' if k > 1 else ''} ({d:g} s)",
                        _with_fix_delay(d), {"links": f"estimator<-{Topic.FIX.value} delay {d:g} s"}))
    aw = not c.anti_windup
    rows.append(Row(f"anti_windup_{'on' if aw else 'off'}", f"anti-windup {'on' if aw else 'off'}",
                    lambda cfg: replace(cfg, controller=replace(cfg.controller, anti_windup=aw)),
                    {"controller.anti_windup": aw}))
    return rows


def build_flights(base: StackConfig, rows: Sequence[Row], seeds: Sequence[int], seconds: float, *,
                  transport: Transport = Transport.DETERMINISTIC, time_scale: float = 4.0,
                  keep_series: Sequence[str] = ("paper",)) -> list[Flight]:
    flights = []
    for row in rows:
        for scen in row.scenarios:
            for est in row.estimators:
                cfg = estimator_config(row.change(scenario_config(base, scen)), est)
                for seed in seeds:
                    flights.append(Flight((row.name, scen, est), replace(cfg, seed=seed), seconds,
                                          keep_series=row.name in keep_series, transport=transport,
                                          time_scale=time_scale))
    return flights


def _boot_rng(*parts: str) -> np.random.Generator:
    return np.random.default_rng([BOOT_SEED, zlib.crc32("/".join(parts).encode())])


def _converged(o: Outcome) -> bool:
    return not o.diverged


# Results: frozen dataclasses, produced by the analysis functions below and read by the renderers.

@dataclass(frozen=True)
class EstimatorStats:
    """One estimator's flights of one row and scenario: per-metric t-intervals over all seeds
    (diverged flights included; `metrics_converged` over the converged ones when some diverged),
    after the occlusion, mean L_k, zero fixes, re-initialisations and pacing."""

    n: int
    diverged: int
    diverged_seeds: tuple[int, ...]
    errors: dict[str, str]
    metrics: dict[str, stats.Interval]
    after_occlusion: dict[str, stats.Interval]
    mean_mcc_weight: stats.Interval
    zero_fixes: stats.Interval
    relocks: float
    relocked_seeds: tuple[int, ...]
    dropped_messages_mean: float
    estimate_interval_max: float
    late_estimate_fraction: float
    metrics_converged: dict[str, stats.Interval] | None = None


@dataclass(frozen=True)
class PairStats:
    """KF against MCC-KF on the same seeds: the decrease 1 - mean(MCC)/mean(KF) with its paired
    bootstrap interval, the paired t-interval of MCC - KF, and in how many seeds MCC-KF did better;
    `decrease_converged` over the seeds where both converged, when some did not."""

    n: int
    pairs_both_converged: int
    decrease: dict[str, stats.Interval]
    difference: dict[str, stats.Interval]
    mcc_better_seeds: dict[str, int]
    decrease_converged: dict[str, stats.Interval] | None = None


@dataclass(frozen=True)
class ScenarioResult:
    """A row's flights of one pre-filter; `borrowed_from[est]` = "paper" where the row did not fly
    that estimator and the paper row's flights of the same seeds stand in."""

    estimators: dict[str, EstimatorStats]
    borrowed_from: dict[str, str]
    paired: PairStats | None


@dataclass(frozen=True)
class RowResult:
    name: str
    label: str
    settings: dict[str, Any]
    scenarios: dict[str, ScenarioResult]


@dataclass(frozen=True)
class AgreementItem:
    scenario: str
    estimator: str
    metric: str
    zenoh: stats.Interval
    deterministic: stats.Interval
    overlap: bool


@dataclass(frozen=True)
class TransportAgreement:
    """The zenoh paper row against the deterministic one on the same seeds."""

    n_seeds: int
    items: tuple[AgreementItem, ...]

    @property
    def all_overlap(self) -> bool:
        return all(i.overlap for i in self.items)


@dataclass(frozen=True)
class FlightRecord:
    """One flight's figures, as results.json lists them."""

    row: str
    scenario: str
    estimator: str
    seed: int
    summary: dict[str, Any]
    after_occlusion: dict[str, Any] | None
    dropped: dict[str, dict[str, int]]
    error: str | None
    wall_s: float
    cpu_s: float


@dataclass(frozen=True)
class Representative:
    """The seed drawn as lines in a figure (the median one, see representative_seed_index)."""

    scenario: str
    figure_no: int
    index: int
    seed: int


@dataclass(frozen=True)
class PaperResults:
    """Everything `bench paper` measured: the rows, the run's timing, and for zenoh the agreement
    with the deterministic transport on the same seeds."""

    transport: Transport
    seeds: tuple[int, ...]
    seconds: float
    time_scale: float | None
    occlusion_t: float | None
    rows: dict[str, RowResult]
    timing: Timing
    config: StackConfig
    versions: dict[str, str]
    flights: tuple[FlightRecord, ...]
    representatives: tuple[Representative, ...]
    deterministic_same_seeds: dict[str, RowResult] | None = None
    deterministic_timing: Timing | None = None
    agreement: TransportAgreement | None = None

    @property
    def n_seeds(self) -> int:
        return len(self.seeds)

    @property
    def diverged_flights(self) -> int:
        return sum(bool(f.summary.get("diverged")) or f.error is not None for f in self.flights)


def estimator_stats(outs: Sequence[Outcome]) -> EstimatorStats:
    """Per-metric t-intervals over all seeds (diverged flights included) and, when some diverged,
    also over the converged ones; the diverged seeds by number; mean L_k, zero fixes, drops."""
    conv = [o for o in outs if _converged(o)]
    return EstimatorStats(
        n=len(outs),
        diverged=len(outs) - len(conv),
        diverged_seeds=tuple(o.seed for o in outs if not _converged(o)),
        errors={str(o.seed): o.error for o in outs if o.error},
        metrics={m: stats.t_interval(values(outs, m)) for m in METRICS},
        after_occlusion={
            m: stats.t_interval([float(o.after_occlusion.get(m, math.nan)) for o in outs])
            for m in METRICS} if all(o.after_occlusion for o in outs) else {},
        mean_mcc_weight=stats.t_interval(values(outs, "mean_mcc_weight")),
        zero_fixes=stats.t_interval(values(outs, "zero_fixes")),
        relocks=float(np.sum(values(outs, "relocks"))),
        relocked_seeds=tuple(o.seed for o in outs if o.metric("relocks") > 0),
        dropped_messages_mean=float(np.mean([o.dropped_total for o in outs])) if outs else math.nan,
        estimate_interval_max=float(np.max(values(outs, "estimate_interval_max"))) if outs else math.nan,
        late_estimate_fraction=float(np.mean(values(outs, "late_estimate_fraction"))) if outs else math.nan,
        metrics_converged={m: stats.t_interval(values(conv, m)) for m in METRICS} if len(conv) < len(outs)
        else None,
    )


def pair_stats(kf: Sequence[Outcome], mcc: Sequence[Outcome], tag: tuple[str, ...]) -> PairStats:
    """Paired decrease 1 - mean(MCC)/mean(KF) of each metric with its bootstrap interval, the paired
    t-interval of MCC - KF, and in how many seeds MCC-KF did better; over all seeds, and over the
    seeds where both converged when some did not."""
    seeds = [o.seed for o in kf]
    if seeds != [o.seed for o in mcc]:
        raise ConfigError(f"KF and MCC-KF flights of {tag} are not paired seed by seed")
    both = [i for i in range(len(kf)) if _converged(kf[i]) and _converged(mcc[i])]
    decrease: dict[str, stats.Interval] = {}
    difference: dict[str, stats.Interval] = {}
    better: dict[str, int] = {}
    dec_conv: dict[str, stats.Interval] | None = {} if len(both) < len(kf) else None
    for m in METRICS:
        a, b = values(kf, m), values(mcc, m)
        decrease[m] = stats.paired_decrease(a, b, rng=_boot_rng(*tag, m), n_boot=N_BOOT)
        difference[m] = stats.paired_difference(a, b)
        better[m] = int(np.sum(b < a))
        if dec_conv is not None:
            dec_conv[m] = stats.paired_decrease(a[both], b[both], rng=_boot_rng(*tag, m, "converged"),
                                                n_boot=N_BOOT)
    return PairStats(len(kf), len(both), decrease, difference, better, dec_conv)


def analyse(outcomes: Sequence[Outcome], rows: Sequence[Row]) -> dict[str, RowResult]:
    by = group(outcomes)
    out: dict[str, RowResult] = {}
    for row in rows:
        scen_res: dict[str, ScenarioResult] = {}
        for scen in row.scenarios:
            ests: dict[str, EstimatorStats] = {}
            source: dict[str, str] = {}
            for est in ESTIMATORS:
                key = (row.name, scen, est)
                if key not in by:
                    key = ("paper", scen, est)
                    source[est] = "paper"
                if key in by:
                    ests[est] = estimator_stats(by[key])
            kf_key = (row.name if "kf" in row.estimators else "paper", scen, "kf")
            mcc_key = (row.name if "mcc_kf" in row.estimators else "paper", scen, "mcc_kf")
            paired = (pair_stats(by[kf_key], by[mcc_key], (row.name, scen))
                      if kf_key in by and mcc_key in by else None)
            scen_res[scen] = ScenarioResult(ests, source, paired)
        out[row.name] = RowResult(row.name, row.label, dict(row.settings), scen_res)
    return out


def representative_seed_index(kf: Sequence[Outcome], mcc: Sequence[Outcome]) -> int:
    """The seed whose KF + MCC-KF paper metric is the median over seeds (the lower middle one)."""
    total = values(kf, "mse_est_vs_ref") + values(mcc, "mse_est_vs_ref")
    order = np.argsort(np.where(np.isfinite(total), total, np.inf), kind="stable")
    return int(order[(len(order) - 1) // 2])


FIGURES = ((4, "median"), (5, "none"))  # the paper's figure number of each pre-filter


def representatives(outcomes: Sequence[Outcome]) -> tuple[Representative, ...]:
    """For each figure whose flights kept their series, the representative seed."""
    by = group(outcomes)
    reps = []
    for fig_no, scen in FIGURES:
        kf, mcc = by.get(("paper", scen, "kf"), []), by.get(("paper", scen, "mcc_kf"), [])
        if not kf or not mcc or any(o.series is None for o in (*kf, *mcc)):
            continue
        i = representative_seed_index(kf, mcc)
        reps.append(Representative(scen, fig_no, i, kf[i].seed))
    return tuple(reps)


def transport_agreement(zenoh_rows: dict[str, RowResult], det_rows: dict[str, RowResult],
                        n_seeds: int) -> TransportAgreement:
    items = []
    for scen, entry in zenoh_rows["paper"].scenarios.items():
        for est, e in entry.estimators.items():
            for m in METRICS:
                z = e.metrics[m]
                d = det_rows["paper"].scenarios[scen].estimators[est].metrics[m]
                items.append(AgreementItem(scen, est, m, z, d, bool(z.overlaps(d))))
    return TransportAgreement(n_seeds, tuple(items))


def flight_records(outcomes: Sequence[Outcome]) -> tuple[FlightRecord, ...]:
    keep = (*METRICS, "final_position_error", "mean_mcc_weight", "zero_fixes", "samples", "diverged",
            "estimate_interval_max", "late_estimate_fraction", "relocks")
    return tuple(FlightRecord(o.key[0], o.key[1], o.key[2], o.seed, {k: o.summary.get(k) for k in keep},
                              {k: o.after_occlusion.get(k) for k in METRICS} if o.after_occlusion else None,
                              o.dropped, o.error, o.wall, o.cpu) for o in outcomes)


def analyse_paper(outcomes: Sequence[Outcome], rows: Sequence[Row], base: StackConfig, *, transport: Transport,
                  seeds: Sequence[int], seconds: float, time_scale: float, timing: Timing,
                  det_outcomes: Sequence[Outcome] | None = None, det_timing: Timing | None = None) -> PaperResults:
    """The results of flown outcomes (and, for zenoh, of the deterministic paper row on the same seeds)."""
    analysed = analyse(outcomes, rows)
    det_rows = analyse(det_outcomes, rows[:1]) if det_outcomes is not None else None
    return PaperResults(
        transport=Transport(transport), seeds=tuple(seeds), seconds=seconds,
        time_scale=time_scale if transport == Transport.ZENOH else None, occlusion_t=occlusion_time(base),
        rows=analysed, timing=timing, config=base, versions=versions(), flights=flight_records(outcomes),
        representatives=representatives(outcomes), deterministic_same_seeds=det_rows, deterministic_timing=det_timing,
        agreement=transport_agreement(analysed, det_rows, len(seeds)) if det_rows is not None else None)


def default_seeds(transport: Transport) -> int:
    """Seeds 0..N-1 flown when none are given: 30 on the deterministic transport, 4 on zenoh."""
    return ZENOH_DEFAULT_SEEDS if transport == Transport.ZENOH else DEFAULT_SEEDS


def run_paper(seeds: int, transport: Transport, extra: bool, out: Path | None, jobs: int, *,
              seconds: float = 60.0, time_scale: float = 4.0, config: StackConfig | None = None,
              progress: bool = True, executor: Executor | None = None) -> PaperResults:
    """Fly seeds 0..seeds-1 of the paper row (and the extra rows) on `transport` with `jobs` worker
    processes, analyse, and when `out` is given write results.json, table.md and the figures there
    (the folder is checked before anything flies). `config` (default: the defaults) is flown as the
    paper did (paper_config); `time_scale` is zenoh's bus time per wall time. `executor` (default: the
    local pool of `jobs` processes) is where the flights fly (bench.executors)."""
    transport = Transport(transport)
    check_run(seeds, seconds, jobs)
    if out is not None:
        check_output_dir(out)
    base = paper_config(config if config is not None else StackConfig())
    seed_list = list(range(seeds))
    rows = [paper_row(base), *(extra_rows(base) if extra else [])]
    flights = build_flights(base, rows, seed_list, seconds, transport=transport, time_scale=time_scale)
    outcomes, timing = timed_run(flights, jobs, f"paper/{transport}", progress, executor)
    det_out: list[Outcome] | None = None
    det_timing: Timing | None = None
    if transport == Transport.ZENOH:
        det_flights = build_flights(base, rows[:1], seed_list, seconds, keep_series=())
        det_out, det_timing = timed_run(det_flights, jobs, "paper/deterministic (comparison)", progress, executor)
    results = analyse_paper(outcomes, rows, base, transport=transport, seeds=seed_list, seconds=seconds,
                            time_scale=time_scale, timing=timing, det_outcomes=det_out, det_timing=det_timing)
    if out is not None:
        write_paper(results, outcomes, out)
    return results


# Rendering: markdown, JSON, figures and the lines the command prints.

def _fmt(iv: stats.Interval, digits: int = 3, pct: bool = False) -> str:
    k = 100.0 if pct else 1.0
    v, lo, hi = iv.value * k, iv.lo * k, iv.hi * k
    unit = " %" if pct else ""
    d = 1 if pct else digits
    if not math.isfinite(v):
        return f"{v}"
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return f"{v:.{d}f}{unit} [no interval]"
    return f"{v:.{d}f}{unit} [{lo:.{d}f}, {hi:.{d}f}]"


def _div(e: EstimatorStats) -> str:
    return f"{e.diverged}/{e.n}" + (f" (seeds {list(e.diverged_seeds)})" if e.diverged else "")


def table_md(results: PaperResults) -> str:
    rows = results.rows
    lines = [f"# Table II in simulation ({results.transport} transport)", "",
             f"{results.n_seeds} seeds ({results.seeds[0]}..{results.seeds[-1]}), "
             f"{results.seconds:g} s flights, the KF and MCC-KF of a seed on the same noise. "
             "Means over seeds with 95 % t-intervals; decreases 1 - mean(MCC-KF)/mean(KF) with 95 % "
             f"paired bootstrap intervals ({N_BOOT} resamples of seeds). Diverged flights are included in "
             "the means and counted. Re-inits: the estimator restarted at the fix after the MCC-KF had locked "
             "out (estimator.relock_after, not in the paper).", ""]
    paper = rows["paper"]
    lines += [f"## {paper.label}", "",
              "| pre-filter | estimator | MSE est. vs ref. (m²) | paper | MSE true vs ref. (m²) "
              "| RMSE est. vs true (m) | mean L_k | zero fixes | re-inits (flights) | diverged |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for scen, entry in paper.scenarios.items():
        for est, e in entry.estimators.items():
            m = e.metrics
            lines.append(f"| {SCENARIO_LABEL[scen]} | {ESTIMATOR_LABEL[est]} | {_fmt(m['mse_est_vs_ref'])} "
                         f"| {PAPER_TABLE_II[scen][est]:.3f} | {_fmt(m['mse_true_vs_ref'])} "
                         f"| {_fmt(m['rmse_est_vs_true'])} | {e.mean_mcc_weight.value:.3f} "
                         f"| {e.zero_fixes.value:.1f} | {e.relocks:g} ({len(e.relocked_seeds)}) "
                         f"| {_div(e)} |")
            if e.metrics_converged is not None:
                c = e.metrics_converged
                lines.append(f"| {SCENARIO_LABEL[scen]} | {ESTIMATOR_LABEL[est]}, the {e.n - e.diverged} "
                             f"converged flights | {_fmt(c['mse_est_vs_ref'])} | | {_fmt(c['mse_true_vs_ref'])} "
                             f"| {_fmt(c['rmse_est_vs_true'])} | | | | |")
    lines += ["", "| pre-filter | decrease, MSE est. vs ref. | paper | decrease, MSE true vs ref. "
              "| decrease, RMSE est. vs true | MCC-KF better (seeds, paper metric) |",
              "|---|---|---|---|---|---|"]
    for scen, entry in paper.scenarios.items():
        p = entry.paired
        if p is None:
            continue
        d = p.decrease
        lines.append(f"| {SCENARIO_LABEL[scen]} | {_fmt(d['mse_est_vs_ref'], pct=True)} "
                     f"| {100 * PAPER_TABLE_II[scen]['decrease']:.1f} % | {_fmt(d['mse_true_vs_ref'], pct=True)} "
                     f"| {_fmt(d['rmse_est_vs_true'], pct=True)} "
                     f"| {p.mcc_better_seeds['mse_est_vs_ref']}/{p.n} |")
        if p.decrease_converged is not None:
            dc = p.decrease_converged
            lines.append(f"| {SCENARIO_LABEL[scen]}, the {p.pairs_both_converged} seeds where both converged "
                         f"| {_fmt(dc['mse_est_vs_ref'], pct=True)} | | {_fmt(dc['mse_true_vs_ref'], pct=True)} "
                         f"| {_fmt(dc['rmse_est_vs_true'], pct=True)} | |")
    if any(e.after_occlusion for entry in paper.scenarios.values() for e in entry.estimators.values()):
        lines += ["", f"After the occlusion (t >= {results.occlusion_t:g} s), MSE est. vs ref. (m²):", "",
                  "| pre-filter | KF | MCC-KF |", "|---|---|---|"]
        for scen, entry in paper.scenarios.items():
            cells = [_fmt(entry.estimators[est].after_occlusion["mse_est_vs_ref"])
                     if entry.estimators[est].after_occlusion else "-" for est in ESTIMATORS]
            lines.append(f"| {SCENARIO_LABEL[scen]} | {cells[0]} | {cells[1]} |")
    others = [name for name in rows if name != "paper"]
    if others:
        lines += ["", "## Extra rows (each a change to the paper row; MSE est. vs ref., m²)", "",
                  "| row | pre-filter | KF | MCC-KF | decrease | decrease, seeds where both converged "
                  "| MCC-KF re-inits (flights) | diverged KF / MCC-KF |",
                  "|---|---|---|---|---|---|---|---|"]
        for name in others:
            r = rows[name]
            for scen, entry in r.scenarios.items():
                es = entry.estimators
                cells = []
                for est in ESTIMATORS:
                    txt = _fmt(es[est].metrics["mse_est_vs_ref"])
                    if entry.borrowed_from.get(est):
                        txt += " (paper row)"
                    cells.append(txt)
                pr = entry.paired
                dec = _fmt(pr.decrease["mse_est_vs_ref"], pct=True) if pr else "-"
                dec_c = (f"{_fmt(pr.decrease_converged['mse_est_vs_ref'], pct=True)} ({pr.pairs_both_converged})"
                         if pr is not None and pr.decrease_converged is not None else "(all)")
                mk = es["mcc_kf"]
                lines.append(f"| {r.label} | {SCENARIO_LABEL[scen]} | {cells[0]} | {cells[1]} | {dec} | {dec_c} "
                             f"| {mk.relocks:g} ({len(mk.relocked_seeds)}) "
                             f"| {_div(es['kf'])} / {_div(es['mcc_kf'])} |")
    ag = results.agreement
    if ag is not None:
        lines += ["", f"## zenoh against deterministic, same {ag.n_seeds} seeds", "",
                  "| pre-filter | estimator | metric | zenoh | deterministic | intervals overlap |",
                  "|---|---|---|---|---|---|"]
        for item in ag.items:
            lines.append(f"| {SCENARIO_LABEL[item.scenario]} | {ESTIMATOR_LABEL[item.estimator]} "
                         f"| {item.metric} | {_fmt(item.zenoh)} | {_fmt(item.deterministic)} "
                         f"| {'yes' if item.overlap else 'NO'} |")
        lines += ["", f"All intervals overlap: {'yes' if ag.all_overlap else 'no'}.", "",
                  "Pacing on zenoh (the deterministic transport has every estimate one UWB period after the "
                  "last): largest interval between two estimates, fraction of intervals over "
                  f"{LATE_FACTOR:g} periods.", "",
                  "| pre-filter | estimator | largest interval (s) | late fraction |", "|---|---|---|---|"]
        for scen, entry in paper.scenarios.items():
            for est, e in entry.estimators.items():
                lines.append(f"| {SCENARIO_LABEL[scen]} | {ESTIMATOR_LABEL[est]} | {e.estimate_interval_max:.3f} "
                             f"| {100 * e.late_estimate_fraction:.1f} % |")
    t = results.timing
    lines += ["", "## Run", "",
              f"{t.flights} flights, {t.simulated_s:.0f} simulated s in {t.wall_s:.1f} s of wall time on "
              f"{workers_text(t)}: {t.simulated_s_per_wall_s:.0f} simulated s per wall s; one flight "
              f"{t.flight_wall_s_mean:.2f} s of wall time on average (max {t.flight_wall_s_max:.2f} s), "
              f"{t.flight_cpu_s_mean:.2f} s of CPU time.", ""]
    return "\n".join(lines) + "\n"


def json_safe(x: Any) -> Any:
    """x as JSON can hold it: dataclasses as dicts, enums as their values, non-finite floats as strings."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return json_safe({f.name: getattr(x, f.name) for f in dataclasses.fields(x)})
    if isinstance(x, Enum):
        return json_safe(x.value)
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)
    if isinstance(x, dict):
        return {str(k): json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [json_safe(v) for v in x]
    if isinstance(x, np.floating | np.integer | np.bool_):
        return json_safe(x.item())
    return x


METHOD = {"interval": "95 % Student t over seeds", "decrease": "1 - mean(MCC-KF)/mean(KF)",
          "decrease_interval": f"95 % percentile bootstrap over seeds, paired, {N_BOOT} resamples, "
                               f"Generator seeded from {BOOT_SEED} and the row/scenario/metric name",
          "representative_seed": "the seed whose KF + MCC-KF paper metric is the median",
          "diverged": "true position > 10 m from the reference, a non-finite estimate, or a numerical "
                      "error; included in the means and counted"}


def results_json(results: PaperResults) -> dict[str, Any]:
    """results.json's content."""
    doc: dict[str, Any] = {
        "transport": results.transport, "seeds": results.seeds, "n_seeds": results.n_seeds,
        "seconds": results.seconds, "time_scale": results.time_scale, "jobs": results.timing.jobs,
        "scenarios": SCENARIOS, "paper_table_ii": PAPER_TABLE_II, "occlusion_t": results.occlusion_t,
        "rows": results.rows, "timing": results.timing, "config": results.config, "versions": results.versions,
        "method": METHOD,
    }
    if results.deterministic_same_seeds is not None:
        doc["deterministic_same_seeds"] = {"rows": results.deterministic_same_seeds,
                                           "timing": results.deterministic_timing}
    if results.agreement is not None:
        doc["transport_agreement"] = dict(json_safe(results.agreement), all_overlap=results.agreement.all_overlap)
    doc["figures"] = {r.scenario: {"seed": r.seed, "figure": figure_name(r)} for r in results.representatives}
    doc["flights"] = [{"row": f.row, "scenario": f.scenario, "estimator": f.estimator, "seed": f.seed, **f.summary,
                       "after_occlusion": f.after_occlusion, "dropped": f.dropped, "error": f.error,
                       "wall_s": f.wall_s, "cpu_s": f.cpu_s} for f in results.flights]
    return dict(json_safe(doc))


def figure_name(rep: Representative) -> str:
    return f"fig{rep.figure_no}_{rep.scenario}.png"


def write_figures(results: PaperResults, outcomes: Sequence[Outcome], out: Path) -> list[Path]:
    """Figures 4-5 (x, y, psi against time) of the paper row, one per representative."""
    from uwbquad.bench.figures import flight_figure

    by = group(outcomes)
    paths = []
    for rep in results.representatives:
        kf, mcc = by[("paper", rep.scenario, "kf")], by[("paper", rep.scenario, "mcc_kf")]
        runs = {"kf": [o.series for o in kf if o.series is not None],
                "mcc_kf": [o.series for o in mcc if o.series is not None]}
        path = out / figure_name(rep)
        flight_figure(runs, rep.index, results.config.controller.reference,
                      f"Figure {rep.figure_no}: pre-filter {SCENARIO_LABEL[rep.scenario]}, "
                      f"{results.transport} transport", path, occlusion_t=results.occlusion_t, rep_seed=rep.seed)
        paths.append(path)
    return paths


def write_paper(results: PaperResults, outcomes: Sequence[Outcome], out: Path) -> None:
    """results.json, table.md and the figures into `out`."""
    out.mkdir(parents=True, exist_ok=True)
    write_figures(results, outcomes, out)
    (out / "results.json").write_text(json.dumps(results_json(results), indent=1, sort_keys=False) + "\n")
    (out / "table.md").write_text(table_md(results))


def report(results: PaperResults, out: Path | None) -> str:
    """What `uwbquad bench paper` prints: the table, the timing and what was written."""
    t = results.timing
    lines = [table_md(results),
             f"wall time {t.wall_s:.1f} s for {t.flights} flights of {results.seconds:g} s "
             f"({t.simulated_s_per_wall_s:.0f} simulated s per wall s on {workers_text(t)}; "
             f"one flight {t.flight_wall_s_mean:.2f} s mean, {t.flight_wall_s_max:.2f} s max, "
             f"{t.flight_cpu_s_mean:.2f} s CPU)"]
    if out is not None:
        figs = ", ".join(figure_name(r) for r in results.representatives)
        lines.append(f"wrote {out / 'results.json'}, {out / 'table.md'} and figures {figs}")
    if results.diverged_flights:
        lines.append(f"note: {results.diverged_flights} flight(s) diverged; they are counted in table.md and "
                     "results.json")
    return "\n".join(lines)
