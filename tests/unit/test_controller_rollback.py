"""At a position loss the controller's integrator goes back to its value after the last estimate a
usable measurement backed: at least the estimator's position_timeout plus one period before the loss
(a KF accepts the failed fixes' zeros), at most the longer of position_timeout and weight_timeout
plus one period."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest

from uwbquad.common.bus.sim_bus import SimLoop
from uwbquad.common.config import StackConfig
from uwbquad.common.keys import Keys, Topic
from uwbquad.common.messages import Estimate
from uwbquad.common.model import X, Y
from uwbquad.services.controller.core import LqrController
from uwbquad.services.graph import build_service

STEPS = 60  # estimates before the first one flagged position_lost, one per period


def estimate(t: float, state: np.ndarray, *, lost: bool = False, accepted: bool = True,
             weight: float = 1.0) -> Estimate:
    return Estimate(stamp=t, estimator="mcc_kf", state=state.tolist(), covariance=np.eye(10).ravel().tolist(),
                    innovation=[0.0] * 5, nis=0.0, mcc_weight=weight, trace_p=10.0, accepted=accepted,
                    fix_stamp=t, position_lost=lost)


def roll_back(cfg: StackConfig, kind: Callable[[int], tuple[bool, float]], loss_at: float
              ) -> tuple[np.ndarray, dict[int, np.ndarray], float]:
    """Fly STEPS estimates (estimate k at k h, its (accepted, mcc_weight) kind(k)) then one flagged
    lost at loss_at (s) into a controller service; (its integral after the loss, the integral after each estimate k by a
    bare core fed the same estimates, h)."""
    loop = SimLoop(cfg.seed)
    keys = Keys(cfg.root, cfg.vehicle)
    service = build_service("controller", loop.bus("controller", keys, bus_cfg=cfg.bus), cfg)
    source = loop.bus("estimator", keys, bus_cfg=cfg.bus)
    h = 1.0 / cfg.controller.rate_hz
    state = np.zeros(10)
    state[X], state[Y] = cfg.controller.reference[0] + 0.02, cfg.controller.reference[1] - 0.01
    twin = LqrController.from_config(cfg.controller, cfg.plant.vehicle)
    integral_at: dict[int, np.ndarray] = {}
    for k in range(STEPS):
        accepted, weight = kind(k)
        loop.schedule(k * h, source.publish, Topic.ESTIMATE, estimate(k * h, state, accepted=accepted, weight=weight))
        out = twin.step(k * h, state)
        assert not out.saturated  # so that every step integrates
        integral_at[k] = out.integral
    loop.schedule(loss_at, source.publish, Topic.ESTIMATE, estimate(loss_at, state, lost=True, accepted=False))
    loop.run_until(loss_at + h / 2)
    assert "HOLDING" in service.bus.state
    assert not np.allclose(integral_at[STEPS - 2], integral_at[STEPS - 1])  # the integral moved each step
    return service.core.integral, integral_at, h


def timeouts(position_timeout: float, weight_timeout: float) -> StackConfig:
    cfg = StackConfig()
    return replace(cfg, estimator=replace(cfg.estimator, position_timeout=position_timeout,
                                          weight_timeout=weight_timeout))


def test_a_loss_without_anchors_goes_back_to_the_last_backed_estimate_not_the_longer_timeout() -> None:
    # Range MCC with every anchor lost: sets with no range (accepted False) until position_timeout.
    # Going back the whole weight_timeout window brought back older error (an approach's windup).
    cfg = timeouts(0.25, 1.0)
    last_backed = STEPS - 7
    h = 1.0 / cfg.controller.rate_hz
    integral, integral_at, _ = roll_back(cfg, lambda k: (k <= last_backed, 1.0), STEPS * h)
    np.testing.assert_allclose(integral, integral_at[last_backed], rtol=0, atol=1e-12)


def test_a_loss_of_weighted_out_measurements_goes_back_past_all_of_them() -> None:
    cfg = timeouts(0.25, 1.0)
    h = 1.0 / cfg.controller.rate_hz
    last_backed = STEPS - 21  # then weight_timeout of measurements weighted out (L_k below LOCKED_WEIGHT)
    integral, integral_at, _ = roll_back(cfg, lambda k: (True, 1.0 if k <= last_backed else 1e-6), STEPS * h)
    np.testing.assert_allclose(integral, integral_at[last_backed], rtol=0, atol=1e-12)


def test_a_kf_that_accepted_the_failed_fixes_zeros_goes_back_position_timeout_and_one_period() -> None:
    # Every estimate looks backed (the KF fuses the zeros with weight 1): back over position_timeout.
    cfg = timeouts(0.25, 1.0)
    h = 1.0 / cfg.controller.rate_hz
    loss_at = (STEPS + 0.5) * h  # half a period off the grid: no stamp on the window's edge
    integral, integral_at, _ = roll_back(cfg, lambda k: (True, 1.0), loss_at)
    np.testing.assert_allclose(integral, integral_at[STEPS - 6], rtol=0, atol=1e-12)


@pytest.mark.parametrize(("position_timeout", "weight_timeout"), [(0.25, 1.0), (1.0, 0.25), (0.25, 0.0)])
def test_with_nothing_backed_in_the_window_a_loss_goes_back_the_longer_timeout_plus_one_period(
        position_timeout: float, weight_timeout: float) -> None:
    cfg = timeouts(position_timeout, weight_timeout)
    h = 1.0 / cfg.controller.rate_hz
    integral, integral_at, _ = roll_back(cfg, lambda k: (True, 0.0), STEPS * h)
    window = max(position_timeout, weight_timeout) + h
    # The last estimate kept is the latest at or before (LOSS - h) - window: k = STEPS - 1 - window / h.
    back = STEPS - 1 - round(window / h)
    np.testing.assert_allclose(integral, integral_at[back], rtol=0, atol=1e-12)
