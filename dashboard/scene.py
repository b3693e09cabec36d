"""The 3D scene of the dashboard: the room, the anchors, the true and estimated vehicle, fixes, trails
and anchor-to-tag rays.

World frame ENU (x east, y north, z up; viser's +z up), metres. Quaternions are in viser's order
(w, x, y, z), rotating body FLU into world ENU. Attitudes on the wire are ZYX Euler angles
[roll phi, pitch theta, yaw psi] (rad): R = Rz(psi) Ry(theta) Rx(phi).

The pure functions here (attitude conversion, room bounds, anchor classification, ray colours) hold
all the dashboard's geometry; `SceneView` only turns their results into viser handle updates.

Two-way ranging (RangeSet) gives each anchor's reception directly. A TDoA tag (TdoaSet) measures pairs
d_j - d_i: the anchors of every pair get a ray, each anchor's state read from the pairs it enters
(`receptions`), so the two-way rules colour both modes alike.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
import viser

from uwbquad.common.config import RoomConfig
from uwbquad.common.messages import AnchorLayout, RangeSet, TdoaSet

ROOM_MARGIN = RoomConfig().margin  # m: setpoints and the floor grid extend this far beyond the anchors' box

Rgb = tuple[int, int, int]


class AnchorState(StrEnum):
    LOS = "line of sight"
    OCCLUDED = "occluded"
    DROPPED = "dropped out"
    UNKNOWN = "no ranges yet"


ANCHOR_COLOURS: dict[AnchorState, Rgb] = {
    AnchorState.LOS: (40, 170, 80),
    AnchorState.OCCLUDED: (240, 150, 30),
    AnchorState.DROPPED: (210, 40, 40),
    AnchorState.UNKNOWN: (150, 150, 150),
}
RAY_LOS: Rgb = (40, 170, 80)
RAY_NLOS: Rgb = (240, 150, 30)
RAY_INVALID: Rgb = (190, 190, 190)
TRUTH_COLOUR: Rgb = (60, 60, 70)
FRONT_COLOUR: Rgb = (220, 50, 50)   # the front rotors, so the heading shows
GHOST_COLOUR: Rgb = (60, 120, 230)
FIX_COLOUR: Rgb = (150, 60, 200)
ZERO_FIX_COLOUR: Rgb = (230, 30, 30)
TRUTH_TRAIL: Rgb = (60, 60, 70)
ESTIMATE_TRAIL: Rgb = (60, 120, 230)


def euler_to_wxyz(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of R = Rz(yaw) Ry(pitch) Rx(roll), angles in rad."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return np.array([
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ])


@dataclass(frozen=True)
class RoomBounds:
    """Axis-aligned horizontal bounds (m, ENU) within which setpoints are accepted."""

    x_min: float
    x_max: float
    y_min: float
    y_max: float

    def contains(self, x: float, y: float) -> bool:
        return self.x_min <= x <= self.x_max and self.y_min <= y <= self.y_max

    @property
    def centre(self) -> tuple[float, float]:
        return (0.5 * (self.x_min + self.x_max), 0.5 * (self.y_min + self.y_max))

    @property
    def size(self) -> tuple[float, float]:
        return (self.x_max - self.x_min, self.y_max - self.y_min)


def room_bounds(positions: np.ndarray, margin: float = ROOM_MARGIN) -> RoomBounds:
    """The anchors' horizontal bounding box grown by `margin` (m); positions is (n, 3), m ENU."""
    p = np.asarray(positions, dtype=float).reshape(-1, 3)
    if p.shape[0] == 0:
        raise ValueError("room_bounds needs at least one anchor position")
    lo = p[:, :2].min(axis=0) - margin
    hi = p[:, :2].max(axis=0) + margin
    return RoomBounds(float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]))


def receptions(measured: RangeSet | TdoaSet) -> list[tuple[int, bool, bool]]:
    """(anchor id, valid, nlos) of each anchor `measured` names, in its order. A RangeSet: one per
    range. A TdoaSet: one per anchor entering a pair, valid when any of its pairs is (a valid
    difference needs both receptions, so a missed anchor invalidates all of its pairs and only then)
    and nlos when every one of its pairs is (a pair is nlos when either anchor is occluded, so a
    line-of-sight pair clears both of its anchors)."""
    if isinstance(measured, RangeSet):
        return list(zip(measured.anchor_ids, measured.valid, measured.nlos, strict=True))
    valid: dict[int, bool] = {}
    nlos: dict[int, bool] = {}
    for i, j, v, o in zip(measured.anchor_i, measured.anchor_j, measured.valid, measured.nlos, strict=True):
        for aid in (i, j):
            valid[aid] = valid.get(aid, False) or v
            nlos[aid] = nlos.get(aid, True) and o
    return [(aid, valid[aid], nlos[aid]) for aid in valid]


def classify_anchors(anchor_ids: Sequence[int], occluded: Sequence[bool],
                     measured: RangeSet | TdoaSet | None) -> dict[int, AnchorState]:
    """Each anchor's display state: dropped out when the latest round has no valid reception from it,
    occluded when the UWB service holds it occluded (layout) or the reception was NLOS, else line of
    sight (receptions: two-way ranges or TDoA pairs). An anchor absent from `measured` (or with no
    measurement yet) shows occluded or unknown from the layout."""
    valid: dict[int, bool] = {}
    nlos: dict[int, bool] = {}
    for aid, v, o in receptions(measured) if measured is not None else ():
        valid[aid] = v
        nlos[aid] = o
    states: dict[int, AnchorState] = {}
    for aid, occ in zip(anchor_ids, occluded, strict=True):
        if aid not in valid:
            states[aid] = AnchorState.OCCLUDED if occ else AnchorState.UNKNOWN
        elif not valid[aid]:
            states[aid] = AnchorState.DROPPED
        elif occ or nlos[aid]:
            states[aid] = AnchorState.OCCLUDED
        else:
            states[aid] = AnchorState.LOS
    return states


def ray_segments(anchor_positions: dict[int, np.ndarray], measured: RangeSet | TdoaSet,
                 tag: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Segments (n, 2, 3) from each anchor measured (ranged, or in a TDoA pair: one ray per anchor
    however many pairs it enters) to the tag (m ENU) and their colours (n, 2, 3) uint8: line of
    sight, NLOS, or no valid reception (`receptions`)."""
    points = []
    colours = []
    for aid, valid, nlos in receptions(measured):
        a = anchor_positions.get(aid)
        if a is None:
            continue
        if not valid:
            colour = RAY_INVALID
        elif nlos:
            colour = RAY_NLOS
        else:
            colour = RAY_LOS
        points.append((a, tag))
        colours.append((colour, colour))
    return (np.asarray(points, dtype=np.float32).reshape(-1, 2, 3),
            np.asarray(colours, dtype=np.uint8).reshape(-1, 2, 3))


def polyline_segments(points: np.ndarray) -> np.ndarray:
    """Consecutive points (n, 3) as n - 1 segments (n - 1, 2, 3)."""
    p = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    if p.shape[0] < 2:
        return np.zeros((0, 2, 3), dtype=np.float32)
    return np.stack([p[:-1], p[1:]], axis=1)


def layout_positions(layout: AnchorLayout) -> dict[int, np.ndarray]:
    p = np.asarray(layout.positions, dtype=float).reshape(-1, 3)
    return {aid: p[i] for i, aid in enumerate(layout.anchor_ids)}


# The quadrotor: an X frame with 0.3 m arms, hub and four rotors, in body FLU.
ARM = 0.3
ROTOR_RADIUS = 0.11
_ROTORS = tuple((ARM * math.cos(a), ARM * math.sin(a)) for a in (math.pi / 4, -math.pi / 4,
                                                                3 * math.pi / 4, -3 * math.pi / 4))


class Quadrotor:
    """A quadrotor body under scene node `name`; `set_pose` moves it (position m ENU, attitude rad)."""

    def __init__(self, scene: viser.SceneApi, name: str, colour: Rgb, opacity: float | None) -> None:
        self.root = scene.add_frame(name, show_axes=True, axes_length=0.2, axes_radius=0.008,
                                    origin_radius=0.0001)
        diag = euler_to_wxyz(0.0, 0.0, math.pi / 4)
        anti = euler_to_wxyz(0.0, 0.0, -math.pi / 4)
        for i, q in enumerate((diag, anti)):
            scene.add_box(f"{name}/arm{i}", colour, (2 * ARM, 0.025, 0.02), wxyz=q, opacity=opacity,
                          cast_shadow=False)
        scene.add_box(f"{name}/hub", colour, (0.1, 0.08, 0.05), opacity=opacity, cast_shadow=False)
        for i, (x, y) in enumerate(_ROTORS):
            c = FRONT_COLOUR if x > 0 else colour
            scene.add_cylinder(f"{name}/rotor{i}", ROTOR_RADIUS, 0.01, c, position=(x, y, 0.02),
                               opacity=0.6 if opacity is None else opacity, cast_shadow=False)

    def set_pose(self, position: np.ndarray | Sequence[float], attitude: np.ndarray | Sequence[float]) -> None:
        self.root.position = np.asarray(position, dtype=float)
        self.root.wxyz = euler_to_wxyz(attitude[0], attitude[1], attitude[2])

    @property
    def visible(self) -> bool:
        return bool(self.root.visible)

    @visible.setter
    def visible(self, value: bool) -> None:
        self.root.visible = value


@dataclass
class SceneFrame:
    """What one scene update shows (all m ENU, rad)."""

    truth_position: np.ndarray | None
    truth_attitude: np.ndarray | None
    estimate_position: np.ndarray | None
    estimate_attitude: np.ndarray | None
    fixes: np.ndarray            # (n, 3)
    fix_zero: np.ndarray         # (n,) bool: a failed fix published as zeros
    truth_trail: np.ndarray      # (n, 3)
    estimate_trail: np.ndarray   # (n, 3)
    anchor_states: dict[int, AnchorState]
    rays: tuple[np.ndarray, np.ndarray] | None
    reference: tuple[float, float, float]
    reference_z: float


class SceneView:
    """The viser scene nodes of the dashboard, created once and updated in place."""

    def __init__(self, server: viser.ViserServer) -> None:
        self.server = server
        scene = server.scene
        self.scene = scene
        scene.set_up_direction("+z")
        # Shadows cost a second render pass per frame; a scene updated at 25 Hz does without them.
        scene.configure_default_lights(True, cast_shadow=False)
        scene.add_frame("/world", show_axes=True, axes_length=0.6, axes_radius=0.015)
        self.grid: viser.GridHandle | None = None
        self.bounds_outline: viser.LineSegmentsHandle | None = None
        self.anchor_nodes: dict[int, tuple[viser.IcosphereHandle, viser.LabelHandle,
                                           viser.LineSegmentsHandle]] = {}
        self.anchor_positions: dict[int, np.ndarray] = {}
        self._anchor_shown: dict[int, AnchorState] = {}
        self._anchor_labelled: dict[int, str] = {}  # the label text shown
        self.truth = Quadrotor(scene, "/truth", TRUTH_COLOUR, None)
        self.ghost = Quadrotor(scene, "/estimate", GHOST_COLOUR, 0.35)
        self.truth.visible = False
        self.ghost.visible = False
        # The setpoint on the floor, with a line up to the hover height, so it does not hide the vehicle.
        self.setpoint = scene.add_frame("/setpoint", show_axes=True, axes_length=0.3, axes_radius=0.01,
                                        origin_radius=0.03, origin_color=(240, 200, 0))
        self.setpoint_label = scene.add_label("/setpoint/label", "setpoint", position=(0.05, 0.05, 0.0))
        self.setpoint_post = scene.add_line_segments("/setpoint/post", np.array([[[0, 0, 0], [0, 0, 1.0]]]),
                                                     (240, 200, 0), thickness=0.006)
        empty = np.zeros((1, 2, 3), dtype=np.float32)
        self.rays = scene.add_line_segments("/rays", empty, RAY_LOS, thickness=0.012, visible=False)
        self.truth_trail = scene.add_line_segments("/trail/truth", empty, TRUTH_TRAIL, thickness=0.01,
                                                   visible=False)
        self.estimate_trail = scene.add_line_segments("/trail/estimate", empty, ESTIMATE_TRAIL,
                                                      thickness=0.01, visible=False)
        self.fixes = scene.add_point_cloud("/fixes", np.zeros((1, 3), dtype=np.float32), FIX_COLOUR,
                                           point_size=0.05, point_shape="circle", precision="float32",
                                           visible=False)
        self.bounds: RoomBounds | None = None

    def set_room(self, anchor_positions: dict[int, np.ndarray], bounds: RoomBounds) -> None:
        """(Re)build the floor grid, the setpoint bounds and the anchor markers."""
        self.anchor_positions = {aid: np.asarray(p, dtype=float) for aid, p in anchor_positions.items()}
        if bounds != self.bounds:
            self.bounds = bounds
            cx, cy = bounds.centre
            w, h = bounds.size
            self.grid = self.scene.add_grid("/room/grid", width=math.ceil(w) + 2.0, height=math.ceil(h) + 2.0,
                                            position=(cx, cy, 0.0), cell_size=0.5, section_size=1.0)
            corners = np.array([[bounds.x_min, bounds.y_min, 0.002], [bounds.x_max, bounds.y_min, 0.002],
                                [bounds.x_max, bounds.y_max, 0.002], [bounds.x_min, bounds.y_max, 0.002],
                                [bounds.x_min, bounds.y_min, 0.002]])
            self.bounds_outline = self.scene.add_line_segments(
                "/room/setpoint_bounds", polyline_segments(corners), (240, 200, 0), thickness=0.01)
        for aid in list(self.anchor_nodes):
            if aid not in self.anchor_positions:
                for node in self.anchor_nodes.pop(aid):
                    node.remove()
                self._anchor_shown.pop(aid, None)
                self._anchor_labelled.pop(aid, None)
        for aid, p in self.anchor_positions.items():
            nodes = self.anchor_nodes.get(aid)
            post = np.array([[[p[0], p[1], 0.0], p]], dtype=np.float32)
            if nodes is None:
                colour = ANCHOR_COLOURS[AnchorState.UNKNOWN]
                sphere = self.scene.add_icosphere(f"/anchors/{aid}/marker", 0.09, colour, position=p,
                                                  cast_shadow=False)
                label = self.scene.add_label(f"/anchors/{aid}/label", f"anchor {aid}",
                                             position=p + np.array([0.0, 0.0, 0.15]))
                stand = self.scene.add_line_segments(f"/anchors/{aid}/post", post, (120, 120, 120),
                                                     thickness=0.01)
                self.anchor_nodes[aid] = (sphere, label, stand)
                self._anchor_shown[aid] = AnchorState.UNKNOWN
            else:
                sphere, label, stand = nodes
                sphere.position = p
                label.position = p + np.array([0.0, 0.0, 0.15])
                stand.points = post

    def update(self, frame: SceneFrame) -> None:
        """Apply one frame; the caller wraps it in server.atomic()."""
        if frame.truth_position is not None and frame.truth_attitude is not None:
            self.truth.set_pose(frame.truth_position, frame.truth_attitude)
            self.truth.visible = True
        if frame.estimate_position is not None and frame.estimate_attitude is not None:
            self.ghost.set_pose(frame.estimate_position, frame.estimate_attitude)
            self.ghost.visible = True
        r = frame.reference
        self.setpoint.position = np.array([r[0], r[1], 0.0])
        self.setpoint.wxyz = euler_to_wxyz(0.0, 0.0, r[2])
        self.setpoint_post.points = np.array([[[0.0, 0.0, 0.0], [0.0, 0.0, frame.reference_z]]], dtype=np.float32)
        for aid, state in frame.anchor_states.items():
            nodes = self.anchor_nodes.get(aid)
            if nodes is not None and self._anchor_shown.get(aid) != state:
                nodes[0].color = ANCHOR_COLOURS[state]
                self._anchor_shown[aid] = state
        _set_segments(self.truth_trail, polyline_segments(frame.truth_trail), None)
        _set_segments(self.estimate_trail, polyline_segments(frame.estimate_trail), None)
        if frame.rays is not None:
            _set_segments(self.rays, frame.rays[0], frame.rays[1])
        else:
            self.rays.visible = False
        if frame.fixes.shape[0] > 0:
            colours = np.where(frame.fix_zero[:, None], np.array(ZERO_FIX_COLOUR), np.array(FIX_COLOUR))
            self.fixes.points = frame.fixes.astype(np.float32)
            self.fixes.colors = colours.astype(np.uint8)
            self.fixes.visible = True


    def update_labels(self, states: dict[int, AnchorState], health: dict[int, str] | None = None) -> None:
        """Name each anchor's state in its label, with the range estimator's view of it (`health`, by
        anchor) beside it (a DOM update, so the caller does it at a low rate)."""
        for aid, state in states.items():
            nodes = self.anchor_nodes.get(aid)
            text = f"anchor {aid}: {state.value}"
            if health and health.get(aid):
                text += f" | {health[aid]}"
            if nodes is not None and self._anchor_labelled.get(aid) != text:
                nodes[1].text = text
                self._anchor_labelled[aid] = text


class FleetView:
    """Every vehicle of a fleet: a coloured point at its true position with its truth trail (one
    point cloud and one set of segments for the whole fleet: one message per frame however many
    vehicles), a coloured marker on each setpoint, and a label naming each vehicle, moved at the
    panels' rate (a label is a DOM node)."""

    def __init__(self, scene: viser.SceneApi, vehicles: Sequence[str]) -> None:
        self.scene = scene
        one = np.zeros((1, 3), dtype=np.float32)
        self.points = scene.add_point_cloud("/fleet/vehicles", one, (0, 0, 0), point_size=0.12,
                                            point_shape="circle", precision="float32", visible=False)
        self.setpoints = scene.add_point_cloud("/fleet/setpoints", one, (0, 0, 0), point_size=0.07,
                                               point_shape="square", precision="float32", visible=False)
        self.trails = scene.add_line_segments("/fleet/trails", np.zeros((1, 2, 3), dtype=np.float32), (0, 0, 0),
                                              thickness=0.008, visible=False)
        self.labels = {v: scene.add_label(f"/fleet/labels/{v}", v, position=(0.0, 0.0, 0.0), visible=False)
                       for v in vehicles}

    def update(self, positions: np.ndarray, colours: np.ndarray, trails: np.ndarray, trail_colours: np.ndarray,
               setpoints: np.ndarray) -> None:
        """Apply one frame (m ENU; colours uint8); the caller wraps it in server.atomic()."""
        seen = np.all(np.isfinite(positions), axis=1)
        if seen.any():
            self.points.points = positions[seen].astype(np.float32)
            self.points.colors = colours[seen].astype(np.uint8)
            self.points.visible = True
        floor = np.column_stack([setpoints[:, 0], setpoints[:, 1], np.full(len(setpoints), 0.01)])
        self.setpoints.points = floor.astype(np.float32)
        self.setpoints.colors = colours.astype(np.uint8)
        self.setpoints.visible = True
        _set_segments(self.trails, trails.astype(np.float32), trail_colours)

    def update_labels(self, positions: np.ndarray) -> None:
        """Move each vehicle's label just above it (a DOM update: the caller does it at a low rate)."""
        for label, p in zip(self.labels.values(), positions, strict=True):
            if np.all(np.isfinite(p)):
                label.position = (float(p[0]), float(p[1]), float(p[2]) + 0.2)
                label.visible = True


def _set_segments(handle: viser.LineSegmentsHandle, points: np.ndarray, colours: np.ndarray | None) -> None:
    if points.shape[0] == 0:
        handle.visible = False
        return
    handle.points = points
    if colours is not None:
        handle.colors = colours
    handle.visible = True
