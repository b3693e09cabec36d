"""The dashboard in headless Chromium against the four services on real zenoh: what it shows, and that
each control reaches the service that owns it."""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest
from playwright.sync_api import Page, expect

from tests.browser.conftest import UI_TIMEOUT, LiveDashboard, service_row
from tests.waiting import wait_for
from uwbquad.common.keys import Topic
from uwbquad.services.graph import SERVICE_NAMES

pytestmark = pytest.mark.browser


def _number(page: Page, label: str, value: float) -> None:
    """Type `value` into viser's number input `label` (a textbox named by its <label>)."""
    box = page.get_by_role("textbox", name=label)
    box.fill(f"{value:g}")
    box.press("Enter")
    expect(box).to_have_value(f"{value:g}", timeout=UI_TIMEOUT)


def test_the_page_renders_the_scene_lists_the_live_services_and_loads_nothing_from_outside(
        live: LiveDashboard, artifacts: Path) -> None:
    page = live.page
    for name in SERVICE_NAMES:
        expect(service_row(page, name)).to_be_visible()
    # Estimates reach the page: the status line names the estimator the service runs, and its clock
    # is mission time (seconds since the mission started, not a Unix stamp of ten digits).
    expect(page.get_by_text(f"estimator {live.cfg.estimator.kind}")).to_be_visible()
    expect(page.get_by_text(re.compile(r"mission time \d{1,5}\.\d s"))).to_be_visible()
    # The page says what the gated KF's gate is and what it has done.
    expect(page.get_by_text(re.compile(r"The gated KF is the KF with a gate"))).to_be_visible()
    for i in range(len(live.cfg.uwb.anchors)):
        expect(page.get_by_role("checkbox", name=f"occlude anchor {i}")).to_be_visible()
    assert live.dashboard.frames > 0
    page.screenshot(path=str(artifacts / "dashboard.png"))
    origin = live.dashboard.url.rstrip("/")
    outside = [u for u in live.requests if not (u.startswith(origin) or u.startswith(("data:", "blob:")))]
    assert outside == [], outside


def test_occluding_an_anchor_on_the_page_makes_the_uwb_service_range_it_as_nlos(live: LiveDashboard) -> None:
    rec = live.recorder
    anchor = 1

    def nlos_since(stamp: float) -> bool:
        r = rec.ranges
        return r is not None and r.stamp >= stamp and r.nlos[r.anchor_ids.index(anchor)]

    wait_for(lambda: rec.ranges is not None and not rec.ranges.nlos[rec.ranges.anchor_ids.index(anchor)], 20,
             f"line-of-sight ranges from anchor {anchor}")
    live.page.get_by_role("checkbox", name=f"occlude anchor {anchor}").click(timeout=UI_TIMEOUT)
    wait_for(lambda: any(c.anchor_id == anchor and c.occluded for c in rec.anchor_cmds), 20,
             f"the dashboard's command occluding anchor {anchor}")
    sent = next(c for c in rec.anchor_cmds if c.anchor_id == anchor and c.occluded)
    # A partial command: the anchor keeps the NLOS settings the UWB service holds for it.
    assert (sent.nlos_bias, sent.nlos_spread, sent.nlos_dropout, sent.heavy_tail) == (None, None, None, None)
    wait_for(lambda: nlos_since(sent.stamp), 20, f"the UWB service to range anchor {anchor} as NLOS")

    def layout_occluded() -> bool:
        lay = rec.layout
        return lay is not None and lay.occluded[lay.anchor_ids.index(anchor)]

    wait_for(layout_occluded, 20, f"the anchor layout to report anchor {anchor} occluded")
    lay = rec.layout
    assert lay is not None
    i = lay.anchor_ids.index(anchor)
    assert (lay.nlos_bias[i], lay.nlos_spread[i], lay.nlos_dropout[i], lay.heavy_tail[i]) == (
        live.cfg.uwb.nlos_bias, live.cfg.uwb.nlos_spread, live.cfg.uwb.nlos_dropout, live.cfg.uwb.nlos_heavy_tail)
    # The page shows it, from the layout the UWB service publishes.
    expect(live.page.get_by_text(re.compile(rf"anchors occluded\s*{anchor}\b"))).to_be_visible(timeout=UI_TIMEOUT)
    expect(live.page.get_by_role("checkbox", name=f"occlude anchor {anchor}")).to_be_checked()


def test_switching_the_estimator_on_the_page_changes_what_the_estimator_reports(live: LiveDashboard) -> None:
    rec = live.recorder
    wait_for(lambda: rec.estimate is not None and rec.estimate.estimator == "mcc_kf", 20, "MCC-KF estimates")
    page = live.page
    page.get_by_role("combobox", name="estimator").click(timeout=UI_TIMEOUT)
    page.get_by_role("option", name="gated KF").click(timeout=UI_TIMEOUT)
    wait_for(lambda: rec.estimate is not None and rec.estimate.estimator == "gated_kf", 20,
             "the estimator service to report gated_kf")

    def health_names_gated_kf() -> bool:
        h = rec.health.get("estimator")
        return h is not None and h.state.startswith("gated_kf")

    wait_for(health_names_gated_kf, 20, "the estimator's health to name gated_kf")
    expect(page.get_by_text("estimator gated_kf")).to_be_visible(timeout=UI_TIMEOUT)


def test_a_setpoint_entered_on_the_page_moves_the_true_position_there(live: LiveDashboard) -> None:
    rec = live.recorder
    target = (3.5, 2.5)
    page = live.page
    _number(page, "setpoint x (m)", target[0])
    _number(page, "setpoint y (m)", target[1])
    _number(page, "setpoint psi (rad)", 0.0)
    page.get_by_role("button", name="Move setpoint").click(timeout=UI_TIMEOUT)
    wait_for(lambda: any(s.reference[:2] == list(target) for s in rec.setpoints), 20, "the setpoint on the bus")

    def distance() -> float:
        t = rec.truth
        return math.inf if t is None else math.hypot(t.position[0] - target[0], t.position[1] - target[1])

    wait_for(lambda: distance() < 0.3, 90, f"the true position to come within 0.3 m of {target}")


def test_impossible_commands_are_refused_on_the_page_and_never_published(live: LiveDashboard,
                                                                         artifacts: Path) -> None:
    page = live.page
    rec = live.recorder
    _number(page, "link delay (s)", -0.05)
    page.get_by_role("button", name="Apply link").click(timeout=UI_TIMEOUT)
    expect(page.get_by_text(re.compile(r"Refused: link delay must be in \[0, 5\] s"))).to_be_visible(timeout=UI_TIMEOUT)

    bounds = live.dashboard.bounds
    _number(page, "setpoint x (m)", bounds.x_max + 1.0)
    page.get_by_role("button", name="Move setpoint").click(timeout=UI_TIMEOUT)
    expect(page.get_by_text(re.compile(r"Refused: setpoint x = .* is outside the room"))).to_be_visible(
        timeout=UI_TIMEOUT)

    _number(page, "MCC sigma", 0.0)
    page.get_by_role("button", name="Apply sigma").click(timeout=UI_TIMEOUT)
    expect(page.get_by_text(re.compile(r"Refused: estimator sigma must be in \[1e-06, 1e\+12\]"))).to_be_visible(
        timeout=UI_TIMEOUT)
    page.screenshot(path=str(artifacts / "dashboard-refused.png"))

    # A valid link command afterwards: the dashboard publishes in order from one thread on one zenoh
    # session, so once this one has arrived, anything sent before it would have arrived too.
    _number(page, "link delay (s)", 0.02)
    page.get_by_role("button", name="Apply link").click(timeout=UI_TIMEOUT)
    wait_for(lambda: len(rec.link_cmds) > 0, 20, "the valid link command on the bus")
    assert [(c.service, c.topic, c.delay) for c in rec.link_cmds] == [("estimator", Topic.FIX.value, 0.02)]
    assert rec.setpoints == [] and rec.estimator_cmds == []
