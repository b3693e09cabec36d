"""The gated KF's own process noise follows its documented rule (docs/FIDELITY.md, gated KF): the
smallest multiple c of the paper's Q on the half-decade grid whose gate false-alarm rate over clean
flights (no failed fixes, no dropouts, no NLOS) does not exceed the nominal 1 - gate_probability."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from uwbquad.common.config import GATED_PROCESS_NOISE, PAPER_PROCESS_NOISE, StackConfig
from uwbquad.common.vocabulary import EstimatorKind
from uwbquad.flight.recorder import column
from uwbquad.flight.sim import simulate

SWEEP_SEEDS = range(10000, 10005)  # the tuning seeds of docs/FIDELITY.md, apart from bench's 0..N-1


def clean_flights_false_alarm_rate(scale: float) -> float:
    """Fraction of gated-KF steps rejected over 60 s clean flights with Q = scale x the paper's Q."""
    rejected, steps = 0.0, 0
    for seed in SWEEP_SEEDS:
        cfg = StackConfig(seed=seed)
        cfg = replace(cfg, uwb=replace(cfg.uwb, fix_fail_prob=0.0, range_dropout=0.0, occlusion_schedule=()),
                      estimator=replace(cfg.estimator, kind=EstimatorKind.GATED_KF,
                                        gated_process_noise=tuple(scale * q for q in PAPER_PROCESS_NOISE)))
        accepted = column(simulate(cfg, 60.0).data, "accepted")
        rejected += float(np.sum(accepted == 0.0))
        steps += len(accepted)
    return rejected / steps


def test_the_default_is_the_paper_q_scaled_by_1e_minus_4() -> None:
    np.testing.assert_allclose(GATED_PROCESS_NOISE, [1e-4 * q for q in PAPER_PROCESS_NOISE], rtol=1e-12)


@pytest.mark.slow
def test_the_default_is_the_smallest_grid_q_whose_gate_keeps_its_nominal_false_alarm_rate() -> None:
    nominal = 1.0 - StackConfig().estimator.gate_probability
    assert clean_flights_false_alarm_rate(1e-4) <= nominal
    assert clean_flights_false_alarm_rate(3e-5) > nominal  # the next point down the grid
