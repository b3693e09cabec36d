"""The dashboard node: built on a bus like a service, it serves the page, draws its model from the bus
timers and stops serving when closed. (What a person does on the page: tests/browser/.)"""

from __future__ import annotations

import urllib.error
import urllib.request
from dataclasses import replace

import pytest

from uwbquad.common.bus.sim_bus import SimLoop
from uwbquad.common.config import StackConfig
from uwbquad.common.keys import Keys
from uwbquad.dashboard.app import Dashboard
from uwbquad.dashboard.node import build_dashboard
from uwbquad.services.graph import SERVICE_NAMES, build_service


def test_the_dashboard_node_serves_the_page_draws_the_flight_and_stops_with_its_context() -> None:
    cfg = StackConfig()
    cfg = replace(cfg, uwb=replace(cfg.uwb, occlusion_schedule=()))
    keys = Keys(cfg.root, cfg.vehicle)
    loop = SimLoop(cfg.seed)
    for name in SERVICE_NAMES:
        build_service(name, loop.bus(name, keys, bus_cfg=cfg.bus), cfg)
    with build_dashboard(loop.bus("dashboard", keys, bus_cfg=cfg.bus), cfg, "127.0.0.1", 0) as dash:
        assert isinstance(dash, Dashboard)
        with urllib.request.urlopen(dash.url, timeout=30) as page:
            assert page.status == 200 and b"<html" in page.read().lower()
        loop.run_until(2.0)
        assert dash.frames >= 1 and dash.state.truth is not None
        # The first scene tick draws the panels from the model: the header counts mission time, from
        # this bus's start (its first tick is at 1 / 25 s).
        assert dash.status_md.content.startswith("**mission time** 0.0 s")
    with pytest.raises(urllib.error.URLError):
        urllib.request.urlopen(dash.url, timeout=5)
