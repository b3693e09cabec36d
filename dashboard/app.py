"""The uwbquad web dashboard (viser): it subscribes to everything, draws it live, and publishes the
commands a person gives from the page. It holds no estimation, UWB or control logic.

Threads: bus callbacks (in the bus thread) only store the latest messages. Bus timers, also in the bus
thread, push the scene at SCENE_HZ inside `server.atomic()`, the plots at PLOT_HZ and the tables at
PANEL_HZ, always from the newest state, so the page never falls behind a fast stack: it skips, it does
not queue. viser runs GUI callbacks on its own threads; they only read the widgets and put a command
on a queue, drained in the bus thread (woken by ZenohBus.call_soon, else by a timer), so every publish
and every check of a command happens in the bus thread. Impossible values are refused there, shown
under "Messages" and as a notification on the page that sent them; nothing is published for them.

Quaternions are (w, x, y, z) (viser's order); see dashboard/scene.py for frames.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import viser

from uwbquad.common.bus.base import Bus
from uwbquad.common.config import StackConfig
from uwbquad.common.errors import ConfigError
from uwbquad.common.keys import Topic
from uwbquad.common.messages import (
    AnchorLayout,
    Estimate,
    Message,
    RangeSet,
    ServiceHealth,
    Setpoint,
    TruthState,
    UwbFix,
)
from uwbquad.common.model import PHI, PSI, THETA, X, Y
from uwbquad.dashboard import commands
from uwbquad.dashboard.panels import (
    KIND_LABELS,
    LABEL_KINDS,
    Controls,
    Plots,
    add_occlude_checkbox,
    build_controls,
    services_table,
)
from uwbquad.dashboard.scene import (
    AnchorState,
    RoomBounds,
    SceneFrame,
    SceneView,
    classify_anchors,
    ray_segments,
    room_bounds,
)

log = logging.getLogger(__name__)

SCENE_HZ = 25.0      # scene pushes per wall second
PLOT_HZ = 10.0       # plot pushes per wall second
PANEL_HZ = 2.0       # services table and status per wall second
COMMAND_HZ = 50.0    # command queue drains per wall second, on a bus without call_soon
TRAIL_POINTS = 60    # trail length, in scene frames (2.4 s of wall time)
FIX_HISTORY = 40     # raw fixes shown (2 s at the 20 Hz UWB rate)
PLOT_WINDOW = 30.0   # s of bus time shown in the plots
PLOT_ROWS = 2000     # at most this many plot samples kept
WIDGET_HOLD = 2.0    # s (wall) a widget a person changed is not overwritten by reported state
STATUS_LINES = 4     # command results shown under "Messages"
SERVICE_ORDER = ("plant", "uwb", "estimator", "controller", "dashboard")


@dataclass
class _Command:
    what: str
    topic: Topic
    build: Callable[[], Message]        # raises ConfigError for an impossible value
    client: viser.ClientHandle | None   # the page it came from (told if it is refused)
    on_refused: Callable[[], None] | None = None


class Dashboard:
    """The dashboard of one vehicle on `bus`; serves http://host:port/ (port 0: any free port).

    `time_scale` (bus seconds per wall second) sets the timer periods in bus time so the page
    updates at SCENE_HZ of wall time; default: the bus's own `time_scale`, else 1.
    """

    def __init__(self, bus: Bus, cfg: StackConfig, *, host: str = "127.0.0.1", port: int = 8080,
                 time_scale: float | None = None) -> None:
        self.bus = bus
        self.cfg = cfg
        scale = time_scale if time_scale is not None else float(getattr(bus, "time_scale", 1.0))
        if not math.isfinite(scale) or scale <= 0:
            raise ConfigError(f"dashboard time_scale must be a positive number, got {scale!r}")
        self.time_scale = scale
        self._closed = False
        self._commands: queue.SimpleQueue[_Command] = queue.SimpleQueue()
        # Commands from viser's threads run in the bus thread: at once where the bus can be woken
        # from another thread (ZenohBus.call_soon), else at the next drain tick.
        self._call_soon: Callable[..., None] | None = getattr(bus, "call_soon", None)

        # Latest state, written by bus callbacks (bus thread) and read by the timers (bus thread).
        self.truth: TruthState | None = None
        self.estimate: Estimate | None = None
        self.ranges: RangeSet | None = None
        self.layout: AnchorLayout | None = None
        self.reference: tuple[float, float, float] = tuple(cfg.controller.reference)  # type: ignore[assignment]
        self.fixes: deque[tuple[list[float], bool]] = deque(maxlen=FIX_HISTORY)
        self.health: dict[str, ServiceHealth] = {}
        self._health_wall: dict[str, float] = {}
        self._rows: deque[tuple[float, ...]] = deque(maxlen=PLOT_ROWS)
        self._rows_changed = False
        self._plot_t0: float | None = None
        self._truth_trail: deque[np.ndarray] = deque(maxlen=TRAIL_POINTS)
        self._estimate_trail: deque[np.ndarray] = deque(maxlen=TRAIL_POINTS)
        self._layout_changed = False
        # Liveliness: ZenohBus reports it in the bus thread; the lock keeps other buses safe too.
        self._alive_lock = threading.Lock()
        self.alive: dict[str, bool] = {}
        self._held: dict[str, float] = {}  # widget key -> wall time until which reports do not overwrite it
        self._status: deque[str] = deque(maxlen=STATUS_LINES)
        self._status_changed = True
        self.frames = 0
        self.frame_seconds = 0.0  # wall time spent building frames, total
        self._rate_mark = (0, time.monotonic())  # (frames, wall) at the last status update
        self._last_push: dict[str, float] = {}

        self.anchor_positions = {a.id: np.asarray(a.position, dtype=float) for a in cfg.uwb.anchors}
        self.anchor_occluded = {a.id: a.id in cfg.uwb.occluded for a in cfg.uwb.anchors}
        self.bounds: RoomBounds = room_bounds(np.array(list(self.anchor_positions.values())))

        self.server = viser.ViserServer(host=host, port=port, label=f"uwbquad {cfg.vehicle}", verbose=False)
        try:
            self._build_page()
        except BaseException:
            self.server.stop()
            raise
        self.port = self.server.get_port()
        if port not in (0, self.port):
            log.warning("dashboard port %d was taken; serving on %d instead", port, self.port)
        log.info("dashboard for %s on http://%s:%d/", cfg.vehicle, host, self.port)

        bus.subscribe(Topic.TRUTH, TruthState, self._on_truth)
        bus.subscribe(Topic.ESTIMATE, Estimate, self._on_estimate)
        bus.subscribe(Topic.FIX, UwbFix, self._on_fix)
        bus.subscribe(Topic.RANGES, RangeSet, self._on_ranges)
        bus.subscribe(Topic.ANCHORS, AnchorLayout, self._on_layout)
        bus.subscribe(Topic.SETPOINT, Setpoint, self._on_setpoint)
        bus.subscribe(Topic.HEALTH, ServiceHealth, self._on_health, service="*")
        watch = getattr(bus, "watch_liveliness", None)
        if watch is not None:
            watch(self._on_liveliness)
        else:
            log.info("bus %s has no liveliness; services count as alive while their health arrives",
                     type(bus).__name__)
        bus.every(scale / SCENE_HZ, self._tick)
        if self._call_soon is None:
            bus.every(scale / COMMAND_HZ, self._drain_commands)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/"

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
        cx, cy = self.bounds.centre
        server.initial_camera.position = (cx - 0.5, cy - 7.0, 7.0)
        server.initial_camera.look_at = (cx, cy + 0.3, 0.6)
        self.scene = SceneView(server)
        self.scene.set_room(self.anchor_positions, self.bounds)

        # Left: the controls, which never move while a person uses them (nothing above them changes
        # size), then the log of sent and refused commands. Right: everything that updates live.
        link = next(((lk.delay, lk.jitter, lk.loss) for lk in self.cfg.links
                     if lk.service == commands.LINK_SERVICE and lk.topic == commands.LINK_TOPIC), (0.0, 0.0, 0.0))
        self.controls = build_controls(gui, self.cfg, link)
        self._wire(self.controls)
        with gui.add_folder("Messages"):
            self.messages_md = gui.add_markdown("no command sent yet")
        live = gui.add_panel()
        with live.add_tab("Live"):
            self.status_md = gui.add_markdown("waiting for the stack...")
            with gui.add_folder("Services"):
                self.services_md = gui.add_markdown("no service seen yet")
            with gui.add_folder("Plots"):
                self.plots = Plots(gui)
        gui.main_panel.dock_left()
        live.dock_right()
        live.set_width(440)

    def _wire(self, c: Controls) -> None:
        c.move_setpoint.on_click(self._gui(self._on_move_setpoint))
        c.estimator.on_update(self._gui(self._on_estimator_choice))
        c.apply_sigma.on_click(self._gui(lambda client: self._send_estimator(client, reset=False, what="sigma")))
        c.reset_estimator.on_click(self._gui(lambda client: self._send_estimator(client, reset=True, what="reset")))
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

    # GUI callbacks (viser threads): read the widgets, queue the command.

    def _on_move_setpoint(self, client: viser.ClientHandle) -> None:
        c = self.controls
        x, y, psi = c.setpoint_x.value, c.setpoint_y.value, c.setpoint_psi.value
        bounds = self.bounds
        self._queue(_Command(f"setpoint x={x:g} m y={y:g} m psi={psi:g} rad", Topic.SETPOINT,
                             lambda: commands.setpoint_command(x, y, psi, bounds), client))

    def _on_estimator_choice(self, client: viser.ClientHandle) -> None:
        self._held["estimator"] = time.monotonic() + WIDGET_HOLD
        self._send_estimator(client, reset=False, what="switch")

    def _send_estimator(self, client: viser.ClientHandle, *, reset: bool, what: str) -> None:
        c = self.controls
        kind = LABEL_KINDS.get(c.estimator.value, c.estimator.value)
        sigma = c.sigma.value
        label = {"switch": f"estimator {KIND_LABELS.get(kind, kind)} (sigma {sigma:g})",
                 "sigma": f"estimator sigma {sigma:g}", "reset": "estimator reset"}[what]
        self._queue(_Command(label, Topic.ESTIMATOR_CMD,
                             lambda: commands.estimator_command(kind, sigma, reset=reset), client,
                             on_refused=self._show_reported_estimator))

    def _occlusion_handler(self, anchor_id: int) -> Callable[[viser.ClientHandle], None]:
        def handler(client: viser.ClientHandle) -> None:
            box = self.controls.occlude[anchor_id]
            occluded = bool(box.value)
            self._held[f"anchor{anchor_id}"] = time.monotonic() + WIDGET_HOLD
            self._queue(_Command(f"{'occlude' if occluded else 'clear'} anchor {anchor_id}", Topic.ANCHOR_CMD,
                                 lambda: self._anchor_cmd(anchor_id, occluded), client,
                                 on_refused=lambda: self._show_reported_occlusion(anchor_id)))
        return handler

    def _on_apply_nlos(self, client: viser.ClientHandle) -> None:
        c = self.controls
        bias, spread, dropout, heavy = c.nlos_bias.value, c.nlos_spread.value, c.nlos_dropout.value, c.heavy_tail.value
        for aid in sorted(self.anchor_occluded):  # a dict the bus thread replaces, never mutates
            self._queue(_Command(f"anchor {aid} NLOS bias {bias:g} m, spread {spread:g} m, dropout {dropout:g}",
                                 Topic.ANCHOR_CMD, self._nlos_builder(aid, bias, spread, dropout, heavy), client))

    def _nlos_builder(self, anchor_id: int, bias: float, spread: float, dropout: float,
                      heavy: bool) -> Callable[[], Message]:
        # A partial command: the anchor keeps its occlusion.
        return lambda: commands.anchor_command(anchor_id, nlos_bias=bias, nlos_spread=spread, nlos_dropout=dropout,
                                               heavy_tail=heavy)

    def _on_apply_link(self, client: viser.ClientHandle) -> None:
        c = self.controls
        delay, jitter, loss = c.link_delay.value, c.link_jitter.value, c.link_loss.value
        self._queue(_Command(f"link delay {delay:g} s jitter {jitter:g} s loss {loss:g}", Topic.LINK_CMD,
                             lambda: commands.link_command(delay, jitter, loss), client))

    def _queue(self, cmd: _Command) -> None:
        if self._closed:
            return
        self._commands.put(cmd)
        if self._call_soon is not None:
            self._call_soon(self._drain_commands, self.bus.now())

    # Bus thread: commands.

    def _anchor_cmd(self, anchor_id: int, occluded: bool) -> Message:
        """Toggle occlusion; a partial command, so the anchor keeps its NLOS settings."""
        return commands.anchor_command(anchor_id, occluded=occluded)

    def _drain_commands(self, now: float) -> None:
        while not self._closed:
            try:
                cmd = self._commands.get_nowait()
            except queue.Empty:
                return
            try:
                msg = cmd.build()
            except ConfigError as exc:
                self._say(f"**Refused:** {exc}")
                log.info("dashboard refused %s: %s", cmd.what, exc)
                if cmd.client is not None:
                    cmd.client.add_notification("Refused", str(exc), color="red", auto_close_seconds=8.0)
                if cmd.on_refused is not None:
                    cmd.on_refused()
                continue
            msg.stamp = self.bus.now()
            self.bus.publish(cmd.topic, msg)
            self._say(f"Sent: {cmd.what}")
            log.info("dashboard sent %s", cmd.what)

    def _say(self, text: str) -> None:
        self._status.appendleft(f"{time.strftime('%H:%M:%S')} {text}")
        self._status_changed = True

    def _show_reported_estimator(self) -> None:
        self._held.pop("estimator", None)
        if self.estimate is not None:
            kind = self.estimate.estimator
            if kind in KIND_LABELS:
                _show(self.controls.estimator, KIND_LABELS[kind])

    def _show_reported_occlusion(self, anchor_id: int) -> None:
        self._held.pop(f"anchor{anchor_id}", None)
        box = self.controls.occlude.get(anchor_id)
        if box is not None:
            _show(box, self.anchor_occluded.get(anchor_id, False))

    # Bus callbacks: store, nothing more.

    def _on_truth(self, m: TruthState) -> None:
        self.truth = m

    def _on_estimate(self, m: Estimate) -> None:
        self.estimate = m
        t = self.truth
        if t is None:
            return
        s = m.state
        ex, ey = s[X] - t.position[0], s[Y] - t.position[1]
        r = self.reference
        if self._plot_t0 is None:
            self._plot_t0 = m.stamp  # plots count from the first estimate (bus time may be Unix time)
        self._rows.append((m.stamp - self._plot_t0, r[0], t.position[0], s[X], r[1], t.position[1], s[Y],
                           math.hypot(ex, ey), m.mcc_weight, m.nis))
        self._rows_changed = True

    def _on_fix(self, m: UwbFix) -> None:
        self.fixes.append((m.position, m.n_used == 0))

    def _on_ranges(self, m: RangeSet) -> None:
        self.ranges = m

    def _on_layout(self, m: AnchorLayout) -> None:
        self.layout = m
        self._layout_changed = True

    def _on_setpoint(self, m: Setpoint) -> None:
        self.reference = (m.reference[0], m.reference[1], m.reference[2])

    def _on_health(self, m: ServiceHealth) -> None:
        self.health[m.service] = m
        self._health_wall[m.service] = time.monotonic()

    def _on_liveliness(self, service: str, alive: bool) -> None:
        with self._alive_lock:
            self.alive[service] = alive

    # Bus thread: pushing to the page.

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
        if self._layout_changed:
            self._apply_layout()
        frame = self._frame()
        with self.server.atomic():
            self.scene.update(frame)
        self.frames += 1
        self.frame_seconds += time.perf_counter() - started
        if self._rows_changed and self._due("plots", PLOT_HZ):
            self._push_plots(now)
        if self._due("panels", PANEL_HZ):
            self._push_panels(now)
        if self._status_changed:
            self._status_changed = False
            self.messages_md.content = "\n\n".join(self._status)

    def _apply_layout(self) -> None:
        self._layout_changed = False
        layout = self.layout
        if layout is None:
            return
        p = np.asarray(layout.positions, dtype=float).reshape(-1, 3)
        positions = {aid: p[i] for i, aid in enumerate(layout.anchor_ids)}
        self.anchor_occluded = dict(zip(layout.anchor_ids, layout.occluded, strict=True))
        if positions.keys() != self.anchor_positions.keys() or any(
                not np.array_equal(positions[k], self.anchor_positions[k]) for k in positions):
            self.anchor_positions = positions
            self.bounds = room_bounds(p)
            self.scene.set_room(positions, self.bounds)
        wall = time.monotonic()
        for aid, occ in self.anchor_occluded.items():
            box = self.controls.occlude.get(aid)
            if box is None:
                add_occlude_checkbox(self.server.gui, self.controls, aid, occ)
                self.controls.occlude[aid].on_update(self._gui(self._occlusion_handler(aid)))
            elif self._held.get(f"anchor{aid}", 0.0) < wall:
                _show(box, occ)

    def _frame(self) -> SceneFrame:
        truth = self.truth
        est = self.estimate
        z = truth.position[2] if truth is not None else self.cfg.plant.initial_position[2]
        tp = ta = ep = ea = None
        if truth is not None:
            tp = np.asarray(truth.position)
            ta = np.asarray(truth.attitude)
            if not self._truth_trail or not np.array_equal(self._truth_trail[-1], tp):
                self._truth_trail.append(tp)
        if est is not None:
            s = est.state
            # The estimator holds no altitude (z is not a state): the ghost flies at the true height.
            ep = np.array([s[X], s[Y], z])
            ea = np.array([s[PHI], s[THETA], s[PSI]])
            if not self._estimate_trail or not np.array_equal(self._estimate_trail[-1], ep):
                self._estimate_trail.append(ep)
        ids = list(self.anchor_positions)
        states = classify_anchors(ids, [self.anchor_occluded.get(a, False) for a in ids], self.ranges)
        rays = None
        if self.ranges is not None and tp is not None:
            rays = ray_segments(self.anchor_positions, self.ranges, tp)
        fixes = np.array([f[0] for f in self.fixes], dtype=float).reshape(-1, 3)
        zero = np.array([f[1] for f in self.fixes], dtype=bool)
        return SceneFrame(tp, ta, ep, ea, fixes, zero, np.array(self._truth_trail).reshape(-1, 3),
                          np.array(self._estimate_trail).reshape(-1, 3), states, rays, self.reference, z)

    def _push_plots(self, now: float) -> None:
        self._rows_changed = False
        rows = np.array(self._rows, dtype=float)
        if rows.shape[0] == 0:
            return
        rows = rows[rows[:, 0] >= rows[-1, 0] - PLOT_WINDOW]
        self.plots.update(rows)

    def _push_panels(self, now: float) -> None:
        wall = time.monotonic()
        fresh_within = 3.0 * self.cfg.bus.health_period / self.time_scale + 1.0
        fresh = [n for n, w in self._health_wall.items() if wall - w < fresh_within]
        with self._alive_lock:
            alive = dict(self.alive)
        seen = set(alive) | set(self.health)
        names = [n for n in SERVICE_ORDER if n in seen] + sorted(seen - set(SERVICE_ORDER))
        self.services_md.content = services_table(names, alive, self.health, fresh) if names else \
            "no service seen yet"
        est = self.estimate
        held = self._held.get("estimator", 0.0) >= wall
        if est is not None and not held and est.estimator in KIND_LABELS:
            _show(self.controls.estimator, KIND_LABELS[est.estimator])
        states = classify_anchors(list(self.anchor_positions),
                                  [self.anchor_occluded.get(a, False) for a in self.anchor_positions], self.ranges)
        self.scene.update_labels(states)
        # Occlusion as the UWB service holds it (steady); dropouts of the latest round (flickering).
        occluded = [str(a) for a, occ in self.anchor_occluded.items() if occ]
        dropped = [str(a) for a, s in states.items() if s is AnchorState.DROPPED]
        r = self.reference
        lines = [f"**t** {now:.1f} s (bus) · **estimator** {est.estimator if est else '-'}"
                 f" · **setpoint** ({r[0]:.2f}, {r[1]:.2f}) m, {r[2]:.2f} rad",
                 f"**anchors occluded** {', '.join(occluded) or 'none'}"
                 f" · **dropped out now** {', '.join(dropped) or 'none'}"]
        if est is not None:
            lines.append(f"**L_k** {est.mcc_weight:.3f} · **nis** {est.nis:.2f} · "
                         f"{'accepted' if est.accepted else 'gated out'}")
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
