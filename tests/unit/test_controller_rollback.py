"""At a position loss the controller's integrator goes back past every estimate no usable
measurement backed: the longer of the estimator's position_timeout and weight_timeout, plus one period."""

from __future__ import annotations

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

LOSS = 3.0  # s: the stamp of the first estimate flagged position_lost


def estimate(t: float, state: np.ndarray, lost: bool) -> Estimate:
    return Estimate(stamp=t, estimator="mcc_kf", state=state.tolist(), covariance=np.eye(10).ravel().tolist(),
                    innovation=[0.0] * 5, nis=0.0, mcc_weight=1.0, trace_p=10.0, accepted=not lost,
                    fix_stamp=t, position_lost=lost)


@pytest.mark.parametrize(("position_timeout", "weight_timeout"), [(0.25, 1.0), (1.0, 0.25), (0.25, 0.0)])
def test_a_loss_rolls_the_integrator_back_over_the_longer_timeout_plus_one_period(
        position_timeout: float, weight_timeout: float) -> None:
    cfg = StackConfig()
    cfg = replace(cfg, estimator=replace(cfg.estimator, position_timeout=position_timeout,
                                         weight_timeout=weight_timeout))
    loop = SimLoop(cfg.seed)
    keys = Keys(cfg.root, cfg.vehicle)
    service = build_service("controller", loop.bus("controller", keys, bus_cfg=cfg.bus), cfg)
    source = loop.bus("estimator", keys, bus_cfg=cfg.bus)
    h = 1.0 / cfg.controller.rate_hz
    state = np.zeros(10)
    state[X], state[Y] = cfg.controller.reference[0] + 0.02, cfg.controller.reference[1] - 0.01
    # The same estimates through a bare controller core: its integral after each step, by stamp.
    twin = LqrController.from_config(cfg.controller, cfg.plant.vehicle)
    integral_at: dict[int, np.ndarray] = {}
    steps = round(LOSS / h)
    for k in range(steps + 1):
        lost = k == steps
        loop.schedule(k * h, source.publish, Topic.ESTIMATE, estimate(k * h, state, lost))
        if not lost:
            out = twin.step(k * h, state)
            assert not out.saturated  # so that every step integrates
            integral_at[k] = out.integral
    loop.run_until(LOSS + h / 2)
    assert "HOLDING" in service.bus.state
    window = max(position_timeout, weight_timeout) + h
    # The last estimate kept is the latest at or before (LOSS - h) - window: k = steps - 1 - window / h.
    back = steps - 1 - round(window / h)
    np.testing.assert_allclose(service.core.integral, integral_at[back], rtol=0, atol=1e-12)
    assert not np.allclose(integral_at[back], integral_at[back + 1])  # the integral moved each step
