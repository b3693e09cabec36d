import dataclasses
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from uwbquad.bench import paper
from uwbquad.bench.montecarlo import Outcome, Timing, Transport, fly, run_flights
from uwbquad.common.config import StackConfig
from uwbquad.common.errors import ConfigError


def _outcome(key: tuple[str, ...], seed: int, mse: float, diverged: bool = False) -> Outcome:
    summary = {"mse_est_vs_ref": mse, "mse_true_vs_ref": mse, "rmse_est_vs_true": 0.1, "mean_mcc_weight": 1.0,
               "zero_fixes": 0, "diverged": diverged}
    return Outcome(key, seed, summary, {}, {}, 0.0, 5.0)


def test_diverged_flights_are_counted_and_kept_in_the_mean() -> None:
    outs = [_outcome(("paper", "none", "kf"), s, m, d)
            for s, m, d in ((0, 0.1, False), (1, 0.2, False), (2, 50.0, True))]
    got = paper.estimator_stats(outs)
    assert got.diverged == 1 and got.diverged_seeds == (2,)
    assert got.metrics["mse_est_vs_ref"].value == pytest.approx(np.mean([0.1, 0.2, 50.0]))
    assert got.metrics_converged is not None
    assert got.metrics_converged["mse_est_vs_ref"].value == pytest.approx(0.15)


def test_pair_stats_refuses_flights_not_paired_seed_by_seed() -> None:
    kf = [_outcome(("paper", "none", "kf"), s, 0.1) for s in (0, 1)]
    mcc = [_outcome(("paper", "none", "mcc_kf"), s, 0.05) for s in (0, 2)]
    with pytest.raises(ValueError, match="not paired"):
        paper.pair_stats(kf, mcc, ("paper", "none"))


def test_pair_stats_decrease_of_proportional_pairs() -> None:
    kf = [_outcome(("paper", "none", "kf"), s, m) for s, m in enumerate((0.1, 0.2, 0.12, 0.3))]
    mcc = [_outcome(("paper", "none", "mcc_kf"), o.seed, 0.449 * o.summary["mse_est_vs_ref"]) for o in kf]
    got = paper.pair_stats(kf, mcc, ("paper", "none"))
    d = got.decrease["mse_est_vs_ref"]
    assert d.value == pytest.approx(0.551) and d.lo == pytest.approx(0.551) and d.hi == pytest.approx(0.551)
    assert got.mcc_better_seeds["mse_est_vs_ref"] == 4


def test_scenarios_set_the_pre_filter_and_zero_fixes() -> None:
    base = StackConfig()
    med = paper.scenario_config(base, "median")
    none = paper.scenario_config(base, "none")
    assert med.uwb.median_window == 5 and none.uwb.median_window == 0
    assert med.uwb.zero_on_failure and none.uwb.zero_on_failure


def test_the_paper_row_flies_without_anti_windup_as_the_paper_does() -> None:
    base = replace(StackConfig(), controller=replace(StackConfig().controller, anti_windup=True))
    assert not paper.paper_config(base).controller.anti_windup


def test_extra_rows_cover_both_readings_denominators_delays_and_anti_windup() -> None:
    base = StackConfig()
    rows = {r.name: r for r in paper.extra_rows(base)}
    cfgs = {name: r.change(base) for name, r in rows.items()}
    readings = {base.estimator.r_xy, *(c.estimator.r_xy for c in cfgs.values())}
    assert readings == {500e-6, 500.0}
    assert {base.estimator.mcc_denominator, *(c.estimator.mcc_denominator for c in cfgs.values())} == {
        "izanloo", "literal"}
    delays = sorted(lk.delay for c in cfgs.values() for lk in c.links
                    if lk.service == "estimator" and lk.topic == "uwb/fix")
    assert delays == pytest.approx([0.05, 0.10, 0.15])
    assert {base.controller.anti_windup, *(c.controller.anti_windup for c in cfgs.values())} == {False, True}


def test_smoke_run_writes_results_table_and_figures(tmp_path: Path) -> None:
    res = paper.run_paper(2, Transport.DETERMINISTIC, False, tmp_path, 2, seconds=5.0, progress=False)
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["seeds"] == [0, 1] and len(saved["flights"]) == 8  # 2 scenarios x 2 estimators x 2 seeds
    assert {"row", "seed", "mse_est_vs_ref", "diverged", "wall_s"} <= set(saved["flights"][0])
    for scen in paper.SCENARIOS:
        entry = saved["rows"]["paper"]["scenarios"][scen]
        for est in paper.ESTIMATORS:
            e = entry["estimators"][est]
            assert e["n"] == 2
            assert math.isfinite(float(e["metrics"]["mse_est_vs_ref"]["value"]))
        assert "decrease" in entry["paired"]
    table = (tmp_path / "table.md").read_text()
    assert "0.066" in table and "55.1 %" in table
    assert len(res.representatives) == 2
    for fig in saved["figures"].values():
        assert (tmp_path / fig["figure"]).stat().st_size > 10_000
    assert saved["versions"]["numpy"] == np.__version__
    assert res.rows["paper"].scenarios["none"].paired is not None


def test_a_flight_in_a_spawned_worker_equals_the_same_flight_in_process() -> None:
    flights = paper.build_flights(StackConfig(), paper.extra_rows(StackConfig())[2:3], [3], 3.0)[:2]
    pooled = run_flights(flights, jobs=2, progress=False)
    for f, o in zip(flights, pooled, strict=True):
        here = fly(f)
        assert o.summary == here.summary


def test_kf_and_a_wide_kernel_mcc_kf_of_one_seed_see_the_same_noise() -> None:
    # With sigma huge, L_k = 1 to rounding: the MCC-KF is the KF, so paired flights must agree.
    base = replace(StackConfig(), estimator=replace(StackConfig().estimator, sigma=1e9))
    flights = paper.build_flights(base, [paper.paper_row(base)], [5], 3.0)
    kf, mcc = fly(flights[0]), fly(flights[1])
    assert kf.key[2] == "kf" and mcc.key[2] == "mcc_kf"
    assert mcc.metric("mse_est_vs_ref") == pytest.approx(kf.metric("mse_est_vs_ref"), rel=1e-9)


def test_an_output_folder_that_cannot_be_written_is_refused_before_anything_flies(tmp_path: Path) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    with pytest.raises(ConfigError, match="cannot write to the output folder"):
        paper.run_paper(2, Transport.DETERMINISTIC, False, blocker / "out", 1, seconds=1e-9, progress=False)


def test_results_are_frozen_and_render_without_flying_again() -> None:
    outs = [_outcome(("paper", scen, est), s, m)
            for scen in paper.SCENARIOS for est in paper.ESTIMATORS for s, m in ((0, 0.1), (1, 0.2), (2, 0.15))]
    rows = [paper.paper_row(StackConfig())]
    timing = Timing.of(1.0, outs, 1)
    res = paper.analyse_paper(outs, rows, StackConfig(), transport=Transport.DETERMINISTIC, seeds=[0, 1, 2],
                              seconds=5.0, time_scale=1.0, timing=timing)
    with pytest.raises(dataclasses.FrozenInstanceError):
        res.seconds = 1.0  # type: ignore[misc]
    table = paper.table_md(res)
    assert "| none | KF | 0.150 [" in table and "0.0 %" in table  # same MSE for both: no decrease
    doc = paper.results_json(res)
    assert doc["rows"]["paper"]["scenarios"]["median"]["estimators"]["kf"]["metrics"]["mse_est_vs_ref"]["n"] == 3
    assert json.loads(json.dumps(doc))["transport"] == "deterministic"
