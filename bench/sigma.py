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

import json
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from uwbquad.bench import stats
from uwbquad.bench.executors import Executor
from uwbquad.bench.montecarlo import (
    Flight,
    Outcome,
    Timing,
    check_output_dir,
    check_run,
    group,
    timed_run,
    values,
    versions,
)
from uwbquad.bench.paper import (
    ESTIMATOR_LABEL,
    SCENARIO_LABEL,
    SCENARIOS,
    estimator_config,
    json_safe,
    paper_config,
    scenario_config,
)
from uwbquad.common.config import StackConfig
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


@dataclass(frozen=True)
class Choice:
    """The module's rule applied to one sweep: the best grid point, the plateau around it, the
    choice (the smallest value on the plateau), and each point's paired difference to the best."""

    best: float
    chosen: float
    plateau: tuple[float, ...]
    best_at_edge: bool
    difference_to_best: dict[str, stats.Interval]


def choose(grid: Sequence[float], scores: dict[str, np.ndarray], eligible: dict[str, bool]) -> Choice:
    """Apply the module's rule. scores[g(x)] holds one score per seed (same seed order for every x);
    eligible[g(x)]: no flight diverged there (and, for sigma, the MCC-KF did not lock out)."""
    keys = [_g(x) for x in grid]
    means = {k: float(np.mean(scores[k])) for k in keys}
    ok = [k for k in keys if eligible[k] and math.isfinite(means[k])]
    if not ok:
        raise ConfigError("no grid point is eligible (every one diverged or locked out): widen or move the grid")
    best = min(ok, key=lambda k: means[k])
    diffs = {k: stats.paired_difference(scores[best], scores[k]) for k in keys}
    plateau = [k for k in ok if k == best or diffs[k].lo <= 0.0]
    chosen = min(plateau, key=float)
    return Choice(float(best), float(chosen), tuple(float(k) for k in plateau), best in (keys[0], keys[-1]), diffs)


@dataclass(frozen=True)
class SigmaCell:
    """The MCC-KF flights of one sigma and one scenario."""

    metric: stats.Interval
    mean_mcc_weight: stats.Interval
    diverged: int
    relocks: float


@dataclass(frozen=True)
class SigmaPoint:
    sigma: float
    scenarios: dict[str, SigmaCell]
    score: stats.Interval
    true_score: stats.Interval
    diverged: int
    relocks: float
    locks_out: bool
    is_kf: bool


@dataclass(frozen=True)
class KfCell:
    """The KF flights of one scenario, the sigma sweep's reference."""

    metric: stats.Interval
    diverged: int


@dataclass(frozen=True)
class SigmaSweep:
    grid: tuple[float, ...]
    points: dict[str, SigmaPoint]
    kf: dict[str, KfCell]
    kf_score: stats.Interval
    kf_true_score: stats.Interval
    choice: Choice
    chosen_vs_kf_decrease: stats.Interval
    locks_out_at_or_below: float | None
    is_kf_at_or_above: float | None


@dataclass(frozen=True)
class QCell:
    """The flights of one q_integral, one scenario and one estimator."""

    metric: stats.Interval
    diverged: int
    relocks: float


@dataclass(frozen=True)
class QPoint:
    q_integral: float
    cells: dict[str, QCell]  # by "scenario/estimator"
    score: stats.Interval
    true_score: stats.Interval
    diverged: int
    relocks: float


@dataclass(frozen=True)
class QSweep:
    grid: tuple[float, ...]
    points: dict[str, QPoint]
    choice: Choice


@dataclass(frozen=True)
class SweepRound:
    q_integral_in: tuple[float, ...]
    sigma: SigmaSweep
    q_integral: QSweep | None


@dataclass(frozen=True)
class SweepFlight:
    key: tuple[str, ...]
    seed: int
    mse_est_vs_ref: float
    mse_true_vs_ref: float
    mean_mcc_weight: float
    relocks: float
    diverged: bool
    error: str | None


@dataclass(frozen=True)
class SweepResults:
    """Every round of `bench sigma`, the values it recommends, and the timing of each stage."""

    seeds: tuple[int, ...]
    seconds: float
    base_q_integral: tuple[float, ...]
    base_sigma: float
    rounds: tuple[SweepRound, ...]
    converged: bool
    stages: tuple[Timing, ...]
    recommended_sigma: float
    recommended_q_integral: tuple[float, ...]
    config: StackConfig
    versions: dict[str, str]
    flights: tuple[SweepFlight, ...]

    @property
    def wall_s(self) -> float:
        return float(sum(t.wall_s for t in self.stages))

    @property
    def n_flights(self) -> int:
        return len(self.flights)


def analyse_sigma(outcomes: Sequence[Outcome], sigmas: Sequence[float]) -> SigmaSweep:
    by = group(outcomes)
    points: dict[str, SigmaPoint] = {}
    scores: dict[str, np.ndarray] = {}
    for s in sigmas:
        k = _g(s)
        per: dict[str, SigmaCell] = {}
        for scen in SCENARIOS:
            outs = by[("sigma", scen, k)]
            per[scen] = SigmaCell(stats.t_interval(values(outs, METRIC)),
                                  stats.t_interval(values(outs, "mean_mcc_weight")),
                                  sum(o.diverged for o in outs), float(np.nansum(values(outs, "relocks"))))
        scores[k] = np.mean([values(by[("sigma", scen, k)], METRIC) for scen in SCENARIOS], axis=0)
        true_score = np.mean([values(by[("sigma", scen, k)], TRUE_METRIC) for scen in SCENARIOS], axis=0)
        div = sum(per[scen].diverged for scen in SCENARIOS)
        w = [per[scen].mean_mcc_weight.value for scen in SCENARIOS]
        relocked = sum(per[scen].relocks for scen in SCENARIOS)
        points[k] = SigmaPoint(float(s), per, stats.t_interval(scores[k]), stats.t_interval(true_score), div, relocked,
                               locks_out=div > 0 or relocked > 0 or min(w) < LOCKOUT_WEIGHT, is_kf=min(w) > KF_WEIGHT)
    kf = {scen: KfCell(stats.t_interval(values(by[("sigma", scen, "kf")], METRIC)),
                       sum(o.diverged for o in by[("sigma", scen, "kf")])) for scen in SCENARIOS}
    kf_score = np.mean([values(by[("sigma", scen, "kf")], METRIC) for scen in SCENARIOS], axis=0)
    kf_true = np.mean([values(by[("sigma", scen, "kf")], TRUE_METRIC) for scen in SCENARIOS], axis=0)
    pick = choose(sigmas, scores, {k: not p.locks_out for k, p in points.items()})
    lock = [p.sigma for p in points.values() if p.locks_out and p.sigma < pick.chosen]
    kfl = [p.sigma for p in points.values() if p.is_kf and p.sigma > pick.chosen]
    return SigmaSweep(tuple(float(s) for s in sigmas), points, kf, stats.t_interval(kf_score),
                      stats.t_interval(kf_true), pick,
                      stats.paired_decrease(kf_score, scores[_g(pick.chosen)], rng=np.random.default_rng(SWEEP_SEED0)),
                      max(lock) if lock else None, min(kfl) if kfl else None)


def analyse_q(outcomes: Sequence[Outcome], qs: Sequence[float]) -> QSweep:
    by = group(outcomes)
    points: dict[str, QPoint] = {}
    scores: dict[str, np.ndarray] = {}
    for q in qs:
        k = _g(q)
        per: dict[str, QCell] = {}
        cols = []
        true_cols = []
        for scen in SCENARIOS:
            for est in ("kf", "mcc_kf"):
                outs = by[("q", scen, est, k)]
                per[f"{scen}/{est}"] = QCell(stats.t_interval(values(outs, METRIC)), sum(o.diverged for o in outs),
                                             float(np.nansum(values(outs, "relocks"))))
                cols.append(values(outs, METRIC))
                true_cols.append(values(outs, TRUE_METRIC))
        scores[k] = np.mean(cols, axis=0)
        points[k] = QPoint(float(q), per, stats.t_interval(scores[k]), stats.t_interval(np.mean(true_cols, axis=0)),
                           sum(v.diverged for v in per.values()), sum(v.relocks for v in per.values()))
    return QSweep(tuple(float(q) for q in qs), points,
                  choose(qs, scores, {k: p.diverged == 0 for k, p in points.items()}))


def _with(cfg: StackConfig, sigma: float | None = None, q: float | None = None) -> StackConfig:
    if sigma is not None:
        cfg = replace(cfg, estimator=replace(cfg.estimator, sigma=sigma))
    if q is not None:
        cfg = replace(cfg, controller=replace(cfg.controller, q_integral=(q,) * 3))
    return cfg


def sweep(base: StackConfig, seeds: Sequence[int], seconds: float, *, sigmas: Sequence[float] = SIGMAS,
          qs: Sequence[float] = Q_INTEGRALS, rounds: int = 2, jobs: int, progress: bool = True,
          executor: Executor | None = None) -> tuple[SweepResults, list[Outcome]]:
    """Alternate the sigma and q_integral sweeps (see the module docstring) for up to `rounds` rounds."""
    if min(seeds) < SWEEP_SEED0:
        raise ConfigError(f"sweep seeds must be >= {SWEEP_SEED0} (disjoint from the evaluation), got {min(seeds)}")
    if rounds < 1:
        raise ConfigError(f"rounds must be >= 1, got {rounds}")
    cfg = base
    history: list[SweepRound] = []
    outcomes: list[Outcome] = []
    timings: list[Timing] = []
    converged = False
    for r in range(rounds):
        s_out, s_timing = timed_run(sigma_flights(cfg, sigmas, seeds, seconds), jobs, f"sigma, round {r + 1}",
                                    progress, executor)
        s_res = analyse_sigma(s_out, sigmas)
        outcomes += s_out
        timings.append(s_timing)
        q_in = tuple(cfg.controller.q_integral)
        if r > 0 and s_res.choice.chosen == cfg.estimator.sigma:
            history.append(SweepRound(q_in, s_res, None))
            converged = True
            break
        cfg = _with(cfg, sigma=s_res.choice.chosen)
        q_out, q_timing = timed_run(q_flights(cfg, qs, seeds, seconds), jobs, f"q_integral, round {r + 1}",
                                    progress, executor)
        q_res = analyse_q(q_out, qs)
        outcomes += q_out
        timings.append(q_timing)
        history.append(SweepRound(q_in, s_res, q_res))
        if all(v == q_res.choice.chosen for v in cfg.controller.q_integral):
            converged = True  # q_integral unchanged: the next sigma sweep would repeat this one exactly
            break
        cfg = _with(cfg, q=q_res.choice.chosen)
    flights = tuple(SweepFlight(o.key, o.seed, o.metric(METRIC), o.metric(TRUE_METRIC), o.metric("mean_mcc_weight"),
                                o.metric("relocks"), o.diverged, o.error) for o in outcomes)
    res = SweepResults(tuple(seeds), seconds, tuple(base.controller.q_integral), base.estimator.sigma,
                       tuple(history), converged, tuple(timings), cfg.estimator.sigma,
                       tuple(cfg.controller.q_integral), base, versions(), flights)
    return res, outcomes


def parse_grid(text: str | None, default: Sequence[float], name: str) -> list[float]:
    """A comma-separated grid of positive numbers (default when text is empty or None), sorted."""
    if not text:
        return list(default)
    try:
        grid = sorted(float(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(f"{name} must be a comma-separated list of numbers, got {text!r}") from None
    if not grid or any(not (math.isfinite(v) and v > 0) for v in grid):
        raise ConfigError(f"{name} must list positive numbers, got {text!r}")
    return grid


def run_sigma(seeds: int, out: Path | None, jobs: int, *, sigmas: Sequence[float] = SIGMAS,
              q_integrals: Sequence[float] = Q_INTEGRALS, rounds: int = 2, seconds: float = 60.0,
              config: StackConfig | None = None, progress: bool = True,
              executor: Executor | None = None) -> SweepResults:
    """Sweep on seeds SWEEP_SEED0..SWEEP_SEED0+seeds-1 with `jobs` worker processes, on `config`
    (default: the defaults) flown as the paper did; when `out` is given (checked before anything
    flies) write results.json, sweep.md and the plots there. `executor` (default: the local pool of
    `jobs` processes) is where the flights fly (bench.executors)."""
    check_run(seeds, seconds, jobs)
    for name, grid in (("--sigmas", sigmas), ("--q-integrals", q_integrals)):
        if not grid or any(not (math.isfinite(v) and v > 0) for v in grid):
            raise ConfigError(f"{name} must list positive numbers, got {list(grid)}")
    if out is not None:
        check_output_dir(out)
    base = paper_config(config if config is not None else StackConfig())
    res, _ = sweep(base, [SWEEP_SEED0 + i for i in range(seeds)], seconds, sigmas=sorted(sigmas),
                   qs=sorted(q_integrals), rounds=rounds, jobs=jobs, progress=progress, executor=executor)
    if out is not None:
        write_sweep(res, out)
    return res


# Rendering: markdown, JSON and plots.

def _iv(d: stats.Interval) -> str:
    return f"{d.value:.4f} [{d.lo:.4f}, {d.hi:.4f}]"


def _edge_note(c: Choice, name: str) -> list[str]:
    if not c.best_at_edge:
        return []
    return [f"**The best {name} lies at the edge of the grid: the optimum may be outside it; extend the grid.**", ""]


def _notes(x: float, c: Choice) -> list[str]:
    note = []
    if x == c.chosen:
        note.append("**chosen**")
    if x == c.best:
        note.append("best")
    if x in c.plateau:
        note.append("plateau")
    return note


def _sigma_md(s: SigmaSweep, q_integral: Sequence[float], title: str) -> list[str]:
    c = s.choice
    lines = [f"## {title}: sigma (q_integral {list(q_integral)})", "",
             "| sigma | " + " | ".join(f"MSE {SCENARIO_LABEL[sc]}" for sc in SCENARIOS) + " | score | "
             + " | ".join(f"mean L_k {SCENARIO_LABEL[sc]}" for sc in SCENARIOS)
             + " | MSE true vs ref. (m²), both scenarios | re-inits | diverged | note |",
             "|---|" + "---|" * (2 * len(SCENARIOS) + 5)]
    for k, p in s.points.items():
        note = _notes(p.sigma, c)
        if p.locks_out:
            note.append("locks out")
        if p.is_kf:
            note.append("= KF")
        lines.append(f"| {k} | " + " | ".join(_iv(p.scenarios[sc].metric) for sc in SCENARIOS)
                     + f" | {_iv(p.score)} | "
                     + " | ".join(f"{p.scenarios[sc].mean_mcc_weight.value:.3f}" for sc in SCENARIOS)
                     + f" | {_iv(p.true_score)} | {p.relocks:g} | {p.diverged} | {', '.join(note)} |")
    lines.append("| KF | " + " | ".join(_iv(s.kf[sc].metric) for sc in SCENARIOS)
                 + f" | {_iv(s.kf_score)} | " + " | ".join("1" for _ in SCENARIOS)
                 + f" | {_iv(s.kf_true_score)} | 0 | {sum(s.kf[sc].diverged for sc in SCENARIOS)} "
                 + "| reference |")
    d = s.chosen_vs_kf_decrease
    lines += ["", f"Chosen sigma = {c.chosen:g} (best {c.best:g}; plateau {list(c.plateau)}). "
              f"Its score is {100 * d.value:.1f} % [{100 * d.lo:.1f}, {100 * d.hi:.1f}] below the KF's. "
              f"The MCC-KF locks out (mean L_k < {LOCKOUT_WEIGHT:g}, an estimator re-init after a lock-out, or a "
              f"diverged flight) at sigma <= {s.locks_out_at_or_below} and is the KF (mean L_k > {KF_WEIGHT:g}) "
              f"at sigma >= {s.is_kf_at_or_above} (None: not on this grid).", "", *_edge_note(c, "sigma")]
    return lines


def _q_md(q: QSweep, sigma: float, title: str) -> list[str]:
    c = q.choice
    lines = [f"## {title}: q_integral (the same weight on the x, y, psi integrators; sigma = {sigma:g})", "",
             "| q_integral | " + " | ".join(f"{SCENARIO_LABEL[sc]} {ESTIMATOR_LABEL[e]}" for sc in SCENARIOS
                                            for e in ("kf", "mcc_kf"))
             + " | score | MSE true vs ref. (m²), all four | re-inits | diverged | note |",
             "|---|" + "---|" * (2 * len(SCENARIOS) + 5)]
    for k, p in q.points.items():
        lines.append(f"| {k} | " + " | ".join(_iv(cell.metric) for cell in p.cells.values())
                     + f" | {_iv(p.score)} | {_iv(p.true_score)} | {p.relocks:g} | {p.diverged} "
                     + f"| {', '.join(_notes(p.q_integral, c))} |")
    lines += ["", f"Chosen q_integral = {c.chosen:g} on each of x, y, psi (best {c.best:g}; "
              f"plateau {list(c.plateau)}).", "", *_edge_note(c, "q_integral")]
    return lines


def sweep_md(res: SweepResults) -> str:
    seeds = res.seeds
    lines = ["# Sweeps of the MCC kernel size sigma and of the integral weights q_integral", "",
             f"{len(seeds)} seeds {seeds[0]}..{seeds[-1]} (disjoint from the evaluation seeds 0..N-1), "
             f"{res.seconds:g} s flights, both scenarios of the paper. Score of a seed: MSE est. vs ref. (m²) "
             "averaged over the scenarios (and for q_integral also over KF and MCC-KF). Rule: the best point "
             "has the lowest mean score with no diverged flight (for sigma: nor a lock-out); the plateau is "
             "every such point whose paired difference to the best has a 95 % t-interval reaching 0; the "
             "choice is the smallest value on it. The sweeps alternate (sigma at the current q_integral, then "
             "q_integral at the chosen sigma) until neither choice changes or the rounds run out; a sweep "
             "whose inputs did not change would repeat the last one exactly, so it is not flown.", ""]
    for i, rnd in enumerate(res.rounds, start=1):
        lines += _sigma_md(rnd.sigma, rnd.q_integral_in, f"Round {i}")
        if rnd.q_integral is not None:
            lines += _q_md(rnd.q_integral, rnd.sigma.choice.chosen, f"Round {i}")
    lines += [f"Converged: {'yes' if res.converged else 'no (more rounds would be needed)'}.", "",
              "Defaults to set in common/config.py: "
              f"`estimator.sigma = {res.recommended_sigma:g}`, "
              f"`controller.q_integral = ({res.recommended_q_integral[0]:g},) * 3`.", "",
              f"Wall time {res.wall_s:.0f} s for {res.n_flights} flights.", ""]
    return "\n".join(lines)


def _triple(ivs: Sequence[stats.Interval]) -> tuple[list[float], list[float], list[float]]:
    return [d.value for d in ivs], [d.lo for d in ivs], [d.hi for d in ivs]


def plot_names(res: SweepResults) -> list[str]:
    names = []
    for i, rnd in enumerate(res.rounds, start=1):
        names.append(f"sigma_round{i}.png")
        if rnd.q_integral is not None:
            names.append(f"q_integral_round{i}.png")
    return names


def write_plots(res: SweepResults, out: Path) -> list[str]:
    from uwbquad.bench.figures import sweep_figure

    names = []
    for i, rnd in enumerate(res.rounds, start=1):
        s = rnd.sigma
        pts = list(s.points.values())
        curves = {f"MCC-KF, {SCENARIO_LABEL[sc]}": _triple([p.scenarios[sc].metric for p in pts])
                  for sc in SCENARIOS}
        kf = {f"KF, {SCENARIO_LABEL[sc]}": (s.kf[sc].metric.value, s.kf[sc].metric.lo, s.kf[sc].metric.hi)
              for sc in SCENARIOS}
        weights = {SCENARIO_LABEL[sc]: [p.scenarios[sc].mean_mcc_weight.value for p in pts] for sc in SCENARIOS}
        name = f"sigma_round{i}.png"
        sweep_figure(s.grid, curves, kf, weights, "sigma (kernel size on the R⁻¹-weighted innovation norm)",
                     f"round {i}: MCC-KF kernel size at q_integral {rnd.q_integral_in[0]:g}, seeds "
                     f"{res.seeds[0]}.. (chosen {s.choice.chosen:g})", out / name, chosen=s.choice.chosen)
        names.append(name)
        q = rnd.q_integral
        if q is not None:
            qp = list(q.points.values())
            qcurves = {c.replace("/", ", "): _triple([p.cells[c].metric for p in qp]) for c in qp[0].cells}
            name = f"q_integral_round{i}.png"
            sweep_figure(q.grid, qcurves, {}, None, "q_integral (weight of each integrator state)",
                         f"round {i}: integral weight at sigma {s.choice.chosen:g} (chosen {q.choice.chosen:g})",
                         out / name, chosen=q.choice.chosen)
            names.append(name)
    return names


def results_json(res: SweepResults) -> dict[str, Any]:
    """results.json's content."""
    doc = {"seeds": res.seeds, "seconds": res.seconds, "base_q_integral": res.base_q_integral,
           "base_sigma": res.base_sigma, "rounds": res.rounds, "converged": res.converged,
           "timing": {"wall_s": res.wall_s, "flights": res.n_flights, "stages": res.stages},
           "recommended": {"estimator.sigma": res.recommended_sigma,
                           "controller.q_integral": res.recommended_q_integral},
           "config": res.config, "versions": res.versions, "figures": plot_names(res), "flights": res.flights}
    return dict(json_safe(doc))


def write_sweep(res: SweepResults, out: Path) -> None:
    """results.json, sweep.md and the plots into `out`."""
    out.mkdir(parents=True, exist_ok=True)
    write_plots(res, out)
    (out / "results.json").write_text(json.dumps(results_json(res), indent=1) + "\n")
    (out / "sweep.md").write_text(sweep_md(res))


def report(res: SweepResults, out: Path | None) -> str:
    """What `uwbquad bench sigma` prints."""
    lines = [sweep_md(res)]
    if out is not None:
        lines.append(f"wrote {out / 'results.json'}, {out / 'sweep.md'}, "
                     + ", ".join(str(out / f) for f in plot_names(res)))
    return "\n".join(lines)
