"""The fleet's dashboard node: one page for every vehicle of a fleet on the deterministic transport;
the scene holds every vehicle, the picker moves the plots and controls to another vehicle."""

from __future__ import annotations

import http.client
import urllib.request
from dataclasses import replace

import numpy as np

from uwbquad.common.bus.base import Bus
from uwbquad.common.bus.sim_bus import SimLoop
from uwbquad.common.config import StackConfig, grid_fleet
from uwbquad.common.keys import Keys
from uwbquad.dashboard.app import FleetDashboard
from uwbquad.dashboard.node import build_fleet_dashboard
from uwbquad.services.graph import SERVICE_NAMES, build_service


def test_the_fleet_dashboard_serves_every_vehicle_and_the_picker_follows_another() -> None:
    base = StackConfig()
    cfg = grid_fleet(replace(base, uwb=replace(base.uwb, occlusion_schedule=())), 3)
    fleet = list(cfg.fleet())
    loop = SimLoop(cfg.seed)
    for k, vcfg in enumerate(fleet):
        keys = Keys(vcfg.root, vcfg.vehicle)
        for name in SERVICE_NAMES:
            build_service(name, loop.bus(name, keys), vcfg, vehicle=k, fleet=3)
    buses: list[Bus] = [loop.bus("dashboard", Keys(v.root, v.vehicle)) for v in fleet]
    with build_fleet_dashboard(buses, fleet, "127.0.0.1", 0) as dash:
        assert isinstance(dash, FleetDashboard)
        with urllib.request.urlopen(dash.url, timeout=30) as page:
            assert page.status == 200
        loop.run_until(2.0)
        assert dash.frames >= 1
        assert dash.fleet_view.points.visible
        assert np.asarray(dash.fleet_view.points.points).shape == (3, 3)
        assert dash.state is dash.fleet.states["uav0"]
        dash.picker.value = "uav2"
        dash._apply_pick()  # what the picker's callback queues in the bus thread
        assert dash.state is dash.fleet.states["uav2"] and dash.bus is buses[2]
        assert (dash.controls.setpoint_x.value, dash.controls.setpoint_y.value) == fleet[2].controller.reference[:2]
        assert "uav2" in dash.picker_md.content


def test_a_fleet_dashboard_behind_a_token_serves_only_requests_that_carry_it() -> None:
    from uwbquad.dashboard.gate import new_token
    from uwbquad.dashboard.node import GatedDashboard

    fleet = list(grid_fleet(StackConfig(), 2).fleet())
    loop = SimLoop(0)
    buses: list[Bus] = [loop.bus("dashboard", Keys(v.root, v.vehicle)) for v in fleet]
    token = new_token()
    with build_fleet_dashboard(buses, fleet, "127.0.0.1", 0, token=token) as dash:
        assert isinstance(dash, GatedDashboard) and isinstance(dash.dashboard, FleetDashboard)
        def status(path: str) -> int:
            conn = http.client.HTTPConnection("127.0.0.1", dash.port, timeout=30)
            try:
                conn.request("GET", path)
                return conn.getresponse().status
            finally:
                conn.close()

        assert status(f"/?token={token}") == 303  # in: the gate sets its cookie and sends the page
        assert status("/") == 401
