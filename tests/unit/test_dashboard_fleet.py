"""The dashboard's fleet model on the deterministic transport: three vehicles' real services on one
SimLoop, the model's per-vehicle states each on that vehicle's bus. Every vehicle is shown, one is
picked for the plots and controls, and the room's commands reach every vehicle's UWB service."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pytest

from uwbquad.common.bus.base import Bus
from uwbquad.common.bus.sim_bus import SimLoop
from uwbquad.common.config import StackConfig, grid_fleet
from uwbquad.common.errors import ConfigError
from uwbquad.common.keys import Keys
from uwbquad.common.vocabulary import EstimatorKind
from uwbquad.dashboard.state import (
    EstimatorRequest,
    FleetState,
    LinkRequest,
    OcclusionRequest,
    SetpointRequest,
    vehicle_colour,
)
from uwbquad.services.graph import SERVICE_NAMES, build_service

N = 3


@dataclass
class Fleet:
    loop: SimLoop
    cfgs: list[StackConfig]
    buses: list[Bus]           # the dashboard's, one per vehicle
    services: list[dict[str, object]]
    state: FleetState

    def fly(self, seconds: float) -> None:
        self.loop.run_for(seconds)

    def send(self) -> None:
        assert self.state.drain(self.buses) == []


def start_fleet() -> Fleet:
    base = StackConfig()
    cfg = grid_fleet(replace(base, uwb=replace(base.uwb, occlusion_schedule=())), N)
    cfgs = list(cfg.fleet())
    loop = SimLoop(cfg.seed)
    services = []
    for k, vcfg in enumerate(cfgs):
        keys = Keys(vcfg.root, vcfg.vehicle)
        services.append({name: build_service(name, loop.bus(name, keys), vcfg, vehicle=k, fleet=N)
                         for name in SERVICE_NAMES})
    buses: list[Bus] = [loop.bus("dashboard", Keys(v.root, v.vehicle)) for v in cfgs]
    state = FleetState(cfgs, mission_start=0.0)
    state.attach(buses)
    return Fleet(loop, cfgs, buses, services, state)


def test_every_vehicle_is_shown_with_its_own_colour_trail_and_setpoint() -> None:
    f = start_fleet()
    for _ in range(20):
        f.fly(0.1)
        frame = f.state.fleet_frame()
    assert frame.vehicles == ("uav0", "uav1", "uav2")
    assert np.all(np.isfinite(frame.positions))
    for k, vcfg in enumerate(f.cfgs):
        truth = f.state.states[vcfg.vehicle].truth
        assert truth is not None
        np.testing.assert_array_equal(frame.positions[k], truth.position)
        np.testing.assert_array_equal(frame.setpoints[k], vcfg.controller.reference)
    assert len({tuple(c) for c in frame.colours}) == N
    # Every vehicle's trail is drawn in its colour: 19 segments each after 20 frames of a moving vehicle.
    assert frame.trails.shape == (3 * 19, 2, 3)
    for k in range(N):
        assert np.sum(np.all(frame.trail_colours[:, 0] == frame.colours[k], axis=1)) == 19


def test_the_picked_vehicle_alone_gets_the_setpoint_and_the_estimator_commands() -> None:
    f = start_fleet()
    f.fly(1.0)
    assert f.state.selected == "uav0"
    assert f.state.select("uav1") is f.state.states["uav1"]
    x, y = 3.0, 3.5
    f.state.request(SetpointRequest(x, y, 0.0))
    f.state.request(EstimatorRequest(str(EstimatorKind.KF), 3.0, "switch"))
    f.send()
    f.fly(0.5)
    refs = [np.asarray(s["controller"].core.reference)[:2] for s in f.services]  # type: ignore[attr-defined]
    np.testing.assert_allclose(refs[1], (x, y))
    for k in (0, 2):
        np.testing.assert_allclose(refs[k], f.cfgs[k].controller.reference[:2])
    kinds = [s.estimate.estimator for s in f.state.states.values()]  # type: ignore[union-attr]
    assert kinds == [str(EstimatorKind.RANGE_MCC), str(EstimatorKind.KF), str(EstimatorKind.RANGE_MCC)]
    assert f.state.states["uav1"].reference == (x, y, 0.0)  # the plots follow the picked vehicle's setpoint


def test_occlusion_and_link_commands_act_on_every_vehicle() -> None:
    f = start_fleet()
    f.fly(1.0)
    f.state.select("uav2")
    f.state.request(OcclusionRequest(3, True))
    f.state.request(LinkRequest(0.01, 0.0, 0.0))
    f.send()
    f.fly(0.5)
    for services in f.services:
        assert services["uwb"].core.anchor_states().occluded[3]  # type: ignore[attr-defined]
    for state in f.state.states.values():
        assert state.anchor_occluded[3] is True  # each vehicle's UWB service reported it back
        assert state.sent == 2


def test_picking_a_vehicle_outside_the_fleet_is_refused() -> None:
    f = start_fleet()
    with pytest.raises(ConfigError, match="'uav9' is not in the fleet"):
        f.state.select("uav9")
    assert f.state.selected == "uav0"


def test_neighbouring_vehicles_get_far_apart_colours() -> None:
    colours = np.array([vehicle_colour(k) for k in range(50)], dtype=float)
    steps = np.linalg.norm(np.diff(colours, axis=0), axis=1)
    assert steps.min() > 40
    assert len({tuple(c) for c in colours}) == 50
