"""The deterministic closed loop: repeatable bit for bit, and `uwbquad sim` writes what it says."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from uwbquad.app.cli import main
from uwbquad.common.config import StackConfig
from uwbquad.flight.recorder import COLUMNS
from uwbquad.flight.sim import simulate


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
