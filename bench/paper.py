"""`uwbquad bench paper`: the paper's experiment (section VI-B, Table II, Figures 4-5) as a paired
Monte Carlo over seeds, on the deterministic transport (default) or on the in-process zenoh stack.

Hover at r = (2 m, 4 m, 0 rad) from (3 m, 3 m); the Pozyx-like fix at 20 Hz (a) through the moving
median of the last 5 fixes, (b) unfiltered, a failed fix arriving as (0, 0, 0); one anchor occluded
from t = 27 s; KF against MCC-KF. The KF and MCC-KF flights of a seed share cfg.seed and so see the
same noise (common random numbers), which makes the paired decrease far tighter than two
independent samples would.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import zlib
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from uwbquad.bench import stats
from uwbquad.bench.montecarlo import (
    LATE_FACTOR,
    Flight,
    Outcome,
    default_jobs,
    group,
    occlusion_time,
    timed_run,
    values,
    versions,
)
from uwbquad.common.config import LinkConfig, StackConfig, load_config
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
                  transport: str = "deterministic", time_scale: float = 4.0,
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


def estimator_stats(outs: Sequence[Outcome]) -> dict[str, Any]:
    """Per-metric t-intervals over all seeds (diverged flights included) and, when some diverged,
    also over the converged ones; the diverged seeds by number; mean L_k, zero fixes, drops."""
    conv = [o for o in outs if _converged(o)]
    res: dict[str, Any] = {
        "n": len(outs),
        "diverged": len(outs) - len(conv),
        "diverged_seeds": [o.seed for o in outs if not _converged(o)],
        "errors": {str(o.seed): o.error for o in outs if o.error},
        "metrics": {m: stats.t_interval(values(outs, m)).as_dict() for m in METRICS},
        "after_occlusion": {
            m: stats.t_interval([float(o.after_occlusion.get(m, math.nan)) for o in outs]).as_dict()
            for m in METRICS} if all(o.after_occlusion for o in outs) else {},
        "mean_mcc_weight": stats.t_interval(values(outs, "mean_mcc_weight")).as_dict(),
        "zero_fixes": stats.t_interval(values(outs, "zero_fixes")).as_dict(),
        "relocks": float(np.sum(values(outs, "relocks"))),
        "relocked_seeds": [o.seed for o in outs if o.metric("relocks") > 0],
        "dropped_messages_mean": float(np.mean([o.dropped_total for o in outs])) if outs else math.nan,
        "estimate_interval_max": float(np.max(values(outs, "estimate_interval_max"))) if outs else math.nan,
        "late_estimate_fraction": float(np.mean(values(outs, "late_estimate_fraction"))) if outs else math.nan,
    }
    if len(conv) < len(outs):
        res["metrics_converged"] = {m: stats.t_interval(values(conv, m)).as_dict() for m in METRICS}
    return res


def pair_stats(kf: Sequence[Outcome], mcc: Sequence[Outcome], tag: tuple[str, ...]) -> dict[str, Any]:
    """Paired decrease 1 - mean(MCC)/mean(KF) of each metric with its bootstrap interval, the paired
    t-interval of MCC - KF, and in how many seeds MCC-KF did better; over all seeds, and over the
    seeds where both converged when some did not."""
    seeds = [o.seed for o in kf]
    if seeds != [o.seed for o in mcc]:
        raise ConfigError(f"KF and MCC-KF flights of {tag} are not paired seed by seed")
    both = [i for i in range(len(kf)) if _converged(kf[i]) and _converged(mcc[i])]
    res: dict[str, Any] = {"n": len(kf), "pairs_both_converged": len(both),
                           "decrease": {}, "difference": {}, "mcc_better_seeds": {}}
    if len(both) < len(kf):
        res["decrease_converged"] = {}
    for m in METRICS:
        a, b = values(kf, m), values(mcc, m)
        res["decrease"][m] = stats.paired_decrease(a, b, rng=_boot_rng(*tag, m), n_boot=N_BOOT).as_dict()
        res["difference"][m] = stats.paired_difference(a, b).as_dict()
        res["mcc_better_seeds"][m] = int(np.sum(b < a))
        if len(both) < len(kf):
            res["decrease_converged"][m] = stats.paired_decrease(
                a[both], b[both], rng=_boot_rng(*tag, m, "converged"), n_boot=N_BOOT).as_dict()
    return res


def analyse(outcomes: Sequence[Outcome], rows: Sequence[Row]) -> dict[str, Any]:
    by = group(outcomes)
    out: dict[str, Any] = {}
    for row in rows:
        scen_res: dict[str, Any] = {}
        for scen in row.scenarios:
            ests: dict[str, Any] = {}
            source: dict[str, str] = {}
            for est in ESTIMATORS:
                key = (row.name, scen, est)
                if key not in by:
                    key = ("paper", scen, est)
                    source[est] = "paper"
                if key in by:
                    ests[est] = estimator_stats(by[key])
            entry: dict[str, Any] = {"estimators": ests, "borrowed_from": source}
            kf_key = (row.name if "kf" in row.estimators else "paper", scen, "kf")
            mcc_key = (row.name if "mcc_kf" in row.estimators else "paper", scen, "mcc_kf")
            if kf_key in by and mcc_key in by:
                entry["paired"] = pair_stats(by[kf_key], by[mcc_key], (row.name, scen))
            scen_res[scen] = entry
        out[row.name] = {"label": row.label, "settings": row.settings, "scenarios": scen_res}
    return out


def representative_seed_index(kf: Sequence[Outcome], mcc: Sequence[Outcome]) -> int:
    """The seed whose KF + MCC-KF paper metric is the median over seeds (the lower middle one)."""
    total = values(kf, "mse_est_vs_ref") + values(mcc, "mse_est_vs_ref")
    order = np.argsort(np.where(np.isfinite(total), total, np.inf), kind="stable")
    return int(order[(len(order) - 1) // 2])


def _fmt(iv: dict[str, Any], digits: int = 3, pct: bool = False) -> str:
    k = 100.0 if pct else 1.0
    v, lo, hi = iv["value"] * k, iv["lo"] * k, iv["hi"] * k
    unit = " %" if pct else ""
    d = 1 if pct else digits
    if not math.isfinite(v):
        return f"{v}"
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return f"{v:.{d}f}{unit} [no interval]"
    return f"{v:.{d}f}{unit} [{lo:.{d}f}, {hi:.{d}f}]"


def _div(e: dict[str, Any]) -> str:
    return f"{e['diverged']}/{e['n']}" + (f" (seeds {e['diverged_seeds']})" if e["diverged"] else "")


def table_md(results: dict[str, Any]) -> str:
    rows = results["rows"]
    lines = [f"# Table II in simulation ({results['transport']} transport)", "",
             f"{results['n_seeds']} seeds ({results['seeds'][0]}..{results['seeds'][-1]}), "
             f"{results['seconds']:g} s flights, the KF and MCC-KF of a seed on the same noise. "
             "Means over seeds with 95 % t-intervals; decreases 1 - mean(MCC-KF)/mean(KF) with 95 % "
             f"paired bootstrap intervals ({N_BOOT} resamples of seeds). Diverged flights are included in "
             "the means and counted. Re-inits: the estimator restarted at the fix after the MCC-KF had locked "
             "out (estimator.relock_after, not in the paper).", ""]
    paper = rows["paper"]
    lines += [f"## {paper['label']}", "",
              "| pre-filter | estimator | MSE est. vs ref. (m²) | paper | MSE true vs ref. (m²) "
              "| RMSE est. vs true (m) | mean L_k | zero fixes | re-inits (flights) | diverged |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for scen, entry in paper["scenarios"].items():
        for est, e in entry["estimators"].items():
            m = e["metrics"]
            lines.append(f"| {SCENARIO_LABEL[scen]} | {ESTIMATOR_LABEL[est]} | {_fmt(m['mse_est_vs_ref'])} "
                         f"| {PAPER_TABLE_II[scen][est]:.3f} | {_fmt(m['mse_true_vs_ref'])} "
                         f"| {_fmt(m['rmse_est_vs_true'])} | {e['mean_mcc_weight']['value']:.3f} "
                         f"| {e['zero_fixes']['value']:.1f} | {e['relocks']:g} ({len(e['relocked_seeds'])}) "
                         f"| {_div(e)} |")
            if "metrics_converged" in e:
                c = e["metrics_converged"]
                lines.append(f"| {SCENARIO_LABEL[scen]} | {ESTIMATOR_LABEL[est]}, the {e['n'] - e['diverged']} "
                             f"converged flights | {_fmt(c['mse_est_vs_ref'])} | | {_fmt(c['mse_true_vs_ref'])} "
                             f"| {_fmt(c['rmse_est_vs_true'])} | | | | |")
    lines += ["", "| pre-filter | decrease, MSE est. vs ref. | paper | decrease, MSE true vs ref. "
              "| decrease, RMSE est. vs true | MCC-KF better (seeds, paper metric) |",
              "|---|---|---|---|---|---|"]
    for scen, entry in paper["scenarios"].items():
        p = entry.get("paired")
        if not p:
            continue
        d = p["decrease"]
        lines.append(f"| {SCENARIO_LABEL[scen]} | {_fmt(d['mse_est_vs_ref'], pct=True)} "
                     f"| {100 * PAPER_TABLE_II[scen]['decrease']:.1f} % | {_fmt(d['mse_true_vs_ref'], pct=True)} "
                     f"| {_fmt(d['rmse_est_vs_true'], pct=True)} "
                     f"| {p['mcc_better_seeds']['mse_est_vs_ref']}/{p['n']} |")
        if "decrease_converged" in p:
            dc = p["decrease_converged"]
            lines.append(f"| {SCENARIO_LABEL[scen]}, the {p['pairs_both_converged']} seeds where both converged "
                         f"| {_fmt(dc['mse_est_vs_ref'], pct=True)} | | {_fmt(dc['mse_true_vs_ref'], pct=True)} "
                         f"| {_fmt(dc['rmse_est_vs_true'], pct=True)} | |")
    if any(e.get("after_occlusion") for entry in paper["scenarios"].values()
           for e in entry["estimators"].values()):
        lines += ["", f"After the occlusion (t >= {results['occlusion_t']:g} s), MSE est. vs ref. (m²):", "",
                  "| pre-filter | KF | MCC-KF |", "|---|---|---|"]
        for scen, entry in paper["scenarios"].items():
            cells = [_fmt(entry["estimators"][est]["after_occlusion"]["mse_est_vs_ref"])
                     if entry["estimators"][est].get("after_occlusion") else "-" for est in ESTIMATORS]
            lines.append(f"| {SCENARIO_LABEL[scen]} | {cells[0]} | {cells[1]} |")
    others = [name for name in rows if name != "paper"]
    if others:
        lines += ["", "## Extra rows (each a change to the paper row; MSE est. vs ref., m²)", "",
                  "| row | pre-filter | KF | MCC-KF | decrease | decrease, seeds where both converged "
                  "| MCC-KF re-inits (flights) | diverged KF / MCC-KF |",
                  "|---|---|---|---|---|---|---|---|"]
        for name in others:
            r = rows[name]
            for scen, entry in r["scenarios"].items():
                es = entry["estimators"]
                cells = []
                for est in ESTIMATORS:
                    txt = _fmt(es[est]["metrics"]["mse_est_vs_ref"])
                    if entry["borrowed_from"].get(est):
                        txt += " (paper row)"
                    cells.append(txt)
                pr = entry.get("paired", {})
                dec = _fmt(pr["decrease"]["mse_est_vs_ref"], pct=True) if pr else "-"
                dec_c = (f"{_fmt(pr['decrease_converged']['mse_est_vs_ref'], pct=True)} "
                         f"({pr['pairs_both_converged']})") if "decrease_converged" in pr else "(all)"
                m = es["mcc_kf"]
                lines.append(f"| {r['label']} | {SCENARIO_LABEL[scen]} | {cells[0]} | {cells[1]} | {dec} | {dec_c} "
                             f"| {m['relocks']:g} ({len(m['relocked_seeds'])}) "
                             f"| {_div(es['kf'])} / {_div(es['mcc_kf'])} |")
    if "transport_agreement" in results:
        ag = results["transport_agreement"]
        lines += ["", f"## zenoh against deterministic, same {ag['n_seeds']} seeds", "",
                  "| pre-filter | estimator | metric | zenoh | deterministic | intervals overlap |",
                  "|---|---|---|---|---|---|"]
        for item in ag["items"]:
            lines.append(f"| {SCENARIO_LABEL[item['scenario']]} | {ESTIMATOR_LABEL[item['estimator']]} "
                         f"| {item['metric']} | {_fmt(item['zenoh'])} | {_fmt(item['deterministic'])} "
                         f"| {'yes' if item['overlap'] else 'NO'} |")
        lines += ["", f"All intervals overlap: {'yes' if ag['all_overlap'] else 'no'}.", "",
                  "Pacing on zenoh (the deterministic transport has every estimate one UWB period after the "
                  "last): largest interval between two estimates, fraction of intervals over "
                  f"{LATE_FACTOR:g} periods.", "",
                  "| pre-filter | estimator | largest interval (s) | late fraction |", "|---|---|---|---|"]
        for scen, entry in rows["paper"]["scenarios"].items():
            for est, e in entry["estimators"].items():
                lines.append(f"| {SCENARIO_LABEL[scen]} | {ESTIMATOR_LABEL[est]} | {e['estimate_interval_max']:.3f} "
                             f"| {100 * e['late_estimate_fraction']:.1f} % |")
    t = results["timing"]
    lines += ["", "## Run", "",
              f"{t['flights']} flights, {t['simulated_s']:.0f} simulated s in {t['wall_s']:.1f} s of wall time on "
              f"{results['jobs']} worker(s): {t['simulated_s_per_wall_s']:.0f} simulated s per wall s; one flight "
              f"{t['flight_wall_s_mean']:.2f} s of wall time on average (max {t['flight_wall_s_max']:.2f} s), "
              f"{t['flight_cpu_s_mean']:.2f} s of CPU time.", ""]
    return "\n".join(lines) + "\n"


def transport_agreement(zenoh_res: dict[str, Any], det_res: dict[str, Any], n_seeds: int) -> dict[str, Any]:
    items = []
    for scen, entry in zenoh_res["paper"]["scenarios"].items():
        for est, e in entry["estimators"].items():
            for m in METRICS:
                z = e["metrics"][m]
                d = det_res["paper"]["scenarios"][scen]["estimators"][est]["metrics"][m]
                zi = stats.Interval(z["value"], z["lo"], z["hi"], z["n"])
                di = stats.Interval(d["value"], d["lo"], d["hi"], d["n"])
                items.append({"scenario": scen, "estimator": est, "metric": m, "zenoh": z, "deterministic": d,
                              "overlap": bool(zi.overlaps(di))})
    return {"n_seeds": n_seeds, "items": items, "all_overlap": all(i["overlap"] for i in items)}


def _flight_records(outcomes: Sequence[Outcome]) -> list[dict[str, Any]]:
    keep = (*METRICS, "final_position_error", "mean_mcc_weight", "zero_fixes", "samples", "diverged",
            "estimate_interval_max", "late_estimate_fraction", "relocks")
    return [{"row": o.key[0], "scenario": o.key[1], "estimator": o.key[2], "seed": o.seed,
             **{k: o.summary.get(k) for k in keep},
             "after_occlusion": {k: o.after_occlusion.get(k) for k in METRICS} if o.after_occlusion else None,
             "dropped": o.dropped, "error": o.error, "wall_s": o.wall, "cpu_s": o.cpu} for o in outcomes]


def json_safe(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)
    if isinstance(x, dict):
        return {str(k): json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [json_safe(v) for v in x]
    if isinstance(x, np.floating | np.integer | np.bool_):
        return json_safe(x.item())
    return x


def write_figures(outcomes: Sequence[Outcome], base: StackConfig, out: Path, transport: str) -> dict[str, Any]:
    from uwbquad.bench.figures import flight_figure

    by = group(outcomes)
    reps: dict[str, Any] = {}
    for fig_no, scen in ((4, "median"), (5, "none")):
        kf, mcc = by.get(("paper", scen, "kf"), []), by.get(("paper", scen, "mcc_kf"), [])
        if not kf or not mcc or any(o.series is None for o in (*kf, *mcc)):
            continue
        i = representative_seed_index(kf, mcc)
        runs = {"kf": [o.series for o in kf if o.series is not None],
                "mcc_kf": [o.series for o in mcc if o.series is not None]}
        path = out / f"fig{fig_no}_{scen}.png"
        flight_figure(runs, i, base.controller.reference,
                      f"Figure {fig_no}: pre-filter {SCENARIO_LABEL[scen]}, {transport} transport", path,
                      occlusion_t=occlusion_time(base), rep_seed=kf[i].seed)
        reps[scen] = {"seed": kf[i].seed, "figure": path.name}
    return reps


def run(base: StackConfig, seeds: Sequence[int], seconds: float, *, transport: str, time_scale: float,
        jobs: int, extra: bool, out: Path, progress: bool = True) -> dict[str, Any]:
    """Fly, analyse and write results.json, table.md and the figures into `out`; returns the results."""
    rows = [paper_row(base), *(extra_rows(base) if extra else [])]
    flights = build_flights(base, rows, seeds, seconds, transport=transport, time_scale=time_scale)
    outcomes, timing = timed_run(flights, jobs, f"paper/{transport}", progress)
    results: dict[str, Any] = {
        "transport": transport, "seeds": list(seeds), "n_seeds": len(seeds), "seconds": seconds,
        "time_scale": time_scale if transport == "zenoh" else None, "jobs": jobs,
        "scenarios": SCENARIOS, "paper_table_ii": PAPER_TABLE_II, "occlusion_t": occlusion_time(base),
        "rows": analyse(outcomes, rows), "timing": timing.as_dict(),
        "config": asdict(base), "versions": versions(),
        "method": {"interval": "95 % Student t over seeds", "decrease": "1 - mean(MCC-KF)/mean(KF)",
                   "decrease_interval": f"95 % percentile bootstrap over seeds, paired, {N_BOOT} resamples, "
                                        f"Generator seeded from {BOOT_SEED} and the row/scenario/metric name",
                   "representative_seed": "the seed whose KF + MCC-KF paper metric is the median",
                   "diverged": "true position > 10 m from the reference, a non-finite estimate, or a numerical "
                               "error; included in the means and counted"},
    }
    if transport == "zenoh":
        det_flights = build_flights(base, rows[:1], seeds, seconds, keep_series=())
        det_out, det_timing = timed_run(det_flights, jobs, "paper/deterministic (comparison)", progress)
        det_rows = analyse(det_out, rows[:1])
        results["deterministic_same_seeds"] = {"rows": det_rows, "timing": det_timing.as_dict()}
        results["transport_agreement"] = transport_agreement(results["rows"], det_rows, len(seeds))
    out.mkdir(parents=True, exist_ok=True)
    results["figures"] = write_figures(outcomes, base, out, transport)
    results["flights"] = _flight_records(outcomes)
    (out / "results.json").write_text(json.dumps(json_safe(results), indent=1, sort_keys=False) + "\n")
    (out / "table.md").write_text(table_md(results))
    return results


def main(ns: argparse.Namespace) -> int:
    base = paper_config(load_config(ns.config) if getattr(ns, "config", None) else StackConfig())
    n = ns.seeds if ns.seeds is not None else (ZENOH_DEFAULT_SEEDS if ns.transport == "zenoh" else DEFAULT_SEEDS)
    if n < 2:
        raise ConfigError(f"--seeds must be >= 2 for an interval over seeds, got {n}")
    if not ns.seconds > 0:
        raise ConfigError(f"--seconds must be > 0, got {ns.seconds}")
    jobs = ns.jobs if ns.jobs is not None else default_jobs()
    out = Path(ns.out)
    results = run(base, list(range(n)), ns.seconds, transport=ns.transport, time_scale=ns.time_scale, jobs=jobs,
                  extra=ns.extra, out=out)
    print((out / "table.md").read_text())
    t = results["timing"]
    print(f"wall time {t['wall_s']:.1f} s for {t['flights']} flights of {ns.seconds:g} s "
          f"({t['simulated_s_per_wall_s']:.0f} simulated s per wall s on {jobs} worker(s); "
          f"one flight {t['flight_wall_s_mean']:.2f} s mean, {t['flight_wall_s_max']:.2f} s max, "
          f"{t['flight_cpu_s_mean']:.2f} s CPU)")
    figs = ", ".join(f["figure"] for f in results["figures"].values())
    print(f"wrote {out / 'results.json'}, {out / 'table.md'} and figures {figs}")
    diverged = sum(bool(f["diverged"]) or f["error"] is not None for f in results["flights"])
    if diverged:
        print(f"note: {diverged} flight(s) diverged; they are counted in table.md and results.json")
    return 0
