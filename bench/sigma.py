"""`uwbquad bench sigma`: choose the MCC kernel size sigma and the controller's integral weights
q_integral (neither is given by the paper; docs/FIDELITY.md item 5) by a documented sweep, on seeds
disjoint from those of the evaluation (`bench paper` uses 0..N-1; this uses SWEEP_SEED0 and up),
on the evaluation's configuration (bench.paper.paper_config: no anti-windup, as in the paper).

A round sweeps sigma on a log grid at the current q_integral, both scenarios of the paper, with
the KF flown on the same seeds as the reference; then q_integral (the same weight on the x, y and
psi integrators) at the chosen sigma, for both estimators (the controller serves both, so both
count). Rounds repeat until neither choice changes (coordinate descent; a sweep whose inputs did
not change would repeat the previous one exactly, so it is skipped).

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

from uwbquad.bench import stats
from uwbquad.bench.montecarlo import Flight, Outcome, default_jobs, group, timed_run, values, versions
from uwbquad.bench.paper import (
    ESTIMATOR_LABEL,
    SCENARIO_LABEL,
    SCENARIOS,
    estimator_config,
    json_safe,
    paper_config,
    scenario_config,
)
from uwbquad.common.config import StackConfig, load_config
from uwbquad.common.errors import ConfigError

log = logging.getLogger(__name__)

SWEEP_SEED0 = 10_000
SIGMAS = (0.5, 1.0, 2.0, 3.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0, 500.0, 1000.0)
Q_INTEGRALS = (1e-6, 1e-5, 1e-4, 3e-4, 1e-3, 3e-3, 1e-2, 3e-2, 1e-1)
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
            "best_at_edge": best in (keys[0], keys[-1]), "difference_to_best": diffs}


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


def _iv(d: dict[str, Any]) -> str:
    return f"{d['value']:.4f} [{d['lo']:.4f}, {d['hi']:.4f}]"


def _edge_note(r: dict[str, Any], name: str) -> list[str]:
    if not r["best_at_edge"]:
        return []
    return [f"**The best {name} lies at the edge of the grid: the optimum may be outside it; extend the grid.**", ""]


def _sigma_md(s: dict[str, Any], q_integral: Sequence[float], title: str) -> list[str]:
    lines = [f"## {title}: sigma (q_integral {list(q_integral)})", "",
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
        lines.append(f"| {k} | " + " | ".join(_iv(p["scenarios"][sc]["metric"]) for sc in SCENARIOS)
                     + f" | {_iv(p['score'])} | "
                     + " | ".join(f"{p['scenarios'][sc]['mean_mcc_weight']['value']:.3f}" for sc in SCENARIOS)
                     + f" | {_iv(p['true_score'])} | {p['relocks']:g} | {p['diverged']} | {', '.join(note)} |")
    lines.append("| KF | " + " | ".join(_iv(s["kf"][sc]["metric"]) for sc in SCENARIOS)
                 + f" | {_iv(s['kf_score'])} | " + " | ".join("1" for _ in SCENARIOS)
                 + f" | {_iv(s['kf_true_score'])} | 0 | {sum(s['kf'][sc]['diverged'] for sc in SCENARIOS)} "
                 + "| reference |")
    d = s["chosen_vs_kf_decrease"]
    lines += ["", f"Chosen sigma = {s['chosen']:g} (best {s['best']:g}; plateau {s['plateau']}). "
              f"Its score is {100 * d['value']:.1f} % [{100 * d['lo']:.1f}, {100 * d['hi']:.1f}] below the KF's. "
              f"The MCC-KF locks out (mean L_k < {LOCKOUT_WEIGHT:g}, an estimator re-init after a lock-out, or a "
              f"diverged flight) at sigma <= {s['locks_out_at_or_below']} and is the KF (mean L_k > {KF_WEIGHT:g}) "
              f"at sigma >= {s['is_kf_at_or_above']} (None: not on this grid).", "", *_edge_note(s, "sigma")]
    return lines


def _q_md(q: dict[str, Any], sigma: float, title: str) -> list[str]:
    lines = [f"## {title}: q_integral (the same weight on the x, y, psi integrators; sigma = {sigma:g})", "",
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
        lines.append(f"| {k} | " + " | ".join(_iv(c["metric"]) for c in p["cells"].values())
                     + f" | {_iv(p['score'])} | {_iv(p['true_score'])} | {p['relocks']:g} | {p['diverged']} "
                     + f"| {', '.join(note)} |")
    lines += ["", f"Chosen q_integral = {q['chosen']:g} on each of x, y, psi (best {q['best']:g}; "
              f"plateau {q['plateau']}).", "", *_edge_note(q, "q_integral")]
    return lines


def sweep_md(res: dict[str, Any]) -> str:
    seeds = res["seeds"]
    lines = ["# Sweeps of the MCC kernel size sigma and of the integral weights q_integral", "",
             f"{len(seeds)} seeds {seeds[0]}..{seeds[-1]} (disjoint from the evaluation seeds 0..N-1), "
             f"{res['seconds']:g} s flights, both scenarios of the paper. Score of a seed: MSE est. vs ref. (m²) "
             "averaged over the scenarios (and for q_integral also over KF and MCC-KF). Rule: the best point "
             "has the lowest mean score with no diverged flight (for sigma: nor a lock-out); the plateau is "
             "every such point whose paired difference to the best has a 95 % t-interval reaching 0; the "
             "choice is the smallest value on it. The sweeps alternate (sigma at the current q_integral, then "
             "q_integral at the chosen sigma) until neither choice changes or the rounds run out; a sweep "
             "whose inputs did not change would repeat the last one exactly, so it is not flown.", ""]
    for i, rnd in enumerate(res["rounds"], start=1):
        lines += _sigma_md(rnd["sigma"], rnd["q_integral_in"], f"Round {i}")
        if rnd.get("q_integral"):
            lines += _q_md(rnd["q_integral"], rnd["sigma"]["chosen"], f"Round {i}")
    rec = res["recommended"]
    lines += [f"Converged: {'yes' if res['converged'] else 'no (more rounds would be needed)'}.", "",
              "Defaults to set in common/config.py: "
              f"`estimator.sigma = {rec['estimator.sigma']:g}`, "
              f"`controller.q_integral = ({rec['controller.q_integral'][0]:g},) * 3`.", "",
              f"Wall time {res['timing']['wall_s']:.0f} s for {res['timing']['flights']} flights.", ""]
    return "\n".join(lines)


def _triple(ivs: Sequence[dict[str, Any]]) -> tuple[list[float], list[float], list[float]]:
    return [d["value"] for d in ivs], [d["lo"] for d in ivs], [d["hi"] for d in ivs]


def write_plots(res: dict[str, Any], out: Path) -> list[str]:
    from uwbquad.bench.figures import sweep_figure

    names = []
    for i, rnd in enumerate(res["rounds"], start=1):
        s = rnd["sigma"]
        pts = list(s["points"].values())
        curves = {f"MCC-KF, {SCENARIO_LABEL[sc]}": _triple([p["scenarios"][sc]["metric"] for p in pts])
                  for sc in SCENARIOS}
        kf = {f"KF, {SCENARIO_LABEL[sc]}": (s["kf"][sc]["metric"]["value"], s["kf"][sc]["metric"]["lo"],
                                            s["kf"][sc]["metric"]["hi"]) for sc in SCENARIOS}
        weights = {SCENARIO_LABEL[sc]: [p["scenarios"][sc]["mean_mcc_weight"]["value"] for p in pts]
                   for sc in SCENARIOS}
        name = f"sigma_round{i}.png"
        sweep_figure(s["grid"], curves, kf, weights, "sigma (kernel size on the R⁻¹-weighted innovation norm)",
                     f"round {i}: MCC-KF kernel size at q_integral {rnd['q_integral_in'][0]:g}, seeds "
                     f"{res['seeds'][0]}.. (chosen {s['chosen']:g})", out / name, chosen=s["chosen"])
        names.append(name)
        q = rnd.get("q_integral")
        if q:
            qp = list(q["points"].values())
            qcurves = {c.replace("/", ", "): _triple([p["cells"][c]["metric"] for p in qp]) for c in qp[0]["cells"]}
            name = f"q_integral_round{i}.png"
            sweep_figure(q["grid"], qcurves, {}, None, "q_integral (weight of each integrator state)",
                         f"round {i}: integral weight at sigma {s['chosen']:g} (chosen {q['chosen']:g})",
                         out / name, chosen=q["chosen"])
            names.append(name)
    return names


def _with(cfg: StackConfig, sigma: float | None = None, q: float | None = None) -> StackConfig:
    if sigma is not None:
        cfg = replace(cfg, estimator=replace(cfg.estimator, sigma=sigma))
    if q is not None:
        cfg = replace(cfg, controller=replace(cfg.controller, q_integral=(q,) * 3))
    return cfg


def run(base: StackConfig, seeds: Sequence[int], seconds: float, *, sigmas: Sequence[float] = SIGMAS,
        qs: Sequence[float] = Q_INTEGRALS, rounds: int = 2, jobs: int, out: Path,
        progress: bool = True) -> dict[str, Any]:
    """Alternate the sigma and q_integral sweeps (see the module docstring) for up to `rounds`
    rounds; write results.json, sweep.md and the plots into `out`."""
    if min(seeds) < SWEEP_SEED0:
        raise ConfigError(f"sweep seeds must be >= {SWEEP_SEED0} (disjoint from the evaluation), got {min(seeds)}")
    if rounds < 1:
        raise ConfigError(f"rounds must be >= 1, got {rounds}")
    cfg = base
    history: list[dict[str, Any]] = []
    outcomes: list[Outcome] = []
    timings: list[dict[str, Any]] = []
    converged = False
    for r in range(rounds):
        s_out, s_timing = timed_run(sigma_flights(cfg, sigmas, seeds, seconds), jobs, f"sigma, round {r + 1}",
                                    progress)
        s_res = analyse_sigma(s_out, sigmas)
        outcomes += s_out
        timings.append(s_timing.as_dict())
        rnd: dict[str, Any] = {"q_integral_in": list(cfg.controller.q_integral), "sigma": s_res}
        history.append(rnd)
        if r > 0 and s_res["chosen"] == cfg.estimator.sigma:
            converged = True
            break
        cfg = _with(cfg, sigma=s_res["chosen"])
        q_out, q_timing = timed_run(q_flights(cfg, qs, seeds, seconds), jobs, f"q_integral, round {r + 1}",
                                    progress)
        q_res = analyse_q(q_out, qs)
        outcomes += q_out
        timings.append(q_timing.as_dict())
        rnd["q_integral"] = q_res
        if all(v == q_res["chosen"] for v in cfg.controller.q_integral):
            converged = True  # q_integral unchanged: the next sigma sweep would repeat this one exactly
            break
        cfg = _with(cfg, q=q_res["chosen"])
    res: dict[str, Any] = {
        "seeds": list(seeds), "seconds": seconds, "base_q_integral": list(base.controller.q_integral),
        "base_sigma": base.estimator.sigma, "rounds": history, "converged": converged,
        "timing": {"wall_s": float(sum(t["wall_s"] for t in timings)), "flights": len(outcomes), "stages": timings},
        "recommended": {"estimator.sigma": cfg.estimator.sigma,
                        "controller.q_integral": list(cfg.controller.q_integral)},
        "config": asdict(base), "versions": versions(),
        "flights": [{"key": list(o.key), "seed": o.seed, METRIC: o.summary.get(METRIC),
                     TRUE_METRIC: o.summary.get(TRUE_METRIC), "mean_mcc_weight": o.summary.get("mean_mcc_weight"),
                     "relocks": o.summary.get("relocks"), "diverged": o.diverged, "error": o.error}
                    for o in outcomes],
    }
    out.mkdir(parents=True, exist_ok=True)
    res["figures"] = write_plots(res, out)
    (out / "results.json").write_text(json.dumps(json_safe(res), indent=1) + "\n")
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
    base = paper_config(load_config(ns.config) if getattr(ns, "config", None) else StackConfig())
    if ns.seeds < 2:
        raise ConfigError(f"--seeds must be >= 2 for an interval over seeds, got {ns.seeds}")
    if not ns.seconds > 0:
        raise ConfigError(f"--seconds must be > 0, got {ns.seconds}")
    sigmas = _grid(getattr(ns, "sigmas", None), SIGMAS, "--sigmas")
    qs = _grid(getattr(ns, "q_integrals", None), Q_INTEGRALS, "--q-integrals")
    jobs = ns.jobs if ns.jobs is not None else default_jobs()
    out = Path(ns.out)
    rounds = getattr(ns, "rounds", 2)
    res = run(base, [SWEEP_SEED0 + i for i in range(ns.seeds)], ns.seconds, sigmas=sigmas, qs=qs, rounds=rounds,
              jobs=jobs, out=out)
    print((out / "sweep.md").read_text())
    print(f"wrote {out / 'results.json'}, {out / 'sweep.md'}, " + ", ".join(str(out / f) for f in res["figures"]))
    return 0
