"""The Bus contract on the deterministic transport: call_soon, liveliness, time_scale, the mission
clock, close and the context manager; and the services that keep their schedules in mission time."""

from __future__ import annotations

import threading
from dataclasses import replace

import numpy as np
import pytest

from uwbquad.common.bus.base import Bus
from uwbquad.common.bus.sim_bus import SimBus, SimLoop
from uwbquad.common.bus.zenoh_bus import ZenohBus
from uwbquad.common.config import OcclusionEvent, StackConfig
from uwbquad.common.errors import ConfigError
from uwbquad.common.keys import Keys, Topic
from uwbquad.common.messages import RangeSet, TruthState, UwbFix
from uwbquad.services.graph import build_service

KEYS = Keys("test", "uav0")


def fix(stamp: float) -> UwbFix:
    return UwbFix(stamp=stamp, position=[0.0, 0.0, 0.0], n_used=0, residual_rms=0.0, filtered=False)


def test_both_transports_implement_the_whole_bus_interface() -> None:
    assert not SimBus.__abstractmethods__
    assert not ZenohBus.__abstractmethods__
    members = ("now", "publish", "subscribe", "every", "drop_counts", "call_soon", "watch_liveliness",
               "time_scale", "mission_start", "mission_time", "mission_tick", "close", "__enter__", "__exit__")
    for name in members:
        assert hasattr(Bus, name), name


# call_soon

def test_call_soon_from_another_thread_runs_in_the_loop_thread_at_the_current_simulated_time() -> None:
    loop = SimLoop(0)
    bus = loop.bus("dashboard", KEYS)
    ran: list[tuple[str, float]] = []
    posted = threading.Event()

    def post() -> None:
        bus.call_soon(lambda: ran.append((threading.current_thread().name, bus.now())))
        posted.set()

    loop.run_until(1.5)
    poster = threading.Thread(target=post, name="viser-like")
    poster.start()
    poster.join()
    assert posted.is_set() and ran == []  # nothing runs outside the loop's thread
    loop.run_until(3.0)
    assert ran == [(threading.current_thread().name, 1.5)]


def test_call_soon_inside_a_callback_runs_after_it_at_the_same_time_before_later_events() -> None:
    loop = SimLoop(0)
    bus = loop.bus("dashboard", KEYS)
    order: list[str] = []

    def tick(now: float) -> None:
        order.append(f"tick {now:g}")
        bus.call_soon(lambda: order.append(f"soon {bus.now():g}"))

    bus.every(1.0, tick, start=1.0)
    loop.run_until(2.5)
    assert order == ["tick 1", "soon 1", "tick 2", "soon 2"]


def test_a_failing_call_soon_is_counted_and_a_closed_bus_runs_none() -> None:
    loop = SimLoop(0)
    bus = loop.bus("dashboard", KEYS)
    bus.call_soon(lambda: None.missing)  # type: ignore[attr-defined]
    loop.run_until(0.0)
    assert bus.drop_counts() == {"call_soon/callback_error": 1}
    ran: list[int] = []
    bus.call_soon(lambda: ran.append(1))
    bus.close()
    loop.run_until(1.0)
    assert ran == []


# Liveliness

def test_liveliness_reports_the_nodes_of_the_vehicle_then_each_one_built_and_closed() -> None:
    loop = SimLoop(0)
    uwb = loop.bus("uwb", KEYS)
    loop.bus("uwb", Keys("test", "uav1"))  # another vehicle: never reported
    dash = loop.bus("dashboard", KEYS)
    seen: list[tuple[str, bool]] = []
    dash.watch_liveliness(lambda name, alive: seen.append((name, alive)))
    assert seen == []  # reported in the loop's thread, as events
    loop.run_until(1.0)
    assert sorted(seen) == [("dashboard", True), ("uwb", True)]
    seen.clear()
    est = loop.bus("estimator", KEYS)
    loop.run_until(2.0)
    uwb.close()
    est.close()
    loop.run_until(3.0)
    assert seen == [("estimator", True), ("uwb", False), ("estimator", False)]


def test_a_node_name_stays_alive_while_one_of_its_buses_is_open() -> None:
    loop = SimLoop(0)
    dash = loop.bus("dashboard", KEYS)
    first, second = loop.bus("uwb", KEYS), loop.bus("uwb", KEYS)
    seen: list[tuple[str, bool]] = []
    dash.watch_liveliness(lambda name, alive: seen.append((name, alive)) if name == "uwb" else None)
    first.close()
    loop.run_until(1.0)
    assert seen == [("uwb", True)]
    second.close()
    loop.run_until(2.0)
    assert seen == [("uwb", True), ("uwb", False)]


# Time

def test_sim_bus_reports_the_loops_time_scale_and_mission_clock() -> None:
    loop = SimLoop(0, mission_start=10.0, time_scale=4.0)
    bus = loop.bus("uwb", KEYS)
    assert (bus.time_scale, bus.mission_start) == (4.0, 10.0)
    loop.run_until(12.5)
    assert bus.mission_time() == 2.5
    assert bus.mission_time(10.25) == 0.25
    assert SimLoop(0).bus("uwb", KEYS).time_scale == 1.0


@pytest.mark.parametrize(("now", "expected"), [(0.0, 10.5), (9.9, 10.5), (10.0, 10.5), (12.2, 12.5),
                                               (12.5, 13.0)])
def test_mission_tick_is_the_next_whole_period_of_mission_time(now: float, expected: float) -> None:
    loop = SimLoop(0, mission_start=10.0)
    bus = loop.bus("uwb", KEYS)
    loop.run_until(now)
    assert bus.mission_tick(0.5) == pytest.approx(expected, abs=1e-12)


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_a_mission_start_that_is_not_a_finite_time_is_refused(bad: float) -> None:
    with pytest.raises(ConfigError, match="mission_start"):
        SimLoop(0, mission_start=bad)


def test_the_context_manager_closes_the_bus() -> None:
    loop = SimLoop(0)
    with loop.bus("uwb", KEYS) as bus:
        bus.every(1.0, lambda now: bus.publish(Topic.FIX, fix(now)))
    loop.run_until(5.0)
    assert bus.drop_counts() == {}  # closed: its timer never fired
    bus.publish(Topic.FIX, fix(5.0))
    assert bus.drop_counts() == {"uwb/fix/bus_closed": 1}


# Services in mission time

def truth(stamp: float) -> TruthState:
    return TruthState(stamp=stamp, position=[2.0, 4.0, 1.0], velocity=[0.0, 0.0, 0.0],
                      attitude=[0.0, 0.0, 0.0], rates=[0.0, 0.0, 0.0])


def test_a_restarted_uwb_service_keeps_the_missions_occlusion_schedule() -> None:
    base = StackConfig()
    cfg = replace(base, uwb=replace(base.uwb, occluded=(), occlusion_schedule=(OcclusionEvent(2.0, 3),)))
    loop = SimLoop(0, mission_start=1.0)
    plant = loop.bus("plant", KEYS)
    plant.every(0.05, lambda now: plant.publish(Topic.TRUTH, truth(now)), start=0.0)
    rounds: list[tuple[int, float, bool]] = []  # (boot, stamp, anchor 3 occluded)

    def on_ranges(m: RangeSet) -> None:
        rounds.append((m.boot, m.stamp, m.nlos[m.anchor_ids.index(3)]))

    loop.bus("estimator", KEYS).subscribe(Topic.RANGES, RangeSet, on_ranges)
    first = loop.bus("uwb", KEYS)
    build_service("uwb", first, cfg)
    loop.run_until(3.2)  # mission time 2.2: the schedule has occluded anchor 3
    assert rounds[-1][2] and not rounds[0][2]
    first.close()
    restarted = loop.bus("uwb", KEYS)
    build_service("uwb", restarted, cfg)
    loop.run_until(3.5)
    after = [r for r in rounds if r[0] == restarted.boot]
    assert after and all(occluded for _, _, occluded in after)
    # Its rounds fall on the mission's grid (whole UWB periods of mission time), like the first one's.
    period = 1.0 / cfg.uwb.rate_hz
    for _, stamp, _ in rounds:
        k = (stamp - 1.0) / period
        assert k == pytest.approx(round(k), abs=1e-9)


def test_a_plant_built_before_the_mission_starts_at_rest_at_the_mission_start() -> None:
    cfg = StackConfig()
    loop = SimLoop(0, mission_start=2.0)
    plant = build_service("plant", loop.bus("plant", KEYS), cfg)
    stamps: list[float] = []
    loop.bus("estimator", KEYS).subscribe(Topic.TRUTH, TruthState, lambda m: stamps.append(m.stamp))
    loop.run_until(1.9)
    assert stamps == []  # nothing before the mission
    loop.run_until(2.0 + 2.5 / cfg.plant.rate_hz)
    period = 1.0 / cfg.plant.rate_hz
    assert stamps == pytest.approx([2.0 + period, 2.0 + 2 * period])
    assert not plant.core.failsafe  # the command timeout counts from the mission start
    assert np.allclose(plant.core.truth().position, cfg.plant.initial_position, atol=0.05)
