"""Browser-test fixtures: the four services and the dashboard on real zenoh in this process (a router on
a free 127.0.0.1 port, multicast off, one ZenohBus per service spinning in its own thread, a key root
of its own per test), a recorder on its own bus, and headless Chromium (Debian's, driven by playwright;
never `playwright install`)."""

from __future__ import annotations

import re
import threading
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import pytest
from playwright.sync_api import Browser, Locator, Page, expect, sync_playwright

from uwbquad.common.bus.base import Bus
from uwbquad.common.config import StackConfig
from uwbquad.common.keys import Topic
from uwbquad.common.messages import (
    AnchorCommand,
    AnchorLayout,
    Estimate,
    EstimatorCommand,
    LinkCommand,
    RangeSet,
    ServiceHealth,
    Setpoint,
    TruthState,
)
from uwbquad.common.vocabulary import EstimatorKind
from uwbquad.dashboard.app import Dashboard
from uwbquad.dashboard.node import build_dashboard
from uwbquad.flight.inprocess import InProcessStack, start_stack
from uwbquad.services.graph import SERVICE_NAMES

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
TIME_SCALE = 4.0  # bus time runs 4x the wall clock
ARTIFACTS = Path(__file__).resolve().parents[2] / "artifacts"
# ms a page action may take: software WebGL keeps the page's main thread busy, and the machine is
# shared with the stack (and with other test runs).
UI_TIMEOUT = 60_000


class Recorder:
    """The latest message of each kind the tests look at, and every command seen; bus thread."""

    def __init__(self, bus: Bus) -> None:
        self.lock = threading.Lock()
        self.truth: TruthState | None = None
        self.estimate: Estimate | None = None
        self.ranges: RangeSet | None = None
        self.layout: AnchorLayout | None = None
        self.health: dict[str, ServiceHealth] = {}
        self.link_cmds: list[LinkCommand] = []
        self.estimator_cmds: list[EstimatorCommand] = []
        self.setpoints: list[Setpoint] = []
        self.anchor_cmds: list[AnchorCommand] = []
        bus.subscribe(Topic.TRUTH, TruthState, self._set("truth"))
        bus.subscribe(Topic.ESTIMATE, Estimate, self._set("estimate"))
        bus.subscribe(Topic.RANGES, RangeSet, self._set("ranges"))
        bus.subscribe(Topic.ANCHORS, AnchorLayout, self._set("layout"))
        bus.subscribe(Topic.HEALTH, ServiceHealth, self._on_health, service="*")
        bus.subscribe(Topic.LINK_CMD, LinkCommand, self._add(self.link_cmds))
        bus.subscribe(Topic.ESTIMATOR_CMD, EstimatorCommand, self._add(self.estimator_cmds))
        bus.subscribe(Topic.SETPOINT, Setpoint, self._add(self.setpoints))
        bus.subscribe(Topic.ANCHOR_CMD, AnchorCommand, self._add(self.anchor_cmds))

    def _set(self, name: str) -> Callable[[object], None]:
        def store(msg: object) -> None:
            with self.lock:
                setattr(self, name, msg)
        return store

    def _add(self, into: list) -> Callable[[object], None]:  # type: ignore[type-arg]
        def store(msg: object) -> None:
            with self.lock:
                into.append(msg)
        return store

    def _on_health(self, msg: ServiceHealth) -> None:
        with self.lock:
            self.health[msg.service] = msg


def service_row(page: Page, name: str) -> Locator:
    """The row of service `name` in the page's services table, if it reads alive."""
    return page.get_by_role("row", name=re.compile(rf"^{name} alive\b"))


@dataclass
class LiveDashboard:
    cfg: StackConfig
    stack: InProcessStack
    dashboard: Dashboard
    recorder: Recorder
    page: Page
    requests: list[str]


def browser_config() -> StackConfig:
    """The default stack under a key root of its own, without the scheduled occlusion of anchor 2 at
    27 s (the tests occlude anchors themselves and must not see one they did not ask for)."""
    cfg = StackConfig()
    # The paper's MCC-KF, as these tests were written for (the stack's default is range_mcc).
    return replace(cfg, root=f"test/browser/{uuid.uuid4().hex[:12]}", uwb=replace(cfg.uwb, occlusion_schedule=()),
                   estimator=replace(cfg.estimator, kind=EstimatorKind.MCC_KF))


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is not installed (apt-get install chromium)")
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture
def live(browser: Browser) -> Iterator[LiveDashboard]:
    """Stack + dashboard on a free HTTP port + recorder + a page (fresh browser context) on it, once
    the page has its scene canvas, lists the four services alive and shows estimates."""
    cfg = browser_config()
    with start_stack(cfg, time_scale=TIME_SCALE) as stack:
        recorder = stack.add("recorder", Recorder).service
        node = stack.add("dashboard", lambda bus: build_dashboard(bus, cfg, "127.0.0.1", 0))
        dash: Dashboard = node.service
        context = browser.new_context(viewport={"width": 1600, "height": 900})
        requests: list[str] = []
        try:
            page = context.new_page()
            page.on("request", lambda r: requests.append(r.url))
            page.goto(dash.url)
            # the scene's canvas: a plot's 0 x 0 canvas can come first in the page
            page.wait_for_selector("canvas >> visible=true", timeout=UI_TIMEOUT)
            for name in SERVICE_NAMES:
                expect(service_row(page, name)).to_be_visible(timeout=UI_TIMEOUT)
            expect(page.get_by_text(f"estimator {cfg.estimator.kind}")).to_be_visible(timeout=UI_TIMEOUT)
            yield LiveDashboard(cfg, stack, dash, recorder, page, requests)
        finally:
            context.close()
            stack.remove("dashboard")
            dash.close()


@pytest.fixture
def artifacts() -> Path:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    return ARTIFACTS
