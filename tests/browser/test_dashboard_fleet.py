"""The fleet's dashboard in headless Chromium against three vehicles' services on real zenoh (one
session per service, a view per vehicle): the picker moves the page to another vehicle, its setpoint
control flies that vehicle only, and an occlusion reaches every vehicle's UWB service."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from playwright.sync_api import Browser, expect

from tests.browser.conftest import TIME_SCALE, UI_TIMEOUT, browser_config
from tests.waiting import wait_for
from uwbquad.common.bus.zenoh_bus import ZenohBus
from uwbquad.common.config import grid_fleet
from uwbquad.dashboard.app import FleetDashboard
from uwbquad.dashboard.node import build_fleet_dashboard
from uwbquad.flight.inprocess import start_stack
from uwbquad.services.graph import link_seed

pytestmark = pytest.mark.browser


def test_the_fleet_page_picks_a_vehicle_flies_it_alone_and_occludes_for_every_vehicle(
        browser: Browser, artifacts: Path) -> None:
    cfg = grid_fleet(browser_config(), 3)
    fleet = list(cfg.fleet())
    with start_stack(cfg, time_scale=TIME_SCALE) as stack:
        views: list[ZenohBus] = []

        def make(bus: ZenohBus) -> FleetDashboard:
            views.extend(bus.view("dashboard", v, seed=link_seed(cfg.seed, k)) for k, v in enumerate(fleet[1:], 1))
            return build_fleet_dashboard([bus, *views], fleet, "127.0.0.1", 0)

        node = stack.add("dashboard", make)
        node.views.extend(views)
        dash: FleetDashboard = node.service
        context = browser.new_context(viewport={"width": 1600, "height": 900})
        try:
            page = context.new_page()
            page.goto(dash.url)
            # the scene's canvas: a plot's 0 x 0 canvas can come first in the page
            page.wait_for_selector("canvas >> visible=true", timeout=UI_TIMEOUT)
            expect(page.get_by_text(re.compile(r"3 vehicles; plots .* follow uav0"))).to_be_visible(timeout=UI_TIMEOUT)
            page.get_by_role("combobox", name="vehicle").click(timeout=UI_TIMEOUT)
            page.get_by_role("option", name="uav2").click(timeout=UI_TIMEOUT)
            expect(page.get_by_text(re.compile(r"follow uav2"))).to_be_visible(timeout=UI_TIMEOUT)
            ref = fleet[2].controller.reference
            expect(page.get_by_text(f"setpoint ({ref[0]:.2f}, {ref[1]:.2f}) m")).to_be_visible(timeout=UI_TIMEOUT)
            box = page.get_by_role("textbox", name="setpoint x (m)")
            expect(box).to_have_value(f"{ref[0]:g}", timeout=UI_TIMEOUT)
            box.fill(f"{ref[0] + 0.5:g}")
            box.press("Enter")
            page.get_by_role("button", name="Move setpoint").click(timeout=UI_TIMEOUT)
            controllers = stack.nodes["controller"].services
            wait_for(lambda: np.isclose(controllers[2].core.reference[0], ref[0] + 0.5), 10,
                     "uav2's controller to take the new setpoint")
            for k in (0, 1):
                assert np.isclose(controllers[k].core.reference[0], fleet[k].controller.reference[0])
            page.get_by_role("checkbox", name="occlude anchor 1").click(timeout=UI_TIMEOUT)
            uwbs = stack.nodes["uwb"].services
            wait_for(lambda: all(u.core.anchor_states().occluded[1] for u in uwbs), 10,
                     "every vehicle's UWB service to occlude anchor 1")
            assert dash.fleet_view.points.visible
            page.screenshot(path=str(artifacts / "dashboard-fleet.png"))
        finally:
            context.close()
