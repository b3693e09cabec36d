"""A fleet on one bus, on the deterministic transport: the configuration's vehicles and the grid
rule, each vehicle's own services and random streams, the tags' shared two-way ranging slots, and
vehicle 0 flying exactly as the same vehicle flown alone."""

from __future__ import annotations

import itertools
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from uwbquad.common.bus.sim_bus import SimLoop
from uwbquad.common.config import MIN_VEHICLE_SPACING, StackConfig, VehicleConfig, grid_fleet, load_config
from uwbquad.common.constraints import MAX_VEHICLES
from uwbquad.common.errors import ConfigError
from uwbquad.common.keys import Keys, Topic
from uwbquad.common.messages import RangeSet
from uwbquad.common.vocabulary import RangingSchedule, UwbMode
from uwbquad.flight.recorder import column
from uwbquad.flight.sim import simulate, simulate_fleet
from uwbquad.services.graph import SERVICE_NAMES, build_service, stream


def test_one_vehicle_is_the_configuration_itself() -> None:
    cfg = StackConfig()
    assert grid_fleet(cfg, 1) is cfg
    assert cfg.fleet() == (cfg,)
    assert cfg.fleet_size == 1


@pytest.mark.parametrize("n", [2, 3, 5, 10, 50, MAX_VEHICLES])
def test_the_grid_gives_distinct_setpoints_inside_the_room_a_cell_apart(n: int) -> None:
    cfg = grid_fleet(StackConfig(), n)
    fleet = cfg.fleet()
    assert [v.vehicle for v in fleet] == [f"uav{k}" for k in range(n)]
    x_min, x_max, y_min, y_max = cfg.room_box
    for points in ([v.controller.reference[:2] for v in fleet], [v.plant.initial_position[:2] for v in fleet]):
        for x, y in points:
            assert x_min <= x <= x_max and y_min <= y <= y_max
        closest = min(math.dist(a, b) for a, b in itertools.combinations(points, 2))
        assert closest >= MIN_VEHICLE_SPACING
    for v in fleet:  # each vehicle's start feeds its plant and its estimator's initial state
        assert v.estimator.initial_state[6] == v.plant.initial_position[0]
        assert v.estimator.initial_state[8] == v.plant.initial_position[1]


@pytest.mark.parametrize("n, words", [(0, "--vehicles must be in [1, 100]"), (MAX_VEHICLES + 1, "[1, 100]")])
def test_a_fleet_beyond_the_bound_is_refused(n: int, words: str) -> None:
    with pytest.raises(ConfigError, match=words.replace("[", r"\[").replace("]", r"\]")):
        grid_fleet(StackConfig(), n)


def test_a_grid_that_does_not_fit_a_small_room_is_refused() -> None:
    small = replace(StackConfig(), room=replace(StackConfig().room, x=(1.0, 4.0), y=(2.0, 5.0)))
    with pytest.raises(ConfigError, match="does not fit the room"):
        grid_fleet(small, 20)


def test_vehicles_load_from_toml_and_are_checked(tmp_path: Path) -> None:
    path = tmp_path / "fleet.toml"
    path.write_text('[[vehicles]]\nid = "alpha"\nstart = [1.0, 1.0, 1.0]\nsetpoint = [1.5, 2.0, 0.0]\n'
                    '[[vehicles]]\nid = "beta"\nstart = [4.0, 4.0, 1.0]\nsetpoint = [4.5, 5.0, 0.0]\n')
    cfg = load_config(path)
    assert [v.id for v in cfg.vehicles] == ["alpha", "beta"]
    beta = cfg.fleet()[1]
    assert (beta.vehicle, beta.plant.initial_position, beta.controller.reference) == (
        "beta", (4.0, 4.0, 1.0), (4.5, 5.0, 0.0))
    with pytest.raises(ConfigError, match="give one or the other"):
        grid_fleet(cfg, 3)
    v = VehicleConfig("a", (1.0, 1.0, 1.0), (1.0, 1.0, 0.0))
    with pytest.raises(ConfigError, match="duplicate ids"):
        replace(StackConfig(), vehicles=(v, v))
    with pytest.raises(ConfigError, match=r"vehicle far.setpoint \(20, 1\) m is outside the room"):
        replace(StackConfig(), vehicles=(VehicleConfig("far", (1.0, 1.0, 1.0), (20.0, 1.0, 0.0)),))
    with pytest.raises(ConfigError, match="vehicle id"):
        VehicleConfig("a/b", (1.0, 1.0, 1.0), (1.0, 1.0, 0.0))


def test_vehicle_0_draws_the_one_vehicle_streams_and_the_others_their_own() -> None:
    old = np.random.default_rng(np.random.SeedSequence([7, 2])).random(4)  # (seed, stream) as before fleets
    assert np.array_equal(stream(7, "uwb").random(4), old)
    assert np.array_equal(stream(7, "uwb", 0).random(4), old)
    draws = [tuple(stream(7, "uwb", k).random(4)) for k in range(5)]
    assert len(set(draws)) == 5


@pytest.fixture(scope="module")
def three() -> tuple[StackConfig, dict[str, object]]:
    cfg = grid_fleet(StackConfig(), 3)
    return cfg, simulate_fleet(cfg, 25.0)  # type: ignore[return-value]


def test_every_vehicle_of_a_fleet_flies_to_its_own_setpoint(three: tuple[StackConfig, dict]) -> None:
    cfg, results = three
    for vcfg in cfg.fleet():
        data = results[vcfg.vehicle].data
        final = np.array([column(data, "true_x")[-1], column(data, "true_y")[-1]])
        assert np.linalg.norm(final - np.array(vcfg.controller.reference[:2])) < 0.15, vcfg.vehicle
        assert column(data, "ref_x")[-1] == vcfg.controller.reference[0]


def test_vehicle_0_of_a_fleet_flies_bit_for_bit_as_it_flies_alone(three: tuple[StackConfig, dict]) -> None:
    cfg, results = three
    alone = simulate(cfg.fleet()[0], 25.0)
    assert np.array_equal(alone.data, results["uav0"].data, equal_nan=True)


def test_a_fleet_flight_repeats_bit_for_bit_and_its_vehicles_draw_different_noise(
        three: tuple[StackConfig, dict]) -> None:
    cfg, results = three
    again = simulate_fleet(cfg, 25.0)
    for v in results:
        assert np.array_equal(again[v].data, results[v].data, equal_nan=True)
    # Relative to their own setpoints, the vehicles' estimate errors differ: their noise is their own.
    errors = [column(results[v].data, "est_x") - column(results[v].data, "true_x") for v in results]
    assert not np.allclose(errors[0][:100], errors[1][:100])


@pytest.mark.parametrize("schedule", [RangingSchedule.ALL, RangingSchedule.SLOT])
def test_the_tags_share_each_ranging_period_in_fleet_order(schedule: RangingSchedule) -> None:
    """Tag k of N ranges k/N of a period (a round, or a slot) after the period starts (TDMA)."""
    base = StackConfig()
    cfg = grid_fleet(replace(base, uwb=replace(base.uwb, schedule=schedule)), 4)
    period = 1.0 / cfg.uwb.rate_hz if schedule is RangingSchedule.ALL else cfg.uwb.slot_period
    loop = SimLoop(0)
    stamps: dict[str, list[float]] = {}
    for k, vcfg in enumerate(cfg.fleet()):
        keys = Keys(vcfg.root, vcfg.vehicle)
        for name in SERVICE_NAMES:
            build_service(name, loop.bus(name, keys), vcfg, vehicle=k, fleet=4)
        listener = loop.bus("listener", keys)
        listener.subscribe(Topic.RANGES, RangeSet, lambda m, v=vcfg.vehicle: stamps.setdefault(v, []).append(m.stamp))
    loop.run_until(2.0)
    for k in range(4):
        off = (np.array(stamps[f"uav{k}"]) / period - k / 4) % 1.0
        assert len(off) > 10
        np.testing.assert_allclose(np.minimum(off, 1.0 - off), 0.0, atol=1e-9)  # on the circle of phases


def test_every_tdoa_tag_of_a_fleet_sees_the_same_anchor_clock_errors() -> None:
    base = StackConfig()
    cfg = grid_fleet(replace(base, uwb=replace(base.uwb, mode=UwbMode.TDOA, tdoa_clock_offset_std=0.1)), 3)
    loop = SimLoop(0)
    offsets = [build_service("uwb", loop.bus("uwb", Keys(v.root, v.vehicle)), v, vehicle=k, fleet=3).core.clock_offsets
               for k, v in enumerate(cfg.fleet())]
    alone = build_service("uwb", SimLoop(0).bus("uwb", Keys()), cfg.fleet()[1]).core.clock_offsets
    assert np.std(offsets[0]) > 0
    for c in (*offsets[1:], alone):
        assert np.array_equal(c, offsets[0])


def test_a_vehicle_index_outside_its_fleet_is_refused() -> None:
    loop = SimLoop(0)
    with pytest.raises(ConfigError, match="not among the fleet's 2 vehicles"):
        build_service("uwb", loop.bus("uwb", Keys()), StackConfig(), vehicle=2, fleet=2)
