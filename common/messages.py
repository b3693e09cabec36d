"""Wire messages: typed, versioned, msgpack-encoded, validated on decode.

Every message carries `stamp` (s, the time of the event it describes, on the bus clock), `seq` (per
publisher and topic, from 0) and `boot` (a random id of the publishing instance, so a restarted
publisher's sequence numbers are not mistaken for duplicates). The bus fills seq and boot.

Wire layout: a msgpack map {"t": type name, "v": schema version, "stamp", "seq", "boot", fields...}.
Vectors are msgpack arrays of floats. Units are SI; frames ENU (world) and FLU (body).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar, TypeVar

import msgpack

from common.errors import MessageError

SCHEMA_VERSION = 1

# Field kinds used by the validator: ("f",) float, ("i",) int, ("b",) bool, ("s",) str,
# ("vf", n) float vector of length n (n = -1: any length), ("vi", -1) int list, ("vb", -1) bool list,
# ("di",) dict str -> int.
_HEADER = ("stamp", "seq", "boot")


@dataclass(slots=True)
class Message:
    TYPE: ClassVar[str] = ""
    SPEC: ClassVar[dict[str, tuple[Any, ...]]] = {}
    stamp: float
    seq: int = field(default=0, kw_only=True)
    boot: int = field(default=0, kw_only=True)


@dataclass(slots=True)
class TruthState(Message):
    """True vehicle state from the plant. position m ENU; velocity m/s ENU; attitude rad
    [roll, pitch, yaw] (ZYX Euler, body FLU); rates rad/s [roll, pitch, yaw] Euler-angle rates."""

    TYPE: ClassVar[str] = "truth"
    SPEC: ClassVar[dict[str, tuple[Any, ...]]] = {
        "position": ("vf", 3), "velocity": ("vf", 3), "attitude": ("vf", 3), "rates": ("vf", 3),
    }
    position: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    velocity: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    attitude: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    rates: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])


@dataclass(slots=True)
class ImuSample(Message):
    """Attitude estimate of the autopilot's IMU. attitude rad [roll, pitch, yaw]; rates rad/s."""

    TYPE: ClassVar[str] = "imu"
    SPEC: ClassVar[dict[str, tuple[Any, ...]]] = {"attitude": ("vf", 3), "rates": ("vf", 3)}
    attitude: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    rates: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])


@dataclass(slots=True)
class RangeSet(Message):
    """One round of two-way ranges. ranges m (0.0 where not valid); valid: a range was obtained;
    nlos: the emulator's ground truth that the anchor is occluded (for display and evaluation only)."""

    TYPE: ClassVar[str] = "ranges"
    SPEC: ClassVar[dict[str, tuple[Any, ...]]] = {
        "anchor_ids": ("vi", -1), "ranges": ("vf", -1), "valid": ("vb", -1), "nlos": ("vb", -1),
    }
    anchor_ids: list[int] = field(default_factory=list)
    ranges: list[float] = field(default_factory=list)
    valid: list[bool] = field(default_factory=list)
    nlos: list[bool] = field(default_factory=list)

    def check(self) -> None:
        n = len(self.anchor_ids)
        if not (len(self.ranges) == len(self.valid) == len(self.nlos) == n):
            raise MessageError("bad_shape", "ranges: anchor_ids, ranges, valid, nlos differ in length")
        if any(r < 0 for r in self.ranges):
            raise MessageError("bad_value", "ranges: negative range")


@dataclass(slots=True)
class UwbFix(Message):
    """A multilaterated tag position, m ENU. n_used anchors went into it (0 for a failed fix that the
    Pozyx behaviour publishes as zeros); residual_rms m; filtered: output of the moving median."""

    TYPE: ClassVar[str] = "fix"
    SPEC: ClassVar[dict[str, tuple[Any, ...]]] = {
        "position": ("vf", 3), "n_used": ("i",), "residual_rms": ("f",), "filtered": ("b",),
    }
    position: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    n_used: int = 0
    residual_rms: float = 0.0
    filtered: bool = False


@dataclass(slots=True)
class Estimate(Message):
    """State estimate. state: the 10-state of common.model; covariance: 10x10 row-major;
    innovation: y - C x_pred over [phi, theta, psi, x, y]; nis: its R^-1-weighted squared norm for
    the MCC kernel (or S^-1 for the gate); mcc_weight: L_k (1 for the KF); accepted: the gate let
    the fix in; fix_stamp: stamp of the fix this update used (for latency), -1 for none."""

    TYPE: ClassVar[str] = "estimate"
    SPEC: ClassVar[dict[str, tuple[Any, ...]]] = {
        "estimator": ("s",), "state": ("vf", 10), "covariance": ("vf", 100), "innovation": ("vf", 5),
        "nis": ("f",), "mcc_weight": ("f",), "trace_p": ("f",), "accepted": ("b",), "fix_stamp": ("f",),
    }
    estimator: str = "kf"
    state: list[float] = field(default_factory=lambda: [0.0] * 10)
    covariance: list[float] = field(default_factory=lambda: [0.0] * 100)
    innovation: list[float] = field(default_factory=lambda: [0.0] * 5)
    nis: float = 0.0
    mcc_weight: float = 1.0
    trace_p: float = 0.0
    accepted: bool = True
    fix_stamp: float = -1.0


@dataclass(slots=True)
class Command(Message):
    """Inner-loop set-points u = [roll rad, pitch rad, yaw rate rad/s] after saturation."""

    TYPE: ClassVar[str] = "cmd"
    SPEC: ClassVar[dict[str, tuple[Any, ...]]] = {"u": ("vf", 3), "saturated": ("b",), "fix_stamp": ("f",)}
    u: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    saturated: bool = False
    fix_stamp: float = -1.0


@dataclass(slots=True)
class Setpoint(Message):
    """Reference r = [x m, y m, psi rad] (ENU)."""

    TYPE: ClassVar[str] = "setpoint"
    SPEC: ClassVar[dict[str, tuple[Any, ...]]] = {"reference": ("vf", 3)}
    reference: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])


@dataclass(slots=True)
class AnchorCommand(Message):
    """Set one anchor's NLOS state: occluded on/off, bias m (>= 0), spread m (>= 0), extra dropout
    probability in [0, 1], heavy_tail: draw the NLOS excess from a Student-t instead of a Gaussian."""

    TYPE: ClassVar[str] = "anchor_cmd"
    SPEC: ClassVar[dict[str, tuple[Any, ...]]] = {
        "anchor_id": ("i",), "occluded": ("b",), "nlos_bias": ("f",), "nlos_spread": ("f",),
        "nlos_dropout": ("f",), "heavy_tail": ("b",),
    }
    anchor_id: int = 0
    occluded: bool = False
    nlos_bias: float = 0.5
    nlos_spread: float = 0.3
    nlos_dropout: float = 0.3
    heavy_tail: bool = False

    def check(self) -> None:
        if self.nlos_bias < 0 or self.nlos_spread < 0:
            raise MessageError("bad_value", "anchor_cmd: nlos_bias and nlos_spread must be >= 0")
        if not 0.0 <= self.nlos_dropout <= 1.0:
            raise MessageError("bad_value", "anchor_cmd: nlos_dropout must be in [0, 1]")


@dataclass(slots=True)
class EstimatorCommand(Message):
    """Switch estimator kind ("kf", "mcc_kf", "gated_kf"), set sigma (> 0), optionally reset."""

    TYPE: ClassVar[str] = "estimator_cmd"
    SPEC: ClassVar[dict[str, tuple[Any, ...]]] = {"kind": ("s",), "sigma": ("f",), "reset": ("b",)}
    kind: str = "mcc_kf"
    sigma: float = 3.0
    reset: bool = False

    def check(self) -> None:
        if self.kind not in ("kf", "mcc_kf", "gated_kf"):
            raise MessageError("bad_value", f"estimator_cmd: unknown kind {self.kind!r}")
        if self.sigma <= 0:
            raise MessageError("bad_value", "estimator_cmd: sigma must be > 0")


@dataclass(slots=True)
class LinkCommand(Message):
    """Set the emulated link of `service`'s subscription to `topic`: delay s, jitter s (std of a
    truncated Gaussian added to the delay), loss probability in [0, 1]."""

    TYPE: ClassVar[str] = "link_cmd"
    SPEC: ClassVar[dict[str, tuple[Any, ...]]] = {
        "service": ("s",), "topic": ("s",), "delay": ("f",), "jitter": ("f",), "loss": ("f",),
    }
    service: str = ""
    topic: str = ""
    delay: float = 0.0
    jitter: float = 0.0
    loss: float = 0.0

    def check(self) -> None:
        if self.delay < 0 or self.jitter < 0:
            raise MessageError("bad_value", "link_cmd: delay and jitter must be >= 0")
        if not 0.0 <= self.loss <= 1.0:
            raise MessageError("bad_value", "link_cmd: loss must be in [0, 1]")


@dataclass(slots=True)
class AnchorLayout(Message):
    """The UWB service's anchors, published about once a second: positions m ENU (3 per anchor,
    flattened), and each anchor's NLOS settings."""

    TYPE: ClassVar[str] = "anchors"
    SPEC: ClassVar[dict[str, tuple[Any, ...]]] = {
        "anchor_ids": ("vi", -1), "positions": ("vf", -1), "occluded": ("vb", -1),
        "nlos_bias": ("vf", -1), "nlos_spread": ("vf", -1), "nlos_dropout": ("vf", -1),
    }
    anchor_ids: list[int] = field(default_factory=list)
    positions: list[float] = field(default_factory=list)
    occluded: list[bool] = field(default_factory=list)
    nlos_bias: list[float] = field(default_factory=list)
    nlos_spread: list[float] = field(default_factory=list)
    nlos_dropout: list[float] = field(default_factory=list)

    def check(self) -> None:
        n = len(self.anchor_ids)
        if len(self.positions) != 3 * n:
            raise MessageError("bad_shape", "anchors: positions must hold 3 floats per anchor")
        if not (len(self.occluded) == len(self.nlos_bias) == len(self.nlos_spread)
                == len(self.nlos_dropout) == n):
            raise MessageError("bad_shape", "anchors: per-anchor lists differ in length")


@dataclass(slots=True)
class ServiceHealth(Message):
    """A service's counters: messages received and published, and dropped messages keyed
    "topic/reason"; plus a free-form state string (the estimator's kind, say)."""

    TYPE: ClassVar[str] = "health"
    SPEC: ClassVar[dict[str, tuple[Any, ...]]] = {
        "service": ("s",), "received": ("i",), "published": ("i",), "dropped": ("di",), "state": ("s",),
    }
    service: str = ""
    received: int = 0
    published: int = 0
    dropped: dict[str, int] = field(default_factory=dict)
    state: str = ""


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.TYPE: cls
    for cls in (TruthState, ImuSample, RangeSet, UwbFix, Estimate, Command, Setpoint, AnchorCommand,
                EstimatorCommand, LinkCommand, AnchorLayout, ServiceHealth)
}

M = TypeVar("M", bound=Message)


def encode(msg: Message) -> bytes:
    """msgpack bytes of `msg` (its seq and boot as set)."""
    body: dict[str, Any] = {"t": msg.TYPE, "v": SCHEMA_VERSION, "stamp": msg.stamp, "seq": msg.seq,
                            "boot": msg.boot}
    for name in msg.SPEC:
        body[name] = getattr(msg, name)
    return msgpack.packb(body, use_bin_type=True)


def _finite(x: Any) -> bool:
    return isinstance(x, float) and math.isfinite(x)


def _check_field(type_name: str, name: str, kind: tuple[Any, ...], value: Any) -> Any:
    """Validate one field and return it normalised (ints accepted where floats are expected)."""
    tag = kind[0]
    where = f"{type_name}.{name}"
    if tag == "f":
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise MessageError("bad_type", f"{where} must be a number, got {type(value).__name__}")
        value = float(value)
        if not math.isfinite(value):
            raise MessageError("non_finite", f"{where} is {value}")
        return value
    if tag == "i":
        if isinstance(value, bool) or not isinstance(value, int):
            raise MessageError("bad_type", f"{where} must be an integer, got {type(value).__name__}")
        return value
    if tag == "b":
        if not isinstance(value, bool):
            raise MessageError("bad_type", f"{where} must be a bool, got {type(value).__name__}")
        return value
    if tag == "s":
        if not isinstance(value, str):
            raise MessageError("bad_type", f"{where} must be a string, got {type(value).__name__}")
        return value
    if tag == "di":
        if not isinstance(value, dict) or not all(
            isinstance(k, str) and isinstance(v, int) and not isinstance(v, bool) for k, v in value.items()
        ):
            raise MessageError("bad_type", f"{where} must map strings to integers")
        return value
    # Lists.
    if not isinstance(value, list):
        raise MessageError("bad_type", f"{where} must be a list, got {type(value).__name__}")
    n = kind[1]
    if n >= 0 and len(value) != n:
        raise MessageError("bad_shape", f"{where} must have {n} elements, got {len(value)}")
    if tag == "vf":
        out = []
        for v in value:
            if isinstance(v, float):
                if not math.isfinite(v):
                    raise MessageError("non_finite", f"{where} holds {v}")
                out.append(v)
            elif isinstance(v, int) and not isinstance(v, bool):
                out.append(float(v))
            else:
                raise MessageError("bad_type", f"{where} must hold numbers, got {type(v).__name__}")
        return out
    if tag == "vi":
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
            raise MessageError("bad_type", f"{where} must hold integers")
        return value
    if tag == "vb":
        if not all(isinstance(v, bool) for v in value):
            raise MessageError("bad_type", f"{where} must hold bools")
        return value
    raise AssertionError(f"unknown field kind {kind!r}")


def decode(payload: bytes, expected: type[M]) -> M:
    """Decode and validate `payload` as a message of type `expected`.

    Raises MessageError with a reason among: garbage, wrong_type, wrong_version, missing_field,
    unknown_field, bad_type, bad_shape, non_finite, bad_value.
    """
    try:
        body = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated exception types on garbage
        raise MessageError("garbage", f"not msgpack ({type(exc).__name__})") from None
    if not isinstance(body, dict):
        raise MessageError("garbage", f"top level is {type(body).__name__}, not a map")
    if body.get("t") != expected.TYPE:
        raise MessageError("wrong_type", f"expected {expected.TYPE!r}, got {body.get('t')!r}")
    if body.get("v") != SCHEMA_VERSION:
        raise MessageError("wrong_version", f"{expected.TYPE}: schema {body.get('v')!r}, expected {SCHEMA_VERSION}")
    names = ("t", "v", *_HEADER, *expected.SPEC)
    extra = set(body) - set(names)
    if extra:
        raise MessageError("unknown_field", f"{expected.TYPE}: unexpected fields {sorted(map(str, extra))}")
    kwargs: dict[str, Any] = {}
    for name in (*_HEADER, *expected.SPEC):
        if name not in body:
            raise MessageError("missing_field", f"{expected.TYPE}.{name} is missing")
    kwargs["stamp"] = _check_field(expected.TYPE, "stamp", ("f",), body["stamp"])
    seq = _check_field(expected.TYPE, "seq", ("i",), body["seq"])
    boot = _check_field(expected.TYPE, "boot", ("i",), body["boot"])
    if seq < 0:
        raise MessageError("bad_value", f"{expected.TYPE}.seq is negative")
    for name, kind in expected.SPEC.items():
        kwargs[name] = _check_field(expected.TYPE, name, kind, body[name])
    msg = expected(**kwargs, seq=seq, boot=boot)
    check = getattr(msg, "check", None)
    if check is not None:
        check()
    return msg


def field_names(cls: type[Message]) -> list[str]:
    """All field names of a message class, header first."""
    return [f.name for f in fields(cls)]
