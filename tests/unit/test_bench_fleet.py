"""bench fleet's deterministic part and its report: N vehicles publish N times one vehicle's
messages, and the report sets each goal beside the measured value."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

from uwbquad.bench.fleet import (
    GOAL_SIM_N,
    FleetResults,
    SimStep,
    SplitStep,
    ZenohStep,
    fleet_json,
    measure_sim,
    report,
)


def test_n_vehicles_publish_n_times_one_vehicles_messages() -> None:
    one, _ = measure_sim(1, 2.0)
    three, _ = measure_sim(3, 2.0)
    assert one.published > 500
    # Within 2 %: tags 1 and 2 range a third and two thirds of a period later, so a 2 s flight ends
    # before their 40th round, and their own noise decides which of their fixes are published.
    assert abs(three.published - 3 * one.published) <= 0.02 * 3 * one.published


def _zenoh(n: int, missed: int, p99: float) -> ZenohStep:
    return ZenohStep(n, 10.0, 200 * n, missed, 200 * n, 3.0, p99, p99, 200 * n,
                     {"plant": 5.0 * n, "router": 2.0}, 305.0 * n, 50.0)


def test_the_report_gives_the_largest_holding_n_and_each_goal_beside_its_measured_value() -> None:
    res = FleetResults((_zenoh(1, 0, 6.0), _zenoh(5, 0, 7.0), _zenoh(10, 0, 80.0)),
                       (SimStep(GOAL_SIM_N, 10.0, 4.0, 4.0, 1000),), "", 2, 1.0, 1.0)
    assert [s.holds for s in res.zenoh] == [True, True, False]  # p99 beyond one 50 ms period
    assert not _zenoh(5, 1, 7.0).holds  # one missed period is enough
    assert res.zenoh_largest_holding == 5
    text = report(res)
    assert "measured 5 (steps tried 1, 5, 10) -> NOT met" in text
    assert "measured 2.50x -> NOT met" in text
    data = json.loads(json.dumps(fleet_json(res)))
    assert data["zenoh_largest_holding"] == 5 and data["sim_speed_at_goal_n"] == 2.5


def test_the_deterministic_goal_is_judged_on_the_faster_flight_and_says_which() -> None:
    one = SimStep(GOAL_SIM_N, 10.0, 4.0, 4.0, 1000)  # 2.5x
    res = FleetResults((), (one,), "", 2, 1.0, 1.0, (SplitStep(GOAL_SIM_N, 2, 10.0, 2.0),), (0.8, 0.1))
    text = report(res)
    assert "measured 5.00x -> met (the faster flight: 2 processes)" in text
    assert "0.80 s the first in this process, 0.10 s later" in text
    data = json.loads(json.dumps(fleet_json(res)))
    assert (data["sim_speed_at_goal_n"], data["sim_goal_flown_on"]) == (5.0, "2 processes")
    assert data["sim_speed_at_goal_n_one_process"] == 2.5
    slower = replace(res, sim_split=(SplitStep(GOAL_SIM_N, 2, 10.0, 5.0),))
    assert "measured 2.50x -> NOT met (the faster flight: one process)" in report(slower)


def test_the_service_processes_fly_the_benchs_whole_configuration_under_the_flights_root() -> None:
    """The zenoh part's processes read service_config_file: the bench's --config, not only its root."""
    from uwbquad.bench.fleet import service_config_file
    from uwbquad.common.config import BusConfig, StackConfig, UwbConfig, load_config

    cfg = StackConfig(bus=BusConfig(bundle=False, bundle_window=0.01), uwb=UwbConfig(rate_hz=10.0),
                      estimator=replace(StackConfig().estimator, rate_hz=10.0))
    path = Path(service_config_file(cfg, "bench/fleet1x2"))
    try:
        assert load_config(path) == replace(cfg, root="bench/fleet1x2")
    finally:
        path.unlink()
