"""The stack in TDoA mode (uwb.mode "tdoa") on real zenoh sessions in one process: the UWB service's
TdoaSets reach the range estimator, which flies the hover."""

from __future__ import annotations

from dataclasses import replace

import pytest

from tests.stack.conftest import Probe, horizontal_error, unique_config
from tests.waiting import wait_for
from uwbquad.common.vocabulary import UwbMode
from uwbquad.flight.inprocess import start_stack

pytestmark = pytest.mark.slow

TIME_SCALE = 2.0  # 120 TdoaSets per bus second: at 2x the wall clock, 240 a second


def test_tdoa_stack_on_zenoh_settles_near_the_setpoint_with_range_mcc() -> None:
    base = unique_config()
    cfg = replace(base, uwb=replace(base.uwb, mode=UwbMode.TDOA, occlusion_schedule=()))
    ref = cfg.controller.reference
    with start_stack(cfg, time_scale=TIME_SCALE) as stack:
        probe = stack.add("probe", Probe).service
        wait_for(lambda: probe.truth is not None, 10, "the plant's first truth message")
        settled_since: list[float] = []

        def settled() -> bool:
            t = probe.truth
            if t is None or horizontal_error(probe, ref[:2]) > 0.15:
                settled_since.clear()
                return False
            if not settled_since:
                settled_since.append(t.stamp)
            return t.stamp - settled_since[0] >= 5.0

        wait_for(settled, 90, "the true position to settle within 0.15 m of (2, 4) in TDoA mode")
        assert probe.estimate is not None and probe.estimate.estimator == "range_mcc"
