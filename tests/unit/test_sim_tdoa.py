"""A whole TDoA flight on the deterministic transport (uwb.mode "tdoa"): the stack's default estimator
(range_mcc, fusing each difference) and the paper's MCC-KF (on the TDoA fix) hold the hover with one
anchor occluded, and `uwbquad sim --config F` flies a TDoA configuration file."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from uwbquad.app.cli import main
from uwbquad.common.config import StackConfig
from uwbquad.common.vocabulary import EstimatorKind, UwbMode
from uwbquad.flight.recorder import column
from uwbquad.flight.sim import simulate

OCCLUDED_AT = 27.0  # s: the default schedule occludes anchor 2 then (bias 0.6 m, spread 0.3 m)


def _tdoa(kind: EstimatorKind, seed: int = 0) -> StackConfig:
    cfg = StackConfig(seed=seed)
    return replace(cfg, uwb=replace(cfg.uwb, mode=UwbMode.TDOA), estimator=replace(cfg.estimator, kind=kind))


def _errors(data: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    t = column(data, "t")
    err = np.hypot(column(data, "est_x") - column(data, "true_x"), column(data, "est_y") - column(data, "true_y"))
    return t, err


def test_a_tdoa_flight_with_one_anchor_occluded_holds_with_range_mcc() -> None:
    result = simulate(_tdoa(EstimatorKind.RANGE_MCC), 60.0)
    t, err = _errors(result.data)
    during = t >= OCCLUDED_AT
    assert not result.summary["diverged"]
    # The goal of bench nlos is 0.03 m during an occlusion; the two-way flight of this seed: 0.022 m.
    rmse = float(np.sqrt(np.mean(err[during] ** 2)))
    assert rmse < 0.03
    twr = simulate(replace(_tdoa(EstimatorKind.RANGE_MCC), uwb=StackConfig().uwb), 60.0)
    t2, err2 = _errors(twr.data)
    assert rmse < 1.3 * float(np.sqrt(np.mean(err2[t2 >= OCCLUDED_AT] ** 2)))
    # The true position's wander at the end is the hover loop's (as in the two-way flight), not the estimate's.
    assert result.summary["final_position_error"] < 1.5 * twr.summary["final_position_error"]
    assert not any(k.startswith("uwb/tdoa") for k in result.dropped["estimator"])  # every TdoaSet was taken


def test_the_papers_mcc_kf_flies_a_tdoa_flight_on_the_tdoa_fix() -> None:
    result = simulate(_tdoa(EstimatorKind.MCC_KF), 60.0)
    t, err = _errors(result.data)
    assert not result.summary["diverged"]
    assert float(np.sqrt(np.mean(err[t < OCCLUDED_AT] ** 2))) < 0.1
    assert result.summary["final_position_error"] < 0.3


def test_uwbquad_sim_flies_a_tdoa_configuration_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    config = tmp_path / "tdoa.toml"
    config.write_text('[uwb]\nmode = "tdoa"\n')
    assert main(["sim", "--config", str(config), "--seconds", "20", "--out", str(tmp_path / "out")]) == 0
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["config"]["uwb"]["mode"] == "tdoa" and summary["estimator"] == "range_mcc"
    assert summary["samples"] > 350 and not summary["diverged"]
    assert summary["final_position_error"] < 0.15
