"""What a recording shows in Foxglove: JSON schemas and the views derived from the wire messages.

Two families of channels sit beside the raw wire channels of a recording (flight.mcap_io):
- Foxglove's well-known schemas, which Foxglove's 3D panel draws with no set-up: `foxglove.PoseInFrame`
  (true and estimated pose), `foxglove.FrameTransforms` (world -> body and world -> estimate) and
  `foxglove.SceneUpdate` (anchors as spheres, the ranges as rays from the tag to each anchor). The
  schemas below are written from Foxglove's published definitions of these messages (JSON encoding:
  times as {sec, nsec}; every field required); the parts of SceneEntity this project never fills
  (arrows, cubes, cylinders, triangles, texts, models) are arrays of objects, left empty.
- JSON-schema channels of this project (`uwbquad.*`) for ranges, fixes, per-service health and
  commands, with each field's unit in its description, so the plot panel's axes are readable.

Frames: "world" is ENU (m), "body" is the vehicle's true FLU frame, "estimate" the estimated one
(x, y and yaw estimated; z and roll/pitch from the truth and the IMU where known, else 0).
A fleet's recording names each vehicle's views apart (FoxgloveViews(vehicle=...)): channels
"/<vehicle>/pose/true", ..., frames "<vehicle>/body" and "<vehicle>/estimate" under the shared "world".
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from typing import Any

from uwbquad.common.messages import (
    AnchorLayout,
    Command,
    Estimate,
    ImuSample,
    Message,
    RangeSet,
    ServiceHealth,
    TruthState,
    UwbFix,
)
from uwbquad.common.model import PSI, X, Y

WORLD, BODY, ESTIMATE_FRAME = "world", "body", "estimate"

# --- Foxglove's well-known schemas (JSON Schema, written from their published definitions) ---

_TIME = {"type": "object", "title": "time", "description": "seconds and nanoseconds",
         "properties": {"sec": {"type": "integer", "minimum": 0},
                        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
         "required": ["sec", "nsec"]}
_DURATION = {"type": "object", "title": "duration",
             "properties": {"sec": {"type": "integer"},
                            "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
             "required": ["sec", "nsec"]}


def _xyz(title: str, what: str) -> dict[str, Any]:
    return {"type": "object", "title": title, "description": what,
            "properties": {k: {"type": "number"} for k in "xyz"}, "required": list("xyz")}


_VECTOR3 = _xyz("foxglove.Vector3", "a vector in 3D space")
_POINT3 = _xyz("foxglove.Point3", "a point in 3D space")
_QUATERNION = {"type": "object", "title": "foxglove.Quaternion", "description": "a rotation (x, y, z, w)",
               "properties": {k: {"type": "number"} for k in "xyzw"}, "required": list("xyzw")}
_POSE = {"type": "object", "title": "foxglove.Pose", "description": "position and orientation",
         "properties": {"position": _VECTOR3, "orientation": _QUATERNION}, "required": ["position", "orientation"]}
_COLOR = {"type": "object", "title": "foxglove.Color", "description": "RGBA, each in [0, 1]",
          "properties": {k: {"type": "number", "minimum": 0, "maximum": 1} for k in "rgba"},
          "required": list("rgba")}
_KEY_VALUE = {"type": "object", "title": "foxglove.KeyValuePair",
              "properties": {"key": {"type": "string"}, "value": {"type": "string"}}, "required": ["key", "value"]}
_SPHERE = {"type": "object", "title": "foxglove.SpherePrimitive",
           "properties": {"pose": _POSE, "size": _VECTOR3, "color": _COLOR}, "required": ["pose", "size", "color"]}
_LINE = {"type": "object", "title": "foxglove.LinePrimitive",
         "properties": {
             "type": {"title": "foxglove.LineType", "oneOf": [
                 {"title": "LINE_STRIP", "const": 0}, {"title": "LINE_LOOP", "const": 1},
                 {"title": "LINE_LIST", "const": 2}]},
             "pose": _POSE, "thickness": {"type": "number", "minimum": 0}, "scale_invariant": {"type": "boolean"},
             "points": {"type": "array", "items": _POINT3}, "color": _COLOR,
             "colors": {"type": "array", "items": _COLOR},
             "indices": {"type": "array", "items": {"type": "integer", "minimum": 0}}},
         "required": ["type", "pose", "thickness", "scale_invariant", "points", "color", "colors", "indices"]}
_UNUSED = {"type": "array", "items": {"type": "object"}}
_ENTITY = {"type": "object", "title": "foxglove.SceneEntity",
           "properties": {
               "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"},
               "lifetime": _DURATION, "frame_locked": {"type": "boolean"},
               "metadata": {"type": "array", "items": _KEY_VALUE},
               "arrows": _UNUSED, "cubes": _UNUSED, "spheres": {"type": "array", "items": _SPHERE},
               "cylinders": _UNUSED, "lines": {"type": "array", "items": _LINE}, "triangles": _UNUSED,
               "texts": _UNUSED, "models": _UNUSED},
           "required": ["timestamp", "frame_id", "id", "lifetime", "frame_locked", "metadata", "arrows", "cubes",
                        "spheres", "cylinders", "lines", "triangles", "texts", "models"]}
_DELETION = {"type": "object", "title": "foxglove.SceneEntityDeletion",
             "properties": {"timestamp": _TIME,
                            "type": {"oneOf": [{"title": "MATCHING_ID", "const": 0}, {"title": "ALL", "const": 1}]},
                            "id": {"type": "string"}},
             "required": ["timestamp", "type", "id"]}
_TRANSFORM = {"type": "object", "title": "foxglove.FrameTransform",
              "properties": {"timestamp": _TIME, "parent_frame_id": {"type": "string"},
                             "child_frame_id": {"type": "string"}, "translation": _VECTOR3, "rotation": _QUATERNION},
              "required": ["timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"]}

FOXGLOVE_SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.PoseInFrame": {
        "title": "foxglove.PoseInFrame", "description": "A timestamped pose in a reference frame",
        "type": "object",
        "properties": {"timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE},
        "required": ["timestamp", "frame_id", "pose"]},
    "foxglove.FrameTransforms": {
        "title": "foxglove.FrameTransforms", "description": "An array of frame transforms", "type": "object",
        "properties": {"transforms": {"type": "array", "items": _TRANSFORM}}, "required": ["transforms"]},
    "foxglove.SceneUpdate": {
        "title": "foxglove.SceneUpdate", "description": "An update to the entities displayed in a 3D scene",
        "type": "object",
        "properties": {"deletions": {"type": "array", "items": _DELETION},
                       "entities": {"type": "array", "items": _ENTITY}},
        "required": ["deletions", "entities"]},
}

# --- This project's JSON-schema channels: units in the descriptions ---


def _num(desc: str) -> dict[str, Any]:
    return {"type": "number", "description": desc}


def _vec(desc: str, n: int = 3) -> dict[str, Any]:
    return {"type": "array", "items": {"type": "number"}, "minItems": n, "maxItems": n, "description": desc}


def _obj(title: str, desc: str, props: dict[str, dict[str, Any]]) -> dict[str, Any]:
    props = {"stamp": _num("bus time of the event, s"), **props}
    return {"title": title, "description": desc, "type": "object", "properties": props, "required": list(props)}


PROJECT_SCHEMAS: dict[str, dict[str, Any]] = {
    "uwbquad.Ranges": _obj("uwbquad.Ranges", "one round of UWB two-way ranges", {
        "anchor_ids": {"type": "array", "items": {"type": "integer"}, "description": "anchor ids"},
        "ranges": {"type": "array", "items": {"type": "number"}, "description": "range to each anchor, m (0: none)"},
        "valid": {"type": "array", "items": {"type": "boolean"}, "description": "a range was obtained"},
        "nlos": {"type": "array", "items": {"type": "boolean"},
                 "description": "anchor occluded (emulator's ground truth, for evaluation only)"}}),
    "uwbquad.Fix": _obj("uwbquad.Fix", "a multilaterated UWB tag position", {
        "x": _num("fix east, m (ENU world)"), "y": _num("fix north, m"), "z": _num("fix up, m"),
        "n_used": {"type": "integer", "description": "anchors used, count (0: failed fix)"},
        "residual_rms": _num("RMS of the range residuals, m"),
        "filtered": {"type": "boolean", "description": "output of the moving median"}}),
    "uwbquad.Health": _obj("uwbquad.Health", "one service's counters", {
        "service": {"type": "string", "description": "service name"},
        "received": {"type": "integer", "description": "payloads received, count"},
        "published": {"type": "integer", "description": "messages published, count"},
        "dropped": {"type": "object", "additionalProperties": {"type": "integer"},
                    "description": "dropped messages per 'topic/reason', count"},
        "state": {"type": "string", "description": "free-form state (the estimator's kind and sigma)"}}),
    "uwbquad.Command": _obj("uwbquad.Command", "inner-loop set-points after saturation", {
        "u_phi": _num("roll command, rad"), "u_theta": _num("pitch command, rad"),
        "u_psidot": _num("yaw-rate command, rad/s"),
        "saturated": {"type": "boolean", "description": "a command hit its limit"},
        "fix_stamp": _num("stamp of the fix the command was computed from, s (-1: none)")}),
    "uwbquad.Estimate": _obj("uwbquad.Estimate", "the estimator's output, the paper's 10-state", {
        "estimator": {"type": "string", "description": "estimator kind"},
        "x": _num("estimated east, m"), "y": _num("estimated north, m"), "psi": _num("estimated yaw, rad"),
        "x_dot": _num("estimated east velocity, m/s"), "y_dot": _num("estimated north velocity, m/s"),
        "mcc_weight": _num("MCC weight L_k of eq. 13, 1 (1 for the KF)"),
        "nis": _num("weighted squared innovation norm, 1"), "trace_p": _num("trace of P, mixed units"),
        "accepted": {"type": "boolean", "description": "the update took the fix in"}}),
}


def schema_bytes(name: str) -> bytes:
    """The JSON schema `name` (a key of FOXGLOVE_SCHEMAS or PROJECT_SCHEMAS) as MCAP schema data."""
    schema = FOXGLOVE_SCHEMAS.get(name) or PROJECT_SCHEMAS[name]
    return json.dumps(schema, sort_keys=True).encode()


# --- Conversions ---


_MAX_NS = 2**64 - 1  # MCAP times are uint64


def stamp_ns(stamp: float) -> int:
    """Bus time (s) as MCAP nanoseconds, clamped to MCAP's unsigned 64 bits (a time before 0 is 0; a
    forged stamp past 2**64 ns, such as 1e308 s, the last ns, where it would stop the recorder)."""
    ns = stamp * 1e9
    return max(0, round(ns)) if ns < _MAX_NS else _MAX_NS


def _time(stamp: float) -> dict[str, int]:
    ns = stamp_ns(stamp)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def quaternion(roll: float, pitch: float, yaw: float) -> dict[str, float]:
    """Unit quaternion (x, y, z, w) of ZYX Euler angles (rad): R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return {"x": sr * cp * cy - cr * sp * sy, "y": cr * sp * cy + sr * cp * sy,
            "z": cr * cp * sy - sr * sp * cy, "w": cr * cp * cy + sr * sp * sy}


def _vec3(p: list[float] | tuple[float, ...]) -> dict[str, float]:
    return {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}


_OCCLUDED = {"r": 0.9, "g": 0.3, "b": 0.1, "a": 1.0}  # anchor colours
_CLEAR = {"r": 0.1, "g": 0.5, "b": 0.9, "a": 1.0}
_IDENTITY = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def _entity(stamp: float, eid: str, *, spheres: Sequence[Any] = (), lines: Sequence[Any] = ()) -> dict[str, Any]:
    return {"timestamp": _time(stamp), "frame_id": WORLD, "id": eid, "lifetime": {"sec": 0, "nsec": 0},
            "frame_locked": False, "metadata": [], "arrows": [], "cubes": [], "spheres": list(spheres),
            "cylinders": [], "lines": list(lines), "triangles": [], "texts": [], "models": []}


class FoxgloveViews:
    """Turns wire messages into Foxglove-view messages: `views(topic, msg)` gives (channel, schema name,
    JSON object) triples. Remembers the latest truth, IMU attitude and anchors, which the estimate's
    pose and the rays need. vehicle: one vehicle of a fleet, whose channels are prefixed "/<vehicle>"
    and whose body and estimate frames "<vehicle>/" ("world" is shared); None: the one vehicle of a
    recording, unprefixed."""

    def __init__(self, vehicle: str | None = None) -> None:
        self._prefix = f"/{vehicle}" if vehicle else ""
        self.body, self.estimate_frame = (f"{vehicle}/{BODY}", f"{vehicle}/{ESTIMATE_FRAME}") if vehicle \
            else (BODY, ESTIMATE_FRAME)
        self.truth: TruthState | None = None
        self.attitude = (0.0, 0.0)
        self.anchors: dict[int, tuple[float, float, float]] = {}
        self._convert: dict[type[Message], Callable[[Any], list[tuple[str, str, dict[str, Any]]]]] = {
            TruthState: self._truth, ImuSample: self._imu, Estimate: self._estimate, AnchorLayout: self._anchors,
            RangeSet: self._ranges, UwbFix: self._fix, Command: self._cmd, ServiceHealth: self._health}

    def views(self, msg: Message) -> list[tuple[str, str, dict[str, Any]]]:
        convert = self._convert.get(type(msg))
        if convert is None:
            return []
        views = convert(msg)
        return [(self._prefix + c, schema, obj) for c, schema, obj in views] if self._prefix else views

    def _truth(self, m: TruthState) -> list[tuple[str, str, dict[str, Any]]]:
        self.truth = m
        q = quaternion(*m.attitude)
        return [
            ("/pose/true", "foxglove.PoseInFrame",
             {"timestamp": _time(m.stamp), "frame_id": WORLD,
              "pose": {"position": _vec3(m.position), "orientation": q}}),
            ("/tf", "foxglove.FrameTransforms", {"transforms": [
                {"timestamp": _time(m.stamp), "parent_frame_id": WORLD, "child_frame_id": self.body,
                 "translation": _vec3(m.position), "rotation": q}]}),
        ]

    def _imu(self, m: ImuSample) -> list[tuple[str, str, dict[str, Any]]]:
        self.attitude = (m.attitude[0], m.attitude[1])
        return []

    def _estimate(self, m: Estimate) -> list[tuple[str, str, dict[str, Any]]]:
        s = m.state
        z = self.truth.position[2] if self.truth is not None else 0.0
        position = {"x": s[X], "y": s[Y], "z": z}
        q = quaternion(self.attitude[0], self.attitude[1], s[PSI])
        return [
            ("/pose/estimate", "foxglove.PoseInFrame",
             {"timestamp": _time(m.stamp), "frame_id": WORLD, "pose": {"position": position, "orientation": q}}),
            ("/tf", "foxglove.FrameTransforms", {"transforms": [
                {"timestamp": _time(m.stamp), "parent_frame_id": WORLD, "child_frame_id": self.estimate_frame,
                 "translation": position, "rotation": q}]}),
            ("/estimate", "uwbquad.Estimate",
             {"stamp": m.stamp, "estimator": m.estimator, "x": s[X], "y": s[Y], "psi": s[PSI], "x_dot": s[X + 1],
              "y_dot": s[Y + 1], "mcc_weight": m.mcc_weight, "nis": m.nis, "trace_p": m.trace_p,
              "accepted": m.accepted}),
        ]

    def _anchors(self, m: AnchorLayout) -> list[tuple[str, str, dict[str, Any]]]:
        self.anchors = {a: tuple(m.positions[3 * i:3 * i + 3]) for i, a in enumerate(m.anchor_ids)}  # type: ignore[misc]
        spheres = [{"pose": {"position": _vec3(p), "orientation": _IDENTITY["orientation"]},
                    "size": {"x": 0.2, "y": 0.2, "z": 0.2},
                    "color": _OCCLUDED if occ else _CLEAR}
                   for p, occ in zip(self.anchors.values(), m.occluded, strict=True)]
        return [("/scene/anchors", "foxglove.SceneUpdate",
                 {"deletions": [], "entities": [_entity(m.stamp, "anchors", spheres=spheres)]})]

    def _ranges(self, m: RangeSet) -> list[tuple[str, str, dict[str, Any]]]:
        out: list[tuple[str, str, dict[str, Any]]] = [("/uwb/ranges", "uwbquad.Ranges", {
            "stamp": m.stamp, "anchor_ids": m.anchor_ids, "ranges": m.ranges, "valid": m.valid, "nlos": m.nlos})]
        if self.truth is not None and self.anchors:
            tag = _vec3(self.truth.position)
            points, colors = [], []
            for a, ok, nlos in zip(m.anchor_ids, m.valid, m.nlos, strict=True):
                if ok and a in self.anchors:
                    points += [tag, _vec3(self.anchors[a])]
                    c = {"r": 0.9, "g": 0.2, "b": 0.2, "a": 0.8} if nlos else {"r": 0.2, "g": 0.8, "b": 0.3, "a": 0.8}
                    colors += [c, c]
            line = {"type": 2, "pose": _IDENTITY, "thickness": 0.02, "scale_invariant": False, "points": points,
                    "color": {"r": 0.2, "g": 0.8, "b": 0.3, "a": 0.8}, "colors": colors, "indices": []}
            out.append(("/scene/rays", "foxglove.SceneUpdate",
                        {"deletions": [], "entities": [_entity(m.stamp, "rays", lines=[line])]}))
        return out

    def _fix(self, m: UwbFix) -> list[tuple[str, str, dict[str, Any]]]:
        return [("/uwb/fix", "uwbquad.Fix", {
            "stamp": m.stamp, "x": m.position[0], "y": m.position[1], "z": m.position[2], "n_used": m.n_used,
            "residual_rms": m.residual_rms, "filtered": m.filtered})]

    def _cmd(self, m: Command) -> list[tuple[str, str, dict[str, Any]]]:
        return [("/cmd", "uwbquad.Command", {
            "stamp": m.stamp, "u_phi": m.u[0], "u_theta": m.u[1], "u_psidot": m.u[2], "saturated": m.saturated,
            "fix_stamp": m.fix_stamp})]

    def _health(self, m: ServiceHealth) -> list[tuple[str, str, dict[str, Any]]]:
        return [(f"/health/{m.service}", "uwbquad.Health", {
            "stamp": m.stamp, "service": m.service, "received": m.received, "published": m.published,
            "dropped": m.dropped, "state": m.state})]
