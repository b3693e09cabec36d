"""The uwbquad web dashboard (viser): a thin view over its state model (dashboard/state.py). The model
subscribes to everything, keeps what the page shows and turns a person's requests into commands; this
module only draws the model and hands it what people ask for. No estimation, UWB or control logic.

Threads: bus callbacks (in the bus thread) only update the model. Bus timers, also in the bus thread,
push the scene at SCENE_HZ inside `server.atomic()`, the plots at PLOT_HZ and the tables at PANEL_HZ,
always from the newest state, so the page never falls behind a fast stack: it skips, it does not
queue. viser runs GUI callbacks on its own threads; they only read the widgets and queue a request
in the model, drained in the bus thread (woken by bus.call_soon), so every publish and
every check of a command happens in the bus thread. Impossible values are refused there, shown under
"Messages" and as a notification on the page that sent them; nothing is published for them.

Times on the page are mission time: seconds since the mission start (`bus.mission_start`).
Quaternions are (w, x, y, z) (viser's order); see dashboard/scene.py for frames.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from typing import Any, Literal

import numpy as np
import viser

from uwbquad.common.bus.base import Bus
from uwbquad.common.config import StackConfig
from uwbquad.common.errors import ConfigError
from uwbquad.dashboard import commands
from uwbquad.dashboard.panels import (
    LABEL_KINDS,
    Controls,
    Plots,
    add_occlude_checkbox,
    build_controls,
    gate_note,
    services_table,
)
from uwbquad.dashboard.scene import FleetView, RoomBounds, SceneView
from uwbquad.dashboard.state import (
    DashboardState,
    EstimatorRequest,
    FleetState,
    LayoutUpdate,
    LinkRequest,
    NlosRequest,
    OcclusionRequest,
    Refusal,
    Request,
    SetpointRequest,
    anchor_widget,
)

log = logging.getLogger(__name__)

SCENE_HZ = 25.0      # scene pushes per wall second
PLOT_HZ = 10.0       # plot pushes per wall second
PANEL_HZ = 2.0       # services table and status per wall second


class Dashboard:
    """The dashboard of one vehicle on `bus`; serves http://host:port/ (port 0: any free port).

    `time_scale` (bus seconds per wall second) sets the timer periods in bus time so the page
    updates at SCENE_HZ of wall time; default: the bus's own `time_scale`. Times on the page count
    from `bus.mission_start`.
    """

    def __init__(self, bus: Bus, cfg: StackConfig, *, host: str = "127.0.0.1", port: int = 8080,
                 time_scale: float | None = None) -> None:
        self.bus = bus
        self.cfg = cfg
        scale = time_scale if time_scale is not None else bus.time_scale
        if not math.isfinite(scale) or scale <= 0:
            raise ConfigError(f"dashboard time_scale must be a positive number, got {scale!r}")
        self.time_scale = scale
        self._closed = False
        self.state = DashboardState(cfg, mission_start=bus.mission_start, time_scale=scale)
        self.frames = 0
        self.frame_seconds = 0.0  # wall time spent building frames, total
        self._rate_mark = (0, time.monotonic())  # (frames, wall) at the last status update
        self._last_push: dict[str, float] = {}

        self.server = viser.ViserServer(host=host, port=port, label=self._label(), verbose=False)
        try:
            self._build_page()
        except BaseException:
            self.server.stop()
            raise
        self.port = self.server.get_port()
        if port not in (0, self.port):
            log.warning("dashboard port %d was taken; serving on %d instead", port, self.port)
        log.info("dashboard for %s on http://%s:%d/", cfg.vehicle, host, self.port)

        self._attach()
        bus.every(scale / SCENE_HZ, self._tick)

    def _label(self) -> str:
        """The page's title."""
        return f"uwbquad {self.cfg.vehicle}"

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/"

    @property
    def bounds(self) -> RoomBounds:
        """The room (m ENU) a setpoint must lie in: the anchors' box grown by a margin."""
        return self.state.bounds

    def close(self) -> None:
        """Stop the web server (call when the bus stops spinning). Idempotent."""
        if self._closed:
            return
        self._closed = True
        self.server.stop()

    def __enter__(self) -> Dashboard:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # The page.

    def _build_page(self) -> None:
        server = self.server
        gui = server.gui
        gui.configure_theme(control_width="large", show_share_button=False, show_logo=False)
        cx, cy = self.state.bounds.centre
        server.initial_camera.position = (cx - 0.5, cy - 7.0, 7.0)
        server.initial_camera.look_at = (cx, cy + 0.3, 0.6)
        self.scene = SceneView(server)
        self.scene.set_room(self.state.anchor_positions, self.state.bounds)

        # Left: the controls, which never move while a person uses them (nothing above them changes
        # size), then the log of sent and refused commands. Right: everything that updates live.
        link = next(((lk.delay, lk.jitter, lk.loss) for lk in self.cfg.links
                     if lk.service == commands.LINK_SERVICE and lk.topic == commands.LINK_TOPIC), (0.0, 0.0, 0.0))
        self._add_picker(gui)
        self.controls = build_controls(gui, self.cfg, link)
        self._wire(self.controls)
        with gui.add_folder("Messages"):
            self.messages_md = gui.add_markdown(self.state.status_text())
        live = gui.add_panel()
        with live.add_tab("Live"):
            self.status_md = gui.add_markdown("waiting for the stack...")
            with gui.add_folder("Services"):
                self.services_md = gui.add_markdown("no service seen yet")
            with gui.add_folder("Gate of the gated KF"):
                self._gate_text = gate_note(self.state.gate_report())
                self.gate_md = gui.add_markdown(self._gate_text)
            with gui.add_folder("Plots"):
                self.plots = Plots(gui)
        gui.main_panel.dock_left()
        live.dock_right()
        live.set_width(440)

    # Hooks a fleet's dashboard (FleetDashboard) fills in.

    def _attach(self) -> None:
        self.state.attach(self.bus)

    def _add_picker(self, gui: viser.GuiApi) -> None:
        """Nothing for one vehicle."""

    def _update_fleet(self) -> None:
        """Nothing for one vehicle (called inside server.atomic() each scene frame)."""

    def _update_fleet_labels(self) -> None:
        """Nothing for one vehicle (called at PANEL_HZ)."""

    def _request(self, req: Request, client: viser.ClientHandle) -> None:
        self.state.request(req, origin=client, now=self.bus.now())

    def _drain(self) -> list[Refusal]:
        return self.state.drain(self.bus)

    def _wire(self, c: Controls) -> None:
        c.move_setpoint.on_click(self._gui(self._on_move_setpoint))
        c.estimator.on_update(self._gui(lambda client: self._send_estimator(client, "switch")))
        c.apply_sigma.on_click(self._gui(lambda client: self._send_estimator(client, "sigma")))
        c.reset_estimator.on_click(self._gui(lambda client: self._send_estimator(client, "reset")))
        for aid, box in c.occlude.items():
            box.on_update(self._gui(self._occlusion_handler(aid)))
        c.apply_nlos.on_click(self._gui(self._on_apply_nlos))
        c.apply_link.on_click(self._gui(self._on_apply_link))

    @staticmethod
    def _gui(handler: Callable[[viser.ClientHandle], None]) -> Callable[[viser.GuiEvent[Any]], None]:
        """A viser callback that runs handler(client) only for a person's change (client set), not for
        the dashboard's own updates of a widget (client None)."""
        def callback(event: viser.GuiEvent[Any]) -> None:
            if event.client is not None:
                handler(event.client)
        return callback

    # GUI callbacks (viser threads): read the widgets, queue the request.

    def _on_move_setpoint(self, client: viser.ClientHandle) -> None:
        c = self.controls
        self._queue(SetpointRequest(c.setpoint_x.value, c.setpoint_y.value, c.setpoint_psi.value), client)

    def _send_estimator(self, client: viser.ClientHandle, what: Literal["switch", "sigma", "reset"]) -> None:
        c = self.controls
        kind = LABEL_KINDS.get(c.estimator.value, c.estimator.value)
        self._queue(EstimatorRequest(kind, c.sigma.value, what), client)

    def _occlusion_handler(self, anchor_id: int) -> Callable[[viser.ClientHandle], None]:
        def handler(client: viser.ClientHandle) -> None:
            c = self.controls
            self._queue(OcclusionRequest(anchor_id, bool(c.occlude[anchor_id].value)), client)
        return handler

    def _on_apply_nlos(self, client: viser.ClientHandle) -> None:
        c = self.controls
        self._queue(NlosRequest(c.nlos_bias.value, c.nlos_spread.value, c.nlos_dropout.value,
                                bool(c.heavy_tail.value)), client)

    def _on_apply_link(self, client: viser.ClientHandle) -> None:
        c = self.controls
        self._queue(LinkRequest(c.link_delay.value, c.link_jitter.value, c.link_loss.value), client)

    def _queue(self, req: Request, client: viser.ClientHandle) -> None:
        if self._closed:
            return
        self._request(req, client)
        self.bus.call_soon(self._drain_commands)  # checked and published in the bus thread

    # Bus thread.

    def _drain_commands(self) -> None:
        if self._closed:
            return
        for refusal in self._drain():
            self._tell(refusal)

    def _tell(self, r: Refusal) -> None:
        """Notify the page that asked, and show the reported state again in the widget it changed."""
        if isinstance(r.origin, viser.ClientHandle):
            r.origin.add_notification("Refused", r.reason, color="red", auto_close_seconds=8.0)
        if r.restore == "estimator":
            label = self.state.estimator_to_show(self.bus.now())
            if label is not None:
                _show(self.controls.estimator, label)
        elif r.restore is not None:
            for aid, box in self.controls.occlude.items():
                if anchor_widget(aid) == r.restore:
                    _show(box, self.state.anchor_occluded.get(aid, False))

    def _due(self, what: str, hz: float) -> bool:
        """Whether `what` is due again (wall clock), so a late or bunched timer does not push twice."""
        wall = time.monotonic()
        last = self._last_push.get(what)
        if last is not None and wall - last < 0.5 / hz:
            return False
        self._last_push[what] = wall
        return True

    def _tick(self, now: float) -> None:
        if self._closed or not self._due("scene", SCENE_HZ):
            return
        started = time.perf_counter()
        state = self.state
        update = state.take_layout_update(now)
        if update is not None:
            self._apply_layout(update)
        frame = state.scene_frame()
        with self.server.atomic():
            self.scene.update(frame)
            self._update_fleet()
        self.frames += 1
        self.frame_seconds += time.perf_counter() - started
        if state.rows_changed and self._due("plots", PLOT_HZ):
            self.plots.update(state.plot_rows())
        if self._due("panels", PANEL_HZ):
            self._push_panels(now)
        if state.status_changed:
            self.messages_md.content = state.status_text()

    def _apply_layout(self, update: LayoutUpdate) -> None:
        if update.room:
            self.scene.set_room(self.state.anchor_positions, self.state.bounds)
        for aid, occ in update.occlusion.items():
            box = self.controls.occlude.get(aid)
            if box is None:
                add_occlude_checkbox(self.server.gui, self.controls, aid, occ)
                self.controls.occlude[aid].on_update(self._gui(self._occlusion_handler(aid)))
            else:
                _show(box, occ)

    def _push_panels(self, now: float) -> None:
        self._update_fleet_labels()
        state = self.state
        self.services_md.content = services_table(state.service_rows(now))
        label = state.estimator_to_show(now)
        if label is not None:
            _show(self.controls.estimator, label)
        self.scene.update_labels(state.anchor_states(), state.anchor_health_labels())
        gate = gate_note(state.gate_report())
        if gate != self._gate_text:
            self._gate_text = gate
            self.gate_md.content = gate
        lines = state.status_lines(now)
        wall = time.monotonic()
        frames0, wall0 = self._rate_mark
        if self.frames > frames0 and wall > wall0:
            lines.append(f"scene updates {(self.frames - frames0) / (wall - wall0):.1f} Hz, "
                         f"{1e3 * self.frame_seconds / self.frames:.1f} ms each")
        self._rate_mark = (self.frames, wall)
        self.status_md.content = "\n\n".join(lines)


def _show(handle: Any, value: Any) -> None:
    """Set a widget to what a service reports. viser calls the widget's callbacks with client None,
    which the dashboard ignores, so this sends no command."""
    handle.value = value


class FleetDashboard(Dashboard):
    """The dashboard of a fleet: `buses` and `cfgs` are every vehicle's (StackConfig.fleet() order),
    sharing one thread of control (ZenohBus views, or one SimLoop). The scene shows every vehicle
    (dashboard.scene.FleetView: a point in the vehicle's colour, its trail, its setpoint); a
    "Vehicle" dropdown picks the one the quadrotor model, plots, header and the setpoint and
    estimator controls follow; occlusion, NLOS and link commands act on every vehicle
    (dashboard.state.FleetState)."""

    def __init__(self, buses: list[Bus], cfgs: list[StackConfig], *, host: str = "127.0.0.1", port: int = 8080,
                 time_scale: float | None = None) -> None:
        if len(buses) != len(cfgs) or not buses:
            raise ConfigError(f"a fleet dashboard needs one bus per vehicle, got {len(buses)} for {len(cfgs)}")
        scale = time_scale if time_scale is not None else buses[0].time_scale
        self.buses = list(buses)
        self.cfgs = list(cfgs)
        self.fleet = FleetState(self.cfgs, mission_start=buses[0].mission_start, time_scale=scale)
        super().__init__(buses[0], cfgs[0], host=host, port=port, time_scale=time_scale)
        self.state = self.fleet.state  # the base built its own: the fleet's selected one stands

    def _label(self) -> str:
        return f"uwbquad fleet of {len(self.cfgs)}"

    def _attach(self) -> None:
        self.state = self.fleet.state
        self.fleet.attach(self.buses)

    def _add_picker(self, gui: viser.GuiApi) -> None:
        self.fleet_view = FleetView(self.server.scene, self.fleet.vehicles)
        self._fleet_positions: np.ndarray | None = None
        with gui.add_folder("Vehicle"):
            self.picker = gui.add_dropdown("vehicle", self.fleet.vehicles, initial_value=self.fleet.selected)
            self.picker_md = gui.add_markdown(self._picker_note())
        self.picker.on_update(self._gui(lambda client: self.bus.call_soon(self._apply_pick)))

    def _picker_note(self) -> str:
        return (f"{len(self.fleet.vehicles)} vehicles; plots and the setpoint and estimator controls follow "
                f"**{self.fleet.selected}**; anchor and link controls act on every vehicle")

    def _apply_pick(self) -> None:
        """Bus thread: follow the picked vehicle (its state, bus and configuration)."""
        vehicle = str(self.picker.value)
        if vehicle == self.fleet.selected or vehicle not in self.fleet.states:
            return
        self.state = self.fleet.select(vehicle)
        k = self.fleet.selected_index
        self.bus, self.cfg = self.buses[k], self.cfgs[k]
        r = self.state.reference
        for handle, value in zip((self.controls.setpoint_x, self.controls.setpoint_y, self.controls.setpoint_psi),
                                 r, strict=True):
            _show(handle, float(value))
        label = self.state.estimator_to_show(self.bus.now())
        if label is not None:
            _show(self.controls.estimator, label)
        self.plots.update(self.state.plot_rows())
        self.picker_md.content = self._picker_note()

    def _request(self, req: Request, client: viser.ClientHandle) -> None:
        self.fleet.request(req, origin=client, now=self.bus.now())

    def _drain(self) -> list[Refusal]:
        return self.fleet.drain(self.buses)

    def _update_fleet(self) -> None:
        f = self.fleet.fleet_frame()
        self._fleet_positions = f.positions
        self.fleet_view.update(f.positions, f.colours, f.trails, f.trail_colours, f.setpoints)

    def _update_fleet_labels(self) -> None:
        if self._fleet_positions is not None:
            self.fleet_view.update_labels(self._fleet_positions)
