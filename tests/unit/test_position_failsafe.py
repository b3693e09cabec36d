"""All anchors lost for 5 s: the estimator says the position is lost, the
controller holds level attitude and zero yaw rate, and the loop re-acquires at validated fixes."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from uwbquad.common.config import OcclusionEvent, StackConfig
from uwbquad.common.messages import Estimate, validate
from uwbquad.common.vocabulary import EstimatorKind
from uwbquad.flight.recorder import COLUMNS
from uwbquad.flight.sim import simulate
from uwbquad.services.estimator.core import EstimatorCore

LOSS, RETURN = 20.0, 25.0  # s: every anchor occluded, with nlos_dropout 1 (no range at all), then clear


def all_anchors_lost(kind: str) -> StackConfig:
    """The issue's configuration F, with the estimator `kind`."""
    cfg = StackConfig()
    ids = [a.id for a in cfg.uwb.anchors]
    schedule = tuple([OcclusionEvent(t=LOSS, anchor_id=i) for i in ids]
                     + [OcclusionEvent(t=RETURN, anchor_id=i, occluded=False) for i in ids])
    return replace(cfg, seed=0, uwb=replace(cfg.uwb, nlos_dropout=1.0, occlusion_schedule=schedule),
                   estimator=replace(cfg.estimator, kind=kind))


def column(data: np.ndarray, name: str) -> np.ndarray:
    return data[:, COLUMNS.index(name)]


def row_at(data: np.ndarray, t: float) -> np.ndarray:
    return data[int(np.argmin(np.abs(column(data, "t") - t)))]


def distance_to_setpoint(data: np.ndarray) -> np.ndarray:
    """The true horizontal position's distance to the setpoint (m), per row."""
    return np.hypot(column(data, "true_x") - column(data, "ref_x"), column(data, "true_y") - column(data, "ref_y"))


@pytest.mark.parametrize("kind", [EstimatorKind.MCC_KF, EstimatorKind.GATED_KF, EstimatorKind.KF])
def test_all_anchors_lost_for_5_s_holds_level_and_the_return_does_not_overshoot(kind: str) -> None:
    # The fix estimators come back from farther (the KF 1.9 m: it filters the zeros until the
    # timeout), so they are held to a return without overshoot: from 3 s after the anchors return,
    # never farther than then or 0.2 m. Integrating the return overshot: the KF passed the setpoint at
    # 3 s and was 0.8 m past it 2 s later (measured 0.48 m at 3 s and no farther after, MCC-KF 0.14
    # and 0.18 m, gated KF 0.09 and 0.14 m).
    result = simulate(all_anchors_lost(kind), 32.0)
    data = result.data
    t = column(data, "t")
    estimator = result.services["estimator"].core
    assert estimator.losses == 1 and not estimator.position_lost
    assert "HOLDING" not in result.services["controller"].bus.state
    assert "POSITION LOST" not in result.services["estimator"].bus.state
    # The failsafe holds u = 0 from the moment the position is lost until the fixes are validated again.
    held = (t > LOSS + estimator.cfg.position_timeout + 0.1) & (t < RETURN)
    assert held.sum() > 80
    for channel in ("u_phi", "u_theta", "u_psidot"):
        assert np.all(column(data, channel)[held] == 0.0)
    off = distance_to_setpoint(data)
    at_3_s = off[int(np.argmin(np.abs(t - (RETURN + 3.0))))]
    assert np.max(off[t >= RETURN + 3.0]) <= max(at_3_s, 0.2)
    if kind == EstimatorKind.GATED_KF:
        assert at_3_s < 0.1


@pytest.mark.parametrize("kind", [EstimatorKind.MCC_KF, EstimatorKind.GATED_KF])
def test_a_robust_filter_ends_the_5_s_loss_within_half_a_metre_of_where_it_began(kind: str) -> None:
    # The KF is not held to this: it filters the failed fixes' zeros until the timeout (the paper's
    # finding), and the tilt it commands meanwhile leaves a velocity that level flight keeps.
    data = simulate(all_anchors_lost(kind), 26.0).data
    start, end = row_at(data, LOSS), row_at(data, RETURN)
    x, y = COLUMNS.index("true_x"), COLUMNS.index("true_y")
    assert np.hypot(end[x] - start[x], end[y] - start[y]) < 0.5


def test_failed_fixes_past_the_timeout_lose_the_position_and_only_a_validated_fix_takes_it_back() -> None:
    cfg = replace(StackConfig().estimator, kind=EstimatorKind.MCC_KF)  # the fix estimators' core
    core = EstimatorCore(cfg)
    h, u, here = core.period, np.zeros(3), np.array([0.0, 0.0, 0.0, 2.0, 4.0])
    zeros = np.zeros(5)
    k = 0
    for _ in range(20):  # two agreeing real fixes start it; the rest track
        core.step(k * h, u, here)
        k += 1
    lost_at = None
    for _ in range(10):
        out = core.step(k * h, u, zeros, failed=True)
        assert out is not None
        if out.position_lost and lost_at is None:
            lost_at = k * h
        k += 1
    assert lost_at is not None and lost_at - (19 * h) > cfg.position_timeout - 1e-9
    assert core.position_lost and np.hypot(*(core.state[[6, 8]] - [2.0, 4.0])) < 0.05  # the zeros left no trace
    # A real fix alone does not re-acquire; one agreeing with it does, at the fix.
    first = core.step(k * h, u, np.array([0.0, 0.0, 0.0, 2.5, 4.5]))
    assert first is not None and first.position_lost
    again = core.step((k + 1) * h, u, np.array([0.0, 0.0, 0.0, 2.5, 4.5]))
    assert again is not None and not again.position_lost and again.initialised
    assert core.state[6] == 2.5 and core.state[8] == 4.5


def test_a_zero_timeout_turns_the_failsafe_off() -> None:
    core = EstimatorCore(replace(StackConfig().estimator, position_timeout=0.0, kind="kf"))
    h, u = core.period, np.zeros(3)
    for k in range(2):
        core.step(k * h, u, np.array([0.0, 0.0, 0.0, 2.0, 4.0]))
    for k in range(2, 200):
        out = core.step(k * h, u, np.zeros(5), failed=True)
        assert out is not None and not out.position_lost


def test_the_estimate_carries_the_failsafe_on_the_wire() -> None:
    msg = Estimate(stamp=1.0, estimator="kf", state=[0.0] * 10, covariance=[0.0] * 100, innovation=[0.0] * 5,
                   nis=0.0, mcc_weight=0.0, trace_p=0.0, accepted=False, fix_stamp=1.0, position_lost=True)
    assert validate(msg).position_lost is True


def test_with_the_failsafe_off_the_inputs_kept_for_a_lost_position_stay_bounded() -> None:
    core = EstimatorCore(replace(StackConfig().estimator, position_timeout=0.0, weight_timeout=0.0, kind="kf"))
    h, u = core.period, np.zeros(3)
    for k in range(2):
        core.step(k * h, u, np.array([0.0, 0.0, 0.0, 2.0, 4.0]))
    for k in range(2, 2000):
        core.step(k * h, u, np.zeros(5), failed=True)
    assert len(core._since_usable) <= core.max_coast_steps


def test_the_range_estimator_loses_the_position_without_anchors_and_takes_it_back_at_a_validated_fix() -> None:
    # The stack's own estimator (range_mcc): with no range behind its sets it says the position is
    # lost, the controller holds level, and only a validated fix re-initialises it. The goals:
    # the loss ends within 0.5 m of where it began plus the drift of level flight, and the vehicle is
    # back within 0.1 m of the setpoint 3 s after the anchors return (measured 0.06 m; 0.17 m while
    # the controller integrated the return).
    result = simulate(all_anchors_lost(EstimatorKind.RANGE_MCC), RETURN + 3.5)
    data = result.data
    t = column(data, "t")
    service = result.services["estimator"]
    core = service.range_core
    assert core.losses == 1 and not core.position_lost and core.relocks == 1
    assert "POSITION LOST" not in service.bus.state and "HOLDING" not in result.services["controller"].bus.state
    held = (t > LOSS + service.core.cfg.position_timeout + 0.1) & (t < RETURN)
    assert held.sum() > 80
    for channel in ("u_phi", "u_theta", "u_psidot"):
        assert np.all(column(data, channel)[held] == 0.0)
    # Where the loss began plus the drift of level flight (the speed at its start for 5 s).
    x, y = COLUMNS.index("true_x"), COLUMNS.index("true_y")
    start, before, end = row_at(data, LOSS), row_at(data, LOSS - 0.1), row_at(data, RETURN)
    drift = np.hypot(start[x] - before[x], start[y] - before[y]) / 0.1 * (RETURN - LOSS)
    assert np.hypot(end[x] - start[x], end[y] - start[y]) < 0.5 + drift
    assert distance_to_setpoint(row_at(data, RETURN + 3.0)[None, :])[0] < 0.1


def test_the_recovery_settings_are_checked_and_the_integrator_restores_only_three_finite_numbers() -> None:
    from uwbquad.common.config import ControllerConfig
    from uwbquad.common.errors import ConfigError
    from uwbquad.services.controller.core import LqrController

    with pytest.raises(ConfigError, match=r"controller\.recovery_error"):
        ControllerConfig(recovery_error=0.0)
    with pytest.raises(ConfigError, match=r"controller\.recovery_time"):
        ControllerConfig(recovery_time=-1.0)
    core = LqrController.from_config(ControllerConfig())
    core.restore_integral(np.array([1.0, -2.0, 0.5]))
    assert core.integral.tolist() == [1.0, -2.0, 0.5]
    for bad in (np.zeros(2), np.array([0.0, np.nan, 0.0])):
        with pytest.raises(ConfigError, match="controller integral"):
            core.restore_integral(bad)
