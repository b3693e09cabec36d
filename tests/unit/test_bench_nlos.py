"""`uwbquad bench nlos` on a small matrix: every estimator flies the same seeds, the files are
written, the goals carry their measured values, and a wrong scenario name is one line and exit 2."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from uwbquad.app.cli import main
from uwbquad.bench import nlos
from uwbquad.common.config import StackConfig


def test_a_small_run_writes_results_table_and_goals(tmp_path: Path) -> None:
    results = nlos.run(StackConfig(), [0, 1], 6.0, jobs=1, out=tmp_path, only=["los"], progress=False)
    cell = results["cells"]["los"]["estimators"]
    assert set(cell) == set(nlos.ESTIMATORS)
    assert all(c["seeds"] == [0, 1] for c in cell.values())
    assert all(c["divergences"] == 0 for c in cell.values())
    assert cell[nlos.ROBUST]["rmse"]["value"] < 0.1
    los_goal = next(g for g in results["goals"] if g["goal"].startswith("line of sight"))
    assert los_goal["measured"] == cell[nlos.ROBUST]["rmse"]["value"]
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert on_disk["n_seeds"] == 2
    table = (tmp_path / "table.md").read_text()
    assert "range MCC (new)" in table and "gated range EKF" in table and "## Goals" in table
    assert (tmp_path / "error_over_time.png").stat().st_size > 0


def test_the_baseline_is_the_range_filter_with_the_kernel_and_the_biases_off() -> None:
    e = nlos.estimator_config(StackConfig(), nlos.BASELINE).estimator
    assert (e.kind, e.range_kernel_efficiency, e.range_estimate_biases) == ("range_mcc", 1.0, False)
    assert nlos.estimator_config(StackConfig(), "kf").estimator.kind == "kf"


def test_an_unknown_scenario_is_refused_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "nlos", "--only", "fog", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "fog" in err[0]


def test_the_stack_defaults_to_range_mcc_while_bench_paper_flies_the_papers_estimators() -> None:
    from uwbquad.bench import paper

    assert StackConfig().estimator.kind == "range_mcc"
    base = paper.paper_config(StackConfig())
    flights = paper.build_flights(base, [paper.paper_row(base), *paper.extra_rows(base)], [0], 1.0)
    assert {f.cfg.estimator.kind for f in flights} <= {"kf", "mcc_kf"}
