"""Wire messages: typed, versioned, msgpack-encoded, validated on decode.

Every message carries `stamp` (s, the time of the event it describes, on the bus clock), `seq` (per
publisher and topic, from 0) and `boot` (a random id of the publishing instance, so a restarted
publisher's sequence numbers are not mistaken for duplicates). The bus fills seq and boot.

Wire layout: a msgpack map {"t": type name, "v": schema version, "stamp", "seq", "boot", fields...}.
Every key is required on the wire; a field that may be left out (AnchorCommand's "keep this setting")
is sent as nil. Vectors are msgpack arrays of floats. Units are SI; frames ENU (world) and FLU (body).

Structs are msgspec's, so decoding and validation (types, lengths, bounds, finiteness, unknown and
missing fields) happen in C. The bounds are the shared rules of `common.constraints`; cross-field
rules live in each message's check(). In Python only the envelope has defaults (seq and boot, which
the bus fills, and v); the decoder reads each type through a twin without any default, so a missing
key is refused.
"""

from __future__ import annotations

import math
from enum import StrEnum
from typing import Annotated, Any, ClassVar, TypeVar, cast

import msgspec
from msgspec import inspect as mi

from uwbquad.common.constraints import (
    BOOT,
    COUNT,
    FINITE,
    LINK_DELAY,
    LINK_JITTER,
    LINK_LOSS,
    MAX_ANCHORS,
    META_KEY,
    NLOS_BIAS,
    NLOS_DROPOUT,
    NLOS_SPREAD,
    NON_NEGATIVE,
    PROBABILITY,
    RANGE,
    SIGMA,
    Constraint,
)
from uwbquad.common.errors import MessageError
from uwbquad.common.keys import Topic
from uwbquad.common.vocabulary import EstimatorKind, choices

# 2: every field required on the wire; AnchorLayout.heavy_tail; AnchorCommand a partial update.
# 3: Estimate.position_lost.
# 4: Estimate.imu_stamp and cmd_stamp, AnchorHealthSet.imu_stamp: the inputs an estimate was made from.
# 5: TdoaSet (TDoA mode).
SCHEMA_VERSION = 5

Finite = Annotated[float, FINITE.meta]
Range = Annotated[float, RANGE.meta]
Seq = Annotated[int, COUNT.meta]
Vec3 = Annotated[list[Finite], msgspec.Meta(min_length=3, max_length=3)]
Vec5 = Annotated[list[Finite], msgspec.Meta(min_length=5, max_length=5)]
Vec10 = Annotated[list[Finite], msgspec.Meta(min_length=10, max_length=10)]
Vec100 = Annotated[list[Finite], msgspec.Meta(min_length=100, max_length=100)]
Boot = Annotated[int, BOOT.meta]
# Per-anchor lists hold at most MAX_ANCHORS entries (AnchorLayout.positions: 3 per anchor).
PerAnchor = msgspec.Meta(max_length=MAX_ANCHORS)
Name = Annotated[str, msgspec.Meta(max_length=64)]  # a service or topic name


class Message(msgspec.Struct, kw_only=True, tag_field="t", forbid_unknown_fields=True):
    """Base of every message. `v` is the schema version of the sender."""

    TYPE: ClassVar[str] = ""
    # The largest payload (bytes) a receiver decodes: a few times the largest valid message of the
    # type (fields at their longest), so anything bigger is refused unread ("oversize").
    MAX_BYTES: ClassVar[int] = 2048
    stamp: Finite
    seq: Seq = 0
    boot: Boot = 0
    v: int = SCHEMA_VERSION

    def check(self) -> None:
        """Rules across fields (raise MessageError); the bounds of single fields are in their types."""


class TruthState(Message, tag="truth"):
    """True vehicle state from the plant. position m ENU; velocity m/s ENU; attitude rad
    [roll, pitch, yaw] (ZYX Euler, body FLU); rates rad/s [roll, pitch, yaw] Euler-angle rates."""

    TYPE: ClassVar[str] = "truth"
    position: Vec3
    velocity: Vec3
    attitude: Vec3
    rates: Vec3


class ImuSample(Message, tag="imu"):
    """Attitude estimate of the autopilot's IMU. attitude rad [roll, pitch, yaw]; rates rad/s."""

    TYPE: ClassVar[str] = "imu"
    attitude: Vec3
    rates: Vec3


class RangeSet(Message, tag="ranges"):
    """One round of two-way ranges. ranges m (>= 0; 0.0 where not valid); valid: a range was obtained;
    nlos: the emulator's ground truth that the anchor is occluded (for display and evaluation only)."""

    TYPE: ClassVar[str] = "ranges"
    MAX_BYTES: ClassVar[int] = 4096
    anchor_ids: Annotated[list[int], PerAnchor]
    ranges: Annotated[list[Range], PerAnchor]
    valid: Annotated[list[bool], PerAnchor]
    nlos: Annotated[list[bool], PerAnchor]

    def check(self) -> None:
        n = len(self.anchor_ids)
        if not (len(self.ranges) == len(self.valid) == len(self.nlos) == n):
            raise MessageError("bad_shape", "ranges: anchor_ids, ranges, valid, nlos differ in length")


class TdoaSet(Message, tag="tdoa"):
    """Time-difference-of-arrival measurements of the tag (uwb.mode "tdoa", services/uwb/tdoa.py):
    entry k is differences[k] = d_j - d_i m, the tag's distance to anchor anchor_j[k] minus its
    distance to anchor anchor_i[k] (0.0 where not valid); valid: both receptions were obtained;
    nlos: the emulator's ground truth that either anchor was occluded (display and evaluation only)."""

    TYPE: ClassVar[str] = "tdoa"
    MAX_BYTES: ClassVar[int] = 4096
    anchor_i: Annotated[list[int], PerAnchor]
    anchor_j: Annotated[list[int], PerAnchor]
    differences: Annotated[list[Finite], PerAnchor]
    valid: Annotated[list[bool], PerAnchor]
    nlos: Annotated[list[bool], PerAnchor]

    def check(self) -> None:
        n = len(self.anchor_i)
        if not (len(self.anchor_j) == len(self.differences) == len(self.valid) == len(self.nlos) == n):
            raise MessageError("bad_shape", "tdoa: anchor_i, anchor_j, differences, valid, nlos differ in length")
        if any(i == j for i, j in zip(self.anchor_i, self.anchor_j, strict=True)):
            raise MessageError("bad_value", "tdoa: an entry pairs an anchor with itself")


class UwbFix(Message, tag="fix"):
    """A multilaterated tag position, m ENU. n_used anchors went into it (0 for a failed fix that the
    Pozyx behaviour publishes as zeros); residual_rms m; filtered: output of the moving median."""

    TYPE: ClassVar[str] = "fix"
    position: Vec3
    n_used: int
    residual_rms: Finite
    filtered: bool


class Estimate(Message, tag="estimate"):
    """State estimate. state: the 10-state of common.model; covariance: 10x10 row-major;
    innovation: y - C x_pred over [phi, theta, psi, x, y]; nis: its R^-1-weighted squared norm for
    the MCC kernel (or S^-1 for the gate); mcc_weight: L_k (1 for the KF); accepted: the gate let
    the fix in; fix_stamp: stamp of the fix this update used (for latency), -1 for none;
    position_lost: the estimator has had no usable UWB information for its configured timeout (the
    position failsafe: the state is a prediction only and the controller holds level attitude).
    It is required on the wire; the Python default keeps constructors that predate it valid.
    imu_stamp, cmd_stamp: stamps of the latest ImuSample and Command the estimator had consumed when
    it made this estimate (-1 for none): which of them came before the fix (or range set) of the same
    instant is a race between publishers, which a replay settles from these (flight/replay.py).
    From the range estimator (estimator "range_mcc"): innovation zeros (its innovations are per range),
    nis the sum of the squared S-whitened innovations of the last RangeSet, mcc_weight their mean
    correntropy weight, accepted: one of them was, fix_stamp: that set's stamp."""

    TYPE: ClassVar[str] = "estimate"
    MAX_BYTES: ClassVar[int] = 4096
    estimator: Name
    state: Vec10
    covariance: Vec100
    innovation: Vec5
    nis: Finite
    mcc_weight: Finite
    trace_p: Finite
    accepted: bool
    fix_stamp: Finite
    position_lost: bool = False
    imu_stamp: Finite = -1.0
    cmd_stamp: Finite = -1.0


class AnchorHealthSet(Message, tag="anchor_health"):
    """The range estimator's view of each anchor after an update (services/estimator/range_filter.py,
    "Per-anchor health"): weight in [0, 1] of its last range and mean weight over its window (1 before
    any range); bias m (excess path) and its std m; nlos flag and its causes (NlosCause values, ","
    joined, "" when not flagged); updates: ranges of it fused so far; imu_stamp: stamp of the latest
    ImuSample the estimator had consumed when it fused the range set of this stamp (-1 for none)."""

    TYPE: ClassVar[str] = "anchor_health"
    estimator: str
    anchor_ids: list[int]
    weight: list[Annotated[float, PROBABILITY.meta]]
    mean_weight: list[Annotated[float, PROBABILITY.meta]]
    bias: list[Finite]
    bias_std: list[Annotated[float, NON_NEGATIVE.meta]]
    nlos: list[bool]
    causes: list[str]
    updates: list[Seq]
    imu_stamp: Finite = -1.0

    def check(self) -> None:
        n = len(self.anchor_ids)
        if not (len(self.weight) == len(self.mean_weight) == len(self.bias) == len(self.bias_std)
                == len(self.nlos) == len(self.causes) == len(self.updates) == n):
            raise MessageError("bad_shape", "anchor_health: per-anchor lists differ in length")


class Command(Message, tag="cmd"):
    """Inner-loop set-points u = [roll rad, pitch rad, yaw rate rad/s] after saturation."""

    TYPE: ClassVar[str] = "cmd"
    u: Vec3
    saturated: bool
    fix_stamp: Finite


class Setpoint(Message, tag="setpoint"):
    """Reference r = [x m, y m, psi rad] (ENU)."""

    TYPE: ClassVar[str] = "setpoint"
    reference: Vec3


class AnchorCommand(Message, tag="anchor_cmd"):
    """Change one anchor's NLOS state; a field left None keeps that setting. occluded on/off; nlos_bias
    m (>= 0); nlos_spread m (>= 0); nlos_dropout: extra probability of a missing range, in [0, 1];
    heavy_tail: draw the NLOS excess from a Student-t instead of a Gaussian."""

    TYPE: ClassVar[str] = "anchor_cmd"
    anchor_id: int
    occluded: bool | None = None
    nlos_bias: Annotated[float, NLOS_BIAS.meta] | None = None
    nlos_spread: Annotated[float, NLOS_SPREAD.meta] | None = None
    nlos_dropout: Annotated[float, NLOS_DROPOUT.meta] | None = None
    heavy_tail: bool | None = None


class EstimatorCommand(Message, tag="estimator_cmd"):
    """Switch estimator kind, set sigma (the MCC kernel size, > 0), optionally reset."""

    TYPE: ClassVar[str] = "estimator_cmd"
    kind: EstimatorKind
    sigma: Annotated[float, SIGMA.meta]
    reset: bool


class LinkCommand(Message, tag="link_cmd"):
    """Set the emulated link of `service`'s subscription to `topic`: delay s (>= 0), jitter s (>= 0,
    std of a truncated Gaussian added to the delay), loss probability in [0, 1]."""

    TYPE: ClassVar[str] = "link_cmd"
    service: Name
    topic: Name
    delay: Annotated[float, LINK_DELAY.meta]
    jitter: Annotated[float, LINK_JITTER.meta]
    loss: Annotated[float, LINK_LOSS.meta]


class AnchorLayout(Message, tag="anchors"):
    """The UWB service's anchors, published about once a second: positions m ENU (3 per anchor,
    flattened), and each anchor's NLOS settings (as in AnchorCommand)."""

    TYPE: ClassVar[str] = "anchors"
    MAX_BYTES: ClassVar[int] = 16384
    anchor_ids: Annotated[list[int], PerAnchor]
    positions: Annotated[list[Finite], msgspec.Meta(max_length=3 * MAX_ANCHORS)]
    occluded: Annotated[list[bool], PerAnchor]
    nlos_bias: Annotated[list[Annotated[float, NLOS_BIAS.meta]], PerAnchor]
    nlos_spread: Annotated[list[Annotated[float, NLOS_SPREAD.meta]], PerAnchor]
    nlos_dropout: Annotated[list[Annotated[float, NLOS_DROPOUT.meta]], PerAnchor]
    heavy_tail: Annotated[list[bool], PerAnchor]

    def check(self) -> None:
        n = len(self.anchor_ids)
        if len(self.positions) != 3 * n:
            raise MessageError("bad_shape", "anchors: positions must hold 3 floats per anchor")
        if not (len(self.occluded) == len(self.nlos_bias) == len(self.nlos_spread)
                == len(self.nlos_dropout) == len(self.heavy_tail) == n):
            raise MessageError("bad_shape", "anchors: per-anchor lists differ in length")


class ServiceHealth(Message, tag="health"):
    """A service's counters: messages received and published, and dropped messages keyed
    "topic/reason"; plus a free-form state string (the estimator's kind, say)."""

    TYPE: ClassVar[str] = "health"
    MAX_BYTES: ClassVar[int] = 32768
    service: Name
    received: int
    published: int
    dropped: Annotated[dict[Annotated[str, msgspec.Meta(max_length=96)], int], msgspec.Meta(max_length=512)]
    state: Annotated[str, msgspec.Meta(max_length=256)]


M = TypeVar("M", bound=Message)


class _Decoy(msgspec.Struct, tag_field="t", tag="", forbid_unknown_fields=True):
    """No message: the other member of each decoder's union (see _Codec)."""


class _Codec:
    """How one message type is read: a decoder of its wire twin, a subclass that redeclares every
    field without its default (same fields, same order, no new slots)."""

    __slots__ = ("decoder", "fields", "names", "twin")

    def __init__(self, cls: type[Message]) -> None:
        config = msgspec.structs.fields(cls)
        twin = msgspec.defstruct(f"Wire{cls.__name__}", [(f.name, f.type) for f in config], bases=(cls,),
                                 kw_only=True, tag_field="t", tag=cls.TYPE, forbid_unknown_fields=True)
        if twin.__struct_fields__ != cls.__struct_fields__:
            raise TypeError(f"wire twin of {cls.__name__} has fields {twin.__struct_fields__}")
        self.twin = twin
        # msgspec requires the tag only where it must choose between types: the decoy makes it choose.
        self.decoder: msgspec.msgpack.Decoder[Any] = msgspec.msgpack.Decoder(twin | _Decoy)
        info = cast(mi.StructType, mi.type_info(twin))
        self.fields = info.fields
        self.names = frozenset(f.encode_name for f in info.fields)


_encoder = msgspec.msgpack.Encoder()
_codecs: dict[type[Message], _Codec] = {}

# What each topic carries (HEALTH keys, "health/<service>", carry ServiceHealth; ALIVE is liveliness).
TOPIC_MESSAGES: dict[Topic, type[Message]] = {
    Topic.TRUTH: TruthState, Topic.IMU: ImuSample, Topic.RANGES: RangeSet, Topic.TDOA: TdoaSet, Topic.FIX: UwbFix,
    Topic.ANCHORS: AnchorLayout, Topic.ESTIMATE: Estimate, Topic.ANCHOR_HEALTH: AnchorHealthSet,
    Topic.CMD: Command, Topic.SETPOINT: Setpoint, Topic.ANCHOR_CMD: AnchorCommand,
    Topic.ESTIMATOR_CMD: EstimatorCommand, Topic.LINK_CMD: LinkCommand, Topic.HEALTH: ServiceHealth,
}


def encode(msg: Message) -> bytes:
    """msgpack bytes of `msg` (its seq and boot as set)."""
    return _encoder.encode(msg)


def decode(payload: bytes, expected: type[M]) -> M:
    """Decode and validate `payload` as a message of type `expected`.

    Raises MessageError with a reason among: garbage, wrong_type, wrong_version, missing_field,
    unknown_field, bad_type, bad_shape, non_finite, bad_value; with `field` and `problem` set where
    one field was at fault.
    """
    codec = _codecs.get(expected)
    if codec is None:
        codec = _codecs[expected] = _Codec(expected)
    try:
        wire = codec.decoder.decode(payload)
    except msgspec.DecodeError as exc:  # ValidationError is a DecodeError
        raise _refusal(payload, expected, codec, exc) from None
    if not isinstance(wire, codec.twin):  # the decoy: {"t": ""}
        raise MessageError("wrong_type", f"{expected.TYPE}: got a {''!r} message")
    # The twin has the message's layout, so the object becomes the message itself (Python refuses
    # the assignment if the layouts differed). Copying the fields into a new message instead took a
    # 60 s flight from 0.5 s to 0.95 s of CPU.
    msg = cast(M, wire)
    msg.__class__ = expected
    if msg.v != SCHEMA_VERSION:
        raise MessageError("wrong_version", f"{expected.TYPE}: schema {msg.v}, expected {SCHEMA_VERSION}")
    msg.check()
    return msg


def validate(msg: M) -> M:
    """`msg` as a receiver would decode it (through the wire), or the MessageError it would raise."""
    try:
        payload = encode(msg)
    except (TypeError, msgspec.EncodeError) as exc:
        raise MessageError("bad_type", f"{msg.TYPE}: cannot be encoded ({exc})") from None
    return decode(payload, type(msg))


# Why a payload was refused. msgspec says so only in words, so the reason is found again from the
# payload and the fields' declared types: the tags never depend on a library's wording.

def _refusal(payload: bytes, expected: type[Message], codec: _Codec, exc: msgspec.DecodeError) -> MessageError:
    name = expected.TYPE
    try:
        body = msgspec.msgpack.decode(payload)
    except msgspec.DecodeError:
        return MessageError("garbage", f"{name}: not msgpack")
    if not isinstance(body, dict):
        return MessageError("garbage", f"{name}: not a msgpack map but {type(body).__name__}")
    if "t" not in body:
        return MessageError("missing_field", f"{name}: missing ['t']", field="t", problem="is missing")
    if body["t"] != name:
        return MessageError("wrong_type", f"{name}: got a {body['t']!r} message")
    # Before the fields: another schema may have other fields.
    if "v" in body and body["v"] != SCHEMA_VERSION:
        return MessageError("wrong_version", f"{name}: schema {body['v']!r}, expected {SCHEMA_VERSION}")
    missing = [f.encode_name for f in codec.fields if f.encode_name not in body]
    if missing:
        return MessageError("missing_field", f"{name}: missing {missing}", field=missing[0], problem="is missing")
    unknown = [k for k in body if k != "t" and k not in codec.names]
    if unknown:
        return MessageError("unknown_field", f"{name}: unknown fields {unknown}", field=str(unknown[0]),
                            problem=f"is not a field of {name}")
    for f in codec.fields:
        fault = _fault(body[f.encode_name], f.type, f.name)
        if fault is not None:
            reason, path, problem = fault
            return MessageError(reason, f"{name}.{path} {problem}", field=path, problem=problem)
    # Nothing above explains it (an integer beyond 64 bits, say): msgspec's words, for the log only.
    return MessageError("bad_value", f"{name}: {exc}")


def _within(t: mi.FloatType | mi.IntType, value: float) -> bool:
    return ((t.gt is None or value > t.gt) and (t.ge is None or value >= t.ge)
            and (t.lt is None or value < t.lt) and (t.le is None or value <= t.le))


def _outside(t: mi.FloatType | mi.IntType, value: float, constraint: Constraint | None) -> str:
    """What is wrong with a number outside t's bounds: the shared rule's words where it has one."""
    if constraint is not None:
        return constraint.problem(value)
    parts = [f"{op} {b:g}" for op, b in ((">", t.gt), (">=", t.ge), ("<", t.lt), ("<=", t.le)) if b is not None]
    return f"must be {' and '.join(parts)}, got {value!r}"


def _fault(value: Any, t: mi.Type, path: str) -> tuple[str, str, str] | None:
    """(reason, path, problem) of the first thing in `value` that type `t` refuses, else None."""
    constraint: Constraint | None = None
    if isinstance(t, mi.Metadata):
        constraint = (t.extra or {}).get(META_KEY)
        t = t.type
    if isinstance(t, mi.UnionType):  # the messages' only unions are X | None
        if value is None:
            return None
        inner = [m for m in t.types if not isinstance(m, mi.NoneType)]
        return _fault(value, inner[0], path) if len(inner) == 1 else None
    if isinstance(t, mi.FloatType):
        if isinstance(value, bool) or not isinstance(value, int | float):
            return "bad_type", path, f"must be a number, got {value!r}"
        if _within(t, value):
            return None
        return ("non_finite" if not math.isfinite(value) else "bad_value"), path, _outside(t, value, constraint)
    if isinstance(t, mi.IntType):
        if isinstance(value, bool) or not isinstance(value, int):
            return "bad_type", path, f"must be an integer, got {value!r}"
        return None if _within(t, value) else ("bad_value", path, _outside(t, value, constraint))
    if isinstance(t, mi.BoolType):
        return None if isinstance(value, bool) else ("bad_type", path, f"must be true or false, got {value!r}")
    if isinstance(t, mi.StrType):
        return None if isinstance(value, str) else ("bad_type", path, f"must be a string, got {value!r}")
    if isinstance(t, mi.EnumType):
        if not isinstance(value, str):
            return "bad_type", path, f"must be a string, got {value!r}"
        if value not in {m.value for m in t.cls}:
            names = choices(t.cls) if issubclass(t.cls, StrEnum) else str([m.value for m in t.cls])
            return "bad_value", path, f"must be one of {names}, got {value!r}"
        return None
    if isinstance(t, mi.ListType):
        if not isinstance(value, list):
            return "bad_type", path, f"must be a list, got {value!r}"
        low, high = t.min_length, t.max_length
        if (low is not None and len(value) < low) or (high is not None and len(value) > high):
            size = f"{low}" if low == high else f"{low or 0} to {high}" if high is not None else f"at least {low}"
            return "bad_shape", path, f"must hold {size} entries, got {len(value)}"
        for i, item in enumerate(value):
            fault = _fault(item, t.item_type, f"{path}[{i}]")
            if fault is not None:
                return fault
        return None
    if isinstance(t, mi.DictType):
        if not isinstance(value, dict):
            return "bad_type", path, f"must be a map, got {value!r}"
        for k, item in value.items():
            fault = _fault(k, t.key_type, f"{path} key") or _fault(item, t.value_type, f"{path}[{k!r}]")
            if fault is not None:
                return fault
        return None
    return None
