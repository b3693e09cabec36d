"""`uwbquad bench sigma`: choose the MCC kernel size sigma and the controller's integral weights
q_integral (neither is given by the paper, PAPER ambiguity 5) by a documented sweep, on seeds
disjoint from those of the evaluation (`bench paper` uses 0..N-1; this uses SWEEP_SEED0 and up).

Stage 1 sweeps sigma on a log grid with the configured q_integral, both scenarios of the paper,
and flies the KF on the same seeds as the reference. Stage 2 sweeps q_integral (the same weight on
the x, y and psi integrators) with sigma at its stage-1 choice, for both estimators (the controller
serves both, so both count).

Rule, applied to both sweeps: the score of a seed is its paper metric (MSE of the estimated (x, y)
against the reference) averaged over the scenarios (and, for q_integral, the estimators). The best
grid point has the lowest mean score among the points where no flight diverged (and, for sigma,
where the MCC-KF did not lock out: mean L_k >= LOCKOUT_WEIGHT and no re-initialisation after a
lock-out, estimator.relock_after); the plateau is
every such point whose paired difference to the best (same seeds) has a 95 % t-interval reaching
0; the choice is the smallest value on the plateau (for sigma: the strongest outlier rejection that
costs nothing measurable; for q_integral: the gentlest integral action, least prone to windup).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
from collections.abc import Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np

from bench import stats
from bench.montecarlo import Flight, Outcome, default_jobs, group, timed_run, values, versions
from bench.paper import ESTIMATOR_LABEL, SCENARIO_LABEL, SCENARIOS, _json_safe, estimator_config, scenario_config
from common.config import StackConfig, load_config
from common.errors import ConfigError

log = logging.getLogger(__name__)

SWEEP_SEED0 = 10_000
SIGMAS = (0.5, 1.0, 2.0, 3.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0, 500.0, 1000.0)
Q_INTEGRALS = (1e-6, 1e-5, 3e-5, 1e-4, 3e-4, 1e-3, 1e-2)
LOCKOUT_WEIGHT = 0.01  # mean L_k below this: the MCC-KF has stopped accepting measurements
KF_WEIGHT = 0.99       # mean L_k above this: the MCC-KF is the KF
METRIC = "mse_est_vs_ref"
TRUE_METRIC = "mse_true_vs_ref"  # shown beside the score: a locked-out filter looks good on METRIC alone


def _g(x: float) -> str:
    return f"{x:g}"


def sigma_flights(base: StackConfig, sigmas: Sequence[float], seeds: Sequence[int], seconds: float) -> list[Flight]:
    flights = []
    for scen in SCENARIOS:
        sc = scenario_config(base, scen)
        for seed in seeds:
            flights.append(Flight(("sigma", scen, "kf"), replace(estimator_config(sc, "kf"), seed=seed), seconds))
        for s in sigmas:
            cfg = estimator_config(replace(sc, estimator=replace(sc.estimator, sigma=float(s))), "mcc_kf")
            for seed in seeds:
                flights.append(Flight(("sigma", scen, _g(s)), replace(cfg, seed=seed), seconds))
    return flights


def q_flights(base: StackConfig, qs: Sequence[float], seeds: Sequence[int], seconds: float) -> list[Flight]:
    flights = []
    for q in qs:
        cq = replace(base, controller=replace(base.controller, q_integral=(float(q),) * 3))
        for scen in SCENARIOS:
            for est in ("kf", "mcc_kf"):
                cfg = estimator_config(scenario_config(cq, scen), est)
                for seed in seeds:
                    flights.append(Flight(("q", scen, est, _g(q)), replace(cfg, seed=seed), seconds))
    return flights


def choose(grid: Sequence[float], scores: dict[str, np.ndarray], eligible: dict[str, bool]) -> dict[str, Any]:
    """Apply the module's rule. scores[g(x)] holds one score per seed (same seed order for every x);
    eligible[g(x)]: no flight diverged there (and, for sigma, the MCC-KF did not lock out)."""
    keys = [_g(x) for x in grid]
    means = {k: float(np.mean(scores[k])) for k in keys}
    ok = [k for k in keys if eligible[k] and math.isfinite(means[k])]
    if not ok:
        raise ConfigError("no grid point is eligible (every one diverged or locked out): widen or move the grid")
    best = min(ok, key=lambda k: means[k])
    diffs = {k: stats.paired_difference(scores[best], scores[k]).as_dict() for k in keys}
    plateau = [k for k in ok if k == best or diffs[k]["lo"] <= 0.0]
    chosen = min(plateau, key=float)
    return {"best": float(best), "chosen": float(chosen), "plateau": [float(k) for k in plateau],
            "difference_to_best": diffs}


def analyse_sigma(outcomes: Sequence[Outcome], sigmas: Sequence[float]) -> dict[str, Any]:
    by = group(outcomes)
    points: dict[str, Any] = {}
    scores: dict[str, np.ndarray] = {}
    div: dict[str, int] = {}
    for s in sigmas:
        k = _g(s)
        per: dict[str, Any] = {}
        for scen in SCENARIOS:
            outs = by[("sigma", scen, k)]
            per[scen] = {"metric": stats.t_interval(values(outs, METRIC)).as_dict(),
                         "mean_mcc_weight": stats.t_interval(values(outs, "mean_mcc_weight")).as_dict(),
                         "diverged": sum(o.diverged for o in outs),
                         "relocks": float(np.nansum(values(outs, "relocks")))}
        scores[k] = np.mean([values(by[("sigma", scen, k)], METRIC) for scen in SCENARIOS], axis=0)
        true_score = np.mean([values(by[("sigma", scen, k)], TRUE_METRIC) for scen in SCENARIOS], axis=0)
        div[k] = sum(per[scen]["diverged"] for scen in SCENARIOS)
        w = [per[scen]["mean_mcc_weight"]["value"] for scen in SCENARIOS]
        relocked = sum(per[scen]["relocks"] for scen in SCENARIOS)
        points[k] = {"sigma": float(s), "scenarios": per, "score": stats.t_interval(scores[k]).as_dict(),
                     "true_score": stats.t_interval(true_score).as_dict(),
                     "diverged": div[k], "relocks": relocked,
                     "locks_out": div[k] > 0 or relocked > 0 or min(w) < LOCKOUT_WEIGHT,
                     "is_kf": min(w) > KF_WEIGHT}
    kf = {scen: {"metric": stats.t_interval(values(by[("sigma", scen, "kf")], METRIC)).as_dict(),
                 "diverged": sum(o.diverged for o in by[("sigma", scen, "kf")])} for scen in SCENARIOS}
    kf_score = np.mean([values(by[("sigma", scen, "kf")], METRIC) for scen in SCENARIOS], axis=0)
    kf_true = np.mean([values(by[("sigma", scen, "kf")], TRUE_METRIC) for scen in SCENARIOS], axis=0)
    pick = choose(sigmas, scores, {k: not p["locks_out"] for k, p in points.items()})
    lock = [p["sigma"] for p in points.values() if p["locks_out"] and p["sigma"] < pick["chosen"]]
    kfl = [p["sigma"] for p in points.values() if p["is_kf"] and p["sigma"] > pick["chosen"]]
    return {"grid": [float(s) for s in sigmas], "points": points, "kf": kf,
            "kf_score": stats.t_interval(kf_score).as_dict(), "kf_true_score": stats.t_interval(kf_true).as_dict(),
            **pick,
            "chosen_vs_kf_decrease": stats.paired_decrease(kf_score, scores[_g(pick["chosen"])],
                                                           rng=np.random.default_rng(SWEEP_SEED0)).as_dict(),
            "locks_out_at_or_below": max(lock) if lock else None,
            "is_kf_at_or_above": min(kfl) if kfl else None}


def analyse_q(outcomes: Sequence[Outcome], qs: Sequence[float]) -> dict[str, Any]:
    by = group(outcomes)
    points: dict[str, Any] = {}
    scores: dict[str, np.ndarray] = {}
    div: dict[str, int] = {}
    for q in qs:
        k = _g(q)
        per: dict[str, Any] = {}
        cols = []
        true_cols = []
        for scen in SCENARIOS:
            for est in ("kf", "mcc_kf"):
                outs = by[("q", scen, est, k)]
                per[f"{scen}/{est}"] = {"metric": stats.t_interval(values(outs, METRIC)).as_dict(),
                                        "diverged": sum(o.diverged for o in outs),
                                        "relocks": float(np.nansum(values(outs, "relocks")))}
                cols.append(values(outs, METRIC))
                true_cols.append(values(outs, TRUE_METRIC))
        scores[k] = np.mean(cols, axis=0)
        div[k] = sum(v["diverged"] for v in per.values())
        points[k] = {"q_integral": float(q), "cells": per, "score": stats.t_interval(scores[k]).as_dict(),
                     "relocks": sum(v["relocks"] for v in per.values()),
                     "true_score": stats.t_interval(np.mean(true_cols, axis=0)).as_dict(),
                     "diverged": div[k]}
    return {"grid": [float(q) for q in qs], "points": points, **choose(qs, scores, {k: v == 0 for k, v in div.items()})}


def sweep_md(res: dict[str, Any]) -> str:
    s, q = res["sigma"], res["q_integral"]
    seeds = res["seeds"]

    def iv(d: dict[str, Any]) -> str:
        return f"{d['value']:.4f} [{d['lo']:.4f}, {d['hi']:.4f}]"

    lines = ["# Sweeps of the MCC kernel size sigma and of the integral weights q_integral", "",
             f"{len(seeds)} seeds {seeds[0]}..{seeds[-1]} (disjoint from the evaluation seeds 0..N-1), "
             f"{res['seconds']:g} s flights, both scenarios of the paper. Score of a seed: MSE est. vs ref. (m²) "
             "averaged over the scenarios (and for q_integral also over KF and MCC-KF). Rule: the best point "
             "has the lowest mean score with no diverged flight (for sigma: nor a lock-out); the plateau is "
             "every such point whose paired difference to the best has a 95 % t-interval reaching 0; the "
             "choice is the smallest value on it.",
             "", f"## sigma (q_integral {res['base_q_integral']})", "",
             "| sigma | " + " | ".join(f"MSE {SCENARIO_LABEL[sc]}" for sc in SCENARIOS) + " | score | "
             + " | ".join(f"mean L_k {SCENARIO_LABEL[sc]}" for sc in SCENARIOS)
             + " | MSE true vs ref. (m²), both scenarios | re-inits | diverged | note |",
             "|---|" + "---|" * (2 * len(SCENARIOS) + 5)]
    for k, p in s["points"].items():
        note = []
        if p["sigma"] == s["chosen"]:
            note.append("**chosen**")
        if p["sigma"] == s["best"]:
            note.append("best")
        if p["sigma"] in s["plateau"]:
            note.append("plateau")
        if p["locks_out"]:
            note.append("locks out")
        if p["is_kf"]:
            note.append("= KF")
        lines.append(f"| {k} | " + " | ".join(iv(p["scenarios"][sc]["metric"]) for sc in SCENARIOS)
                     + f" | {iv(p['score'])} | "
                     + " | ".join(f"{p['scenarios'][sc]['mean_mcc_weight']['value']:.3f}" for sc in SCENARIOS)
                     + f" | {iv(p['true_score'])} | {p['relocks']:g} | {p['diverged']} | {', '.join(note)} |")
    lines.append("| KF | " + " | ".join(iv(s["kf"][sc]["metric"]) for sc in SCENARIOS)
                 + f" | {iv(s['kf_score'])} | " + " | ".join("1" for _ in SCENARIOS)
                 + f" | {iv(s['kf_true_score'])} | 0 | {sum(s['kf'][sc]['diverged'] for sc in SCENARIOS)} "
                 + "| reference |")
    d = s["chosen_vs_kf_decrease"]
    lines += ["", f"Chosen sigma = {s['chosen']:g} (best {s['best']:g}; plateau {s['plateau']}). "
              f"Its score is {100 * d['value']:.1f} % [{100 * d['lo']:.1f}, {100 * d['hi']:.1f}] below the KF's. "
              f"The MCC-KF locks out (mean L_k < {LOCKOUT_WEIGHT:g}, an estimator re-init after a lock-out, or a "
              f"diverged flight) at sigma <= "
              f"{s['locks_out_at_or_below']} and is the KF (mean L_k > {KF_WEIGHT:g}) at sigma >= "
              f"{s['is_kf_at_or_above']} (None: not on this grid).", "",
              f"## q_integral (the same weight on the x, y, psi integrators; sigma = {s['chosen']:g})", "",
              "| q_integral | " + " | ".join(f"{SCENARIO_LABEL[sc]} {ESTIMATOR_LABEL[e]}" for sc in SCENARIOS
                                             for e in ("kf", "mcc_kf"))
              + " | score | MSE true vs ref. (m²), all four | re-inits | diverged | note |",
              "|---|" + "---|" * (2 * len(SCENARIOS) + 5)]
    for k, p in q["points"].items():
        note = []
        if p["q_integral"] == q["chosen"]:
            note.append("**chosen**")
        if p["q_integral"] == q["best"]:
            note.append("best")
        if p["q_integral"] in q["plateau"]:
            note.append("plateau")
        lines.append(f"| {k} | " + " | ".join(iv(c["metric"]) for c in p["cells"].values())
                     + f" | {iv(p['score'])} | {iv(p['true_score'])} | {p['relocks']:g} | {p['diverged']} "
                     + f"| {', '.join(note)} |")
    lines += ["", f"Chosen q_integral = {q['chosen']:g} on each of x, y, psi (best {q['best']:g}; "
              f"plateau {q['plateau']}).", "",
              "Defaults to set in common/config.py: "
              f"`estimator.sigma = {s['chosen']:g}`, `controller.q_integral = ({q['chosen']:g},) * 3`.", "",
              f"Wall time {res['timing']['wall_s']:.0f} s for {res['timing']['flights']} flights.", ""]
    return "\n".join(lines)


def _triple(ivs: Sequence[dict[str, Any]]) -> tuple[list[float], list[float], list[float]]:
    return [d["value"] for d in ivs], [d["lo"] for d in ivs], [d["hi"] for d in ivs]


def write_plots(res: dict[str, Any], out: Path) -> list[str]:
    from bench.figures import sweep_figure

    s, q = res["sigma"], res["q_integral"]
    pts = list(s["points"].values())
    curves = {f"MCC-KF, {SCENARIO_LABEL[sc]}": _triple([p["scenarios"][sc]["metric"] for p in pts])
              for sc in SCENARIOS}
    kf = {f"KF, {SCENARIO_LABEL[sc]}": (s["kf"][sc]["metric"]["value"], s["kf"][sc]["metric"]["lo"],
                                        s["kf"][sc]["metric"]["hi"]) for sc in SCENARIOS}
    weights = {SCENARIO_LABEL[sc]: [p["scenarios"][sc]["mean_mcc_weight"]["value"] for p in pts] for sc in SCENARIOS}
    sweep_figure(s["grid"], curves, kf, weights, "sigma (kernel size on the R⁻¹-weighted innovation norm)",
                 f"MCC-KF kernel size sweep, seeds {res['seeds'][0]}.. (chosen {s['chosen']:g})",
                 out / "sigma.png", chosen=s["chosen"])
    qp = list(q["points"].values())
    qcurves = {c.replace("/", ", "): _triple([p["cells"][c]["metric"] for p in qp]) for c in qp[0]["cells"]}
    sweep_figure(q["grid"], qcurves, {}, None, "q_integral (weight of each integrator state)",
                 f"integral weight sweep at sigma {s['chosen']:g} (chosen {q['chosen']:g})",
                 out / "q_integral.png", chosen=q["chosen"])
    return ["sigma.png", "q_integral.png"]


def run(base: StackConfig, seeds: Sequence[int], seconds: float, *, sigmas: Sequence[float] = SIGMAS,
        qs: Sequence[float] = Q_INTEGRALS, jobs: int, out: Path, progress: bool = True) -> dict[str, Any]:
    if min(seeds) < SWEEP_SEED0:
        raise ConfigError(f"sweep seeds must be >= {SWEEP_SEED0} (disjoint from the evaluation), got {min(seeds)}")
    s_out, s_timing = timed_run(sigma_flights(base, sigmas, seeds, seconds), jobs, "sigma", progress)
    s_res = analyse_sigma(s_out, sigmas)
    chosen = replace(base, estimator=replace(base.estimator, sigma=s_res["chosen"]))
    q_out, q_timing = timed_run(q_flights(chosen, qs, seeds, seconds), jobs, "q_integral", progress)
    q_res = analyse_q(q_out, qs)
    res: dict[str, Any] = {
        "seeds": list(seeds), "seconds": seconds, "base_q_integral": list(base.controller.q_integral),
        "sigma": s_res, "q_integral": q_res,
        "timing": {"wall_s": s_timing.wall + q_timing.wall, "flights": s_timing.flights + q_timing.flights,
                   "sigma": s_timing.as_dict(), "q_integral": q_timing.as_dict()},
        "recommended": {"estimator.sigma": s_res["chosen"], "controller.q_integral": [q_res["chosen"]] * 3},
        "config": asdict(base), "versions": versions(),
        "flights": [{"key": list(o.key), "seed": o.seed, METRIC: o.summary.get(METRIC),
                     "mean_mcc_weight": o.summary.get("mean_mcc_weight"), "diverged": o.diverged, "error": o.error}
                    for o in (*s_out, *q_out)],
    }
    out.mkdir(parents=True, exist_ok=True)
    res["figures"] = write_plots(res, out)
    (out / "results.json").write_text(json.dumps(_json_safe(res), indent=1) + "\n")
    (out / "sweep.md").write_text(sweep_md(res))
    return res


def _grid(text: str | None, default: Sequence[float], name: str) -> list[float]:
    if not text:
        return list(default)
    try:
        grid = sorted(float(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(f"{name} must be a comma-separated list of numbers, got {text!r}") from None
    if not grid or any(not (math.isfinite(v) and v > 0) for v in grid):
        raise ConfigError(f"{name} must list positive numbers, got {text!r}")
    return grid


def main(ns: argparse.Namespace) -> int:
    base = load_config(ns.config) if getattr(ns, "config", None) else StackConfig()
    if ns.seeds < 2:
        raise ConfigError(f"--seeds must be >= 2 for an interval over seeds, got {ns.seeds}")
    if not ns.seconds > 0:
        raise ConfigError(f"--seconds must be > 0, got {ns.seconds}")
    sigmas = _grid(getattr(ns, "sigmas", None), SIGMAS, "--sigmas")
    qs = _grid(getattr(ns, "q_integrals", None), Q_INTEGRALS, "--q-integrals")
    jobs = ns.jobs if ns.jobs is not None else default_jobs()
    out = Path(ns.out)
    res = run(base, [SWEEP_SEED0 + i for i in range(ns.seeds)], ns.seconds, sigmas=sigmas, qs=qs, jobs=jobs, out=out)
    print((out / "sweep.md").read_text())
    print(f"wrote {out / 'results.json'}, {out / 'sweep.md'}, " + ", ".join(str(out / f) for f in res["figures"]))
    return 0
