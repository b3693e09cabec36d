"""The deterministic closed loop: repeatable bit for bit, and `uwbquad sim` writes what it says."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from uwbquad.app.cli import main
from uwbquad.common.config import StackConfig
from uwbquad.flight.recorder import COLUMNS
from uwbquad.flight.sim import simulate, write_outputs


def test_the_same_seed_flies_the_same_flight_bit_for_bit_and_another_seed_does_not() -> None:
    cfg = StackConfig()
    first, second = simulate(cfg, 8.0), simulate(cfg, 8.0)
    assert first.data.shape[0] > 100
    np.testing.assert_array_equal(first.data, second.data)
    other = simulate(replace(cfg, seed=1), 8.0)
    assert not np.array_equal(first.data, other.data)


def test_kf_and_mcc_kf_of_one_seed_see_the_same_fixes_until_their_commands_differ() -> None:
    # Paired Monte Carlo: the noise streams do not depend on the estimator. The very first fix is taken
    # before any command depends on the estimate, so it is identical.
    cfg = StackConfig()
    kf = simulate(replace(cfg, estimator=replace(cfg.estimator, kind="kf")), 1.0).data
    mcc = simulate(replace(cfg, estimator=replace(cfg.estimator, kind="mcc_kf")), 1.0).data
    fx = COLUMNS.index("fix_x")
    assert kf[0, fx] == mcc[0, fx]


def test_sim_command_writes_the_time_series_and_a_summary(tmp_path: Path, capsys: object) -> None:
    assert main(["--log-level", "WARNING", "sim", "--seconds", "5", "--seed", "3", "--out", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["seed"] == 3 and summary["samples"] > 50 and not summary["diverged"]
    for key in ("mse_est_vs_ref", "mse_true_vs_ref", "rmse_est_vs_true", "final_position_error", "dropped"):
        assert key in summary
    header = (tmp_path / "flight.csv").read_text().splitlines()[0]
    assert header.startswith("t,true_x,true_y")


def test_a_missing_config_file_is_a_clear_error(tmp_path: Path, capsys: object) -> None:
    assert main(["sim", "--config", str(tmp_path / "nope.toml")]) == 2
    err = capsys.readouterr().err  # type: ignore[attr-defined]
    assert "nope.toml" in err and "does not exist" in err


def test_flight_csv_writes_counts_as_integers_and_times_without_float_noise(tmp_path: Path) -> None:
    import csv

    from uwbquad.flight.recorder import INTEGER_COLUMNS, TIME_DECIMALS, write_csv

    result = simulate(StackConfig(), 3.0)
    write_csv(result.data, tmp_path / "flight.csv")
    with (tmp_path / "flight.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(result.data)
    for row in rows:
        for name in INTEGER_COLUMNS:
            assert row[name].isdigit(), (name, row[name])
        decimals = row["t"].partition(".")[2]
        assert len(decimals) <= TIME_DECIMALS, row["t"]
    # Everything else round-trips exactly.
    est_x = COLUMNS.index("est_x")
    assert [float(r["est_x"]) for r in rows] == result.data[:, est_x].tolist()


def test_readme_documents_every_flight_csv_column_with_its_unit() -> None:
    from uwbquad.flight.recorder import COLUMN_DOCS

    readme = (Path(__file__).parents[2] / "README.md").read_text()
    for name, (unit, _) in COLUMN_DOCS.items():
        assert f"| `{name}` | {unit} |" in readme, f"README's flight.csv table lacks {name} ({unit})"


def test_summary_records_the_configuration_it_flew(tmp_path: Path) -> None:
    from uwbquad.common.config import from_dict

    cfg = replace(StackConfig(), seed=5)
    cfg = replace(cfg, estimator=replace(cfg.estimator, kind="kf", sigma=3.0))
    write_outputs(simulate(cfg, 1.0), tmp_path, cfg, 1.0)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert from_dict(StackConfig, summary["config"]) == cfg
