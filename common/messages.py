"""Wire messages: typed, versioned, msgpack-encoded, validated on decode.

Every message carries `stamp` (s, the time of the event it describes, on the bus clock), `seq` (per
publisher and topic, from 0) and `boot` (a random id of the publishing instance, so a restarted
publisher's sequence numbers are not mistaken for duplicates). The bus fills seq and boot.

Wire layout: a msgpack map {"t": type name, "v": schema version, "stamp", "seq", "boot", fields...}.
Vectors are msgpack arrays of floats. Units are SI; frames ENU (world) and FLU (body). Structs are
msgspec's, so decoding and most validation (types, lengths, finiteness, unknown fields) happen in C;
cross-field rules live in each message's check().
"""

from __future__ import annotations

import re
from typing import Annotated, Any, ClassVar, TypeVar

import msgspec

from uwbquad.common.errors import MessageError
from uwbquad.common.vocabulary import EstimatorKind

SCHEMA_VERSION = 1

_FLOAT_MAX = 1.7976931348623157e308
# A finite float: NaN and +-inf fail these bounds, so msgspec rejects them while decoding.
Finite = Annotated[float, msgspec.Meta(ge=-_FLOAT_MAX, le=_FLOAT_MAX)]
Seq = Annotated[int, msgspec.Meta(ge=0)]
Vec3 = Annotated[list[Finite], msgspec.Meta(min_length=3, max_length=3)]
Vec5 = Annotated[list[Finite], msgspec.Meta(min_length=5, max_length=5)]
Vec10 = Annotated[list[Finite], msgspec.Meta(min_length=10, max_length=10)]
Vec100 = Annotated[list[Finite], msgspec.Meta(min_length=100, max_length=100)]


def _zeros3() -> list[float]:
    return [0.0, 0.0, 0.0]


class Message(msgspec.Struct, kw_only=True, tag_field="t", forbid_unknown_fields=True):
    """Base of every message. `v` is the schema version of the sender."""

    TYPE: ClassVar[str] = ""
    stamp: Finite
    seq: Seq = 0
    boot: int = 0
    v: int = SCHEMA_VERSION


class TruthState(Message, tag="truth"):
    """True vehicle state from the plant. position m ENU; velocity m/s ENU; attitude rad
    [roll, pitch, yaw] (ZYX Euler, body FLU); rates rad/s [roll, pitch, yaw] Euler-angle rates."""

    TYPE: ClassVar[str] = "truth"
    position: Vec3 = msgspec.field(default_factory=_zeros3)
    velocity: Vec3 = msgspec.field(default_factory=_zeros3)
    attitude: Vec3 = msgspec.field(default_factory=_zeros3)
    rates: Vec3 = msgspec.field(default_factory=_zeros3)


class ImuSample(Message, tag="imu"):
    """Attitude estimate of the autopilot's IMU. attitude rad [roll, pitch, yaw]; rates rad/s."""

    TYPE: ClassVar[str] = "imu"
    attitude: Vec3 = msgspec.field(default_factory=_zeros3)
    rates: Vec3 = msgspec.field(default_factory=_zeros3)


class RangeSet(Message, tag="ranges"):
    """One round of two-way ranges. ranges m (0.0 where not valid); valid: a range was obtained;
    nlos: the emulator's ground truth that the anchor is occluded (for display and evaluation only)."""

    TYPE: ClassVar[str] = "ranges"
    anchor_ids: list[int] = msgspec.field(default_factory=list)
    ranges: list[Finite] = msgspec.field(default_factory=list)
    valid: list[bool] = msgspec.field(default_factory=list)
    nlos: list[bool] = msgspec.field(default_factory=list)

    def check(self) -> None:
        n = len(self.anchor_ids)
        if not (len(self.ranges) == len(self.valid) == len(self.nlos) == n):
            raise MessageError("bad_shape", "ranges: anchor_ids, ranges, valid, nlos differ in length")
        if any(r < 0 for r in self.ranges):
            raise MessageError("bad_value", "ranges: negative range")


class UwbFix(Message, tag="fix"):
    """A multilaterated tag position, m ENU. n_used anchors went into it (0 for a failed fix that the
    Pozyx behaviour publishes as zeros); residual_rms m; filtered: output of the moving median."""

    TYPE: ClassVar[str] = "fix"
    position: Vec3 = msgspec.field(default_factory=_zeros3)
    n_used: int = 0
    residual_rms: Finite = 0.0
    filtered: bool = False


class Estimate(Message, tag="estimate"):
    """State estimate. state: the 10-state of common.model; covariance: 10x10 row-major;
    innovation: y - C x_pred over [phi, theta, psi, x, y]; nis: its R^-1-weighted squared norm for
    the MCC kernel (or S^-1 for the gate); mcc_weight: L_k (1 for the KF); accepted: the gate let
    the fix in; fix_stamp: stamp of the fix this update used (for latency), -1 for none."""

    TYPE: ClassVar[str] = "estimate"
    estimator: str = "kf"
    state: Vec10 = msgspec.field(default_factory=lambda: [0.0] * 10)
    covariance: Vec100 = msgspec.field(default_factory=lambda: [0.0] * 100)
    innovation: Vec5 = msgspec.field(default_factory=lambda: [0.0] * 5)
    nis: Finite = 0.0
    mcc_weight: Finite = 1.0
    trace_p: Finite = 0.0
    accepted: bool = True
    fix_stamp: Finite = -1.0


class Command(Message, tag="cmd"):
    """Inner-loop set-points u = [roll rad, pitch rad, yaw rate rad/s] after saturation."""

    TYPE: ClassVar[str] = "cmd"
    u: Vec3 = msgspec.field(default_factory=_zeros3)
    saturated: bool = False
    fix_stamp: Finite = -1.0


class Setpoint(Message, tag="setpoint"):
    """Reference r = [x m, y m, psi rad] (ENU)."""

    TYPE: ClassVar[str] = "setpoint"
    reference: Vec3 = msgspec.field(default_factory=_zeros3)


class AnchorCommand(Message, tag="anchor_cmd"):
    """Set one anchor's NLOS state: occluded on/off, bias m (>= 0), spread m (>= 0), extra dropout
    probability in [0, 1], heavy_tail: draw the NLOS excess from a Student-t instead of a Gaussian."""

    TYPE: ClassVar[str] = "anchor_cmd"
    anchor_id: int = 0
    occluded: bool = False
    nlos_bias: Finite = 0.5
    nlos_spread: Finite = 0.3
    nlos_dropout: Finite = 0.3
    heavy_tail: bool = False

    def check(self) -> None:
        if self.nlos_bias < 0 or self.nlos_spread < 0:
            raise MessageError("bad_value", "anchor_cmd: nlos_bias and nlos_spread must be >= 0")
        if not 0.0 <= self.nlos_dropout <= 1.0:
            raise MessageError("bad_value", "anchor_cmd: nlos_dropout must be in [0, 1]")


class EstimatorCommand(Message, tag="estimator_cmd"):
    """Switch estimator kind ("kf", "mcc_kf", "gated_kf"), set sigma (> 0), optionally reset."""

    TYPE: ClassVar[str] = "estimator_cmd"
    kind: str = "mcc_kf"
    sigma: Finite = 3.0
    reset: bool = False

    def check(self) -> None:
        if self.kind not in set(EstimatorKind):
            raise MessageError("bad_value", f"estimator_cmd: unknown kind {self.kind!r}")
        if self.sigma <= 0:
            raise MessageError("bad_value", "estimator_cmd: sigma must be > 0")


class LinkCommand(Message, tag="link_cmd"):
    """Set the emulated link of `service`'s subscription to `topic`: delay s, jitter s (std of a
    truncated Gaussian added to the delay), loss probability in [0, 1]."""

    TYPE: ClassVar[str] = "link_cmd"
    service: str = ""
    topic: str = ""
    delay: Finite = 0.0
    jitter: Finite = 0.0
    loss: Finite = 0.0

    def check(self) -> None:
        if self.delay < 0 or self.jitter < 0:
            raise MessageError("bad_value", "link_cmd: delay and jitter must be >= 0")
        if not 0.0 <= self.loss <= 1.0:
            raise MessageError("bad_value", "link_cmd: loss must be in [0, 1]")


class AnchorLayout(Message, tag="anchors"):
    """The UWB service's anchors, published about once a second: positions m ENU (3 per anchor,
    flattened), and each anchor's NLOS settings."""

    TYPE: ClassVar[str] = "anchors"
    anchor_ids: list[int] = msgspec.field(default_factory=list)
    positions: list[Finite] = msgspec.field(default_factory=list)
    occluded: list[bool] = msgspec.field(default_factory=list)
    nlos_bias: list[Finite] = msgspec.field(default_factory=list)
    nlos_spread: list[Finite] = msgspec.field(default_factory=list)
    nlos_dropout: list[Finite] = msgspec.field(default_factory=list)

    def check(self) -> None:
        n = len(self.anchor_ids)
        if len(self.positions) != 3 * n:
            raise MessageError("bad_shape", "anchors: positions must hold 3 floats per anchor")
        if not (len(self.occluded) == len(self.nlos_bias) == len(self.nlos_spread)
                == len(self.nlos_dropout) == n):
            raise MessageError("bad_shape", "anchors: per-anchor lists differ in length")


class ServiceHealth(Message, tag="health"):
    """A service's counters: messages received and published, and dropped messages keyed
    "topic/reason"; plus a free-form state string (the estimator's kind, say)."""

    TYPE: ClassVar[str] = "health"
    service: str = ""
    received: int = 0
    published: int = 0
    dropped: dict[str, int] = msgspec.field(default_factory=dict)
    state: str = ""


M = TypeVar("M", bound=Message)

_encoder = msgspec.msgpack.Encoder()
_decoders: dict[type[Message], msgspec.msgpack.Decoder[Any]] = {}


def encode(msg: Message) -> bytes:
    """msgpack bytes of `msg` (its seq and boot as set)."""
    return _encoder.encode(msg)


def _map_length(payload: bytes) -> int:
    """Entries in the msgpack map `payload` starts with, or -1 if it does not start with a map."""
    if not payload:
        return -1
    b = payload[0]
    if 0x80 <= b <= 0x8F:
        return b & 0x0F
    if b == 0xDE:
        return int.from_bytes(payload[1:3], "big")
    if b == 0xDF:
        return int.from_bytes(payload[1:5], "big")
    return -1


def _missing_fields(payload: bytes, expected: type[Message]) -> str:
    """Slow path for an incomplete map: which fields are missing (or that keys repeat)."""
    body = msgspec.msgpack.decode(payload)
    wanted = {"t", *expected.__struct_fields__}
    missing = sorted(wanted - set(body)) if isinstance(body, dict) else []
    return f"{expected.TYPE}: missing {missing}" if missing else f"{expected.TYPE}: repeated keys"


def _reason(error: msgspec.ValidationError) -> str:
    """Map msgspec's validation message to our stable reason tags."""
    text = str(error)
    if text.startswith("Object missing required field"):
        return "missing_field"
    if text.startswith("Object contains unknown field"):
        return "unknown_field"
    if text.startswith("Invalid value") and text.endswith("`$.t`"):
        return "wrong_type"
    if text.startswith("Expected `object`") and "- at" not in text:
        return "garbage"
    if re.match(r"Expected `float` [<>]=", text):
        return "non_finite"
    if re.match(r"Expected `int` [<>]=", text):
        return "bad_value"
    if re.match(r"Expected `(array|object)` of length", text) or "of length" in text:
        return "bad_shape"
    if text.startswith("Expected `"):
        return "bad_type"
    return "bad_value"


def decode(payload: bytes, expected: type[M]) -> M:
    """Decode and validate `payload` as a message of type `expected`.

    Raises MessageError with a reason among: garbage, wrong_type, wrong_version, missing_field,
    unknown_field, bad_type, bad_shape, non_finite, bad_value.
    """
    decoder = _decoders.get(expected)
    if decoder is None:
        decoder = _decoders[expected] = msgspec.msgpack.Decoder(expected)
    try:
        msg = decoder.decode(payload)
    except msgspec.ValidationError as exc:
        raise MessageError(_reason(exc), f"{expected.TYPE}: {exc}") from None
    except msgspec.DecodeError as exc:
        raise MessageError("garbage", f"{expected.TYPE}: not msgpack ({exc})") from None
    # Every field is required on the wire although constructors have defaults: unknown fields are
    # refused above, so a complete message is a map of exactly one entry per field plus the tag.
    if _map_length(payload) != len(expected.__struct_fields__) + 1:
        raise MessageError("missing_field", _missing_fields(payload, expected))
    if msg.v != SCHEMA_VERSION:
        raise MessageError("wrong_version", f"{expected.TYPE}: schema {msg.v}, expected {SCHEMA_VERSION}")
    check = getattr(msg, "check", None)
    if check is not None:
        check()
    return msg
