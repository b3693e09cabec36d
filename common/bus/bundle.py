"""Fleet bundles: the payloads of one topic from many vehicles of one process, in one zenoh put.

A fleet process (`uwbquad run NODE --vehicles N`) publishes, at each instant, a message per vehicle on
the same topic: N puts of a few hundred bytes, each woken into Python once at every subscriber. That
per-message cost was about four fifths of a fleet's CPU (20 vehicles: 107 % of a core over zenoh, the
same flights 22 % on the deterministic transport). So the buses of one process
(ZenohBus views) gather what they publish while one pass of their thread runs (one received sample,
or the timers due, held open up to BusConfig.bundle_window while more fall due) and put each topic's
payloads as one bundle on

    <root>/@fleet/<topic>     e.g. uwbquad/@fleet/uwb/ranges, uwbquad/@fleet/health/plant

A bundle is a msgpack map {"t": "bundle", "v": BUNDLE_VERSION, "vehicles": [id, ...], "payloads":
[bytes, ...]}: entry k is the payload that would have been put on <root>/<vehicles[k]>/<topic>,
unchanged (its own seq, boot and stamp). A receiver unpacks it and hands each entry to the
subscriptions of that vehicle's key exactly as if it had come on that key (link, size, decode, stamp
and sequence checks), so a bundle can carry nothing a publisher on the vehicle's own key could not.

"@fleet" is a verbatim chunk: zenoh's wildcards never match it, so a subscriber to <root>/*/uwb/ranges
or <root>/** (a foreign tool) never receives a bundle it cannot read; it sees a fleet process's
vehicles only with bundling off (BusConfig.bundle). uwbquad's own readers (ZenohBus, the recorder,
`up`'s resume cache, bench fleet) unpack bundles.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Annotated

import msgspec

from uwbquad.common.constraints import MAX_VEHICLES
from uwbquad.common.errors import MessageError

BUNDLE_VERSION = 1
FLEET_CHUNK = "@fleet"
# At most this many entries and payload bytes per bundle: a publisher splits a larger batch, a receiver
# refuses a larger bundle unread. Four messages a topic per vehicle per pass is more than any pass makes.
MAX_BUNDLE_ENTRIES = 4 * MAX_VEHICLES
MAX_BUNDLE_BYTES = 4 * 2**20
_ENTRY_OVERHEAD = 80  # bytes of msgpack framing per entry, at most (a 64-character id and two headers)

VehicleId = Annotated[str, msgspec.Meta(pattern=r"^[A-Za-z0-9_\-]+$", max_length=64)]


class _Bundle(msgspec.Struct, tag_field="t", tag="bundle", forbid_unknown_fields=True):
    v: int
    vehicles: Annotated[list[VehicleId], msgspec.Meta(max_length=MAX_BUNDLE_ENTRIES)]
    payloads: Annotated[list[bytes], msgspec.Meta(max_length=MAX_BUNDLE_ENTRIES)]


_encoder = msgspec.msgpack.Encoder()
_decoder = msgspec.msgpack.Decoder(_Bundle)


def bundle_key(root: str, suffix: str) -> str:
    """The key of the bundles of topic key `suffix` (what follows <root>/<vehicle>/) under `root`."""
    return f"{root}/{FLEET_CHUNK}/{suffix}"


def is_bundle_key(key: str) -> bool:
    return f"/{FLEET_CHUNK}/" in key


def pack(vehicles: Sequence[str], payloads: Sequence[bytes]) -> bytes:
    """One bundle of `payloads`, entry k being vehicle vehicles[k]'s (at most MAX_BUNDLE_ENTRIES)."""
    return _encoder.encode(_Bundle(BUNDLE_VERSION, list(vehicles), list(payloads)))


def batches(entries: Sequence[tuple[str, bytes]]) -> Iterator[tuple[list[str], list[bytes]]]:
    """(vehicles, payloads) of consecutive runs of `entries` each fitting one bundle's limits."""
    vehicles: list[str] = []
    payloads: list[bytes] = []
    size = 0
    for vehicle, payload in entries:
        n = len(payload) + _ENTRY_OVERHEAD
        if vehicles and (len(vehicles) >= MAX_BUNDLE_ENTRIES or size + n > MAX_BUNDLE_BYTES):
            yield vehicles, payloads
            vehicles, payloads, size = [], [], 0
        vehicles.append(vehicle)
        payloads.append(payload)
        size += n
    if vehicles:
        yield vehicles, payloads


def unpack(key: str, payload: bytes) -> list[tuple[str, str, bytes]]:
    """(vehicle prefix <root>/<vehicle>, inner key, payload) of each entry of the bundle `payload`
    heard on `key` (a bundle_key), in order. Raises MessageError ("garbage", "oversize",
    "wrong_version" or "bad_shape") for anything else."""
    root, chunk, suffix = key.partition(f"/{FLEET_CHUNK}/")
    if not chunk or not root or not suffix:
        raise MessageError("garbage", f"{key} is not a bundle key (<root>/{FLEET_CHUNK}/<topic>)")
    if len(payload) > MAX_BUNDLE_BYTES:
        raise MessageError("oversize", f"{key}: a bundle of {len(payload)} bytes, limit {MAX_BUNDLE_BYTES}")
    try:
        bundle = _decoder.decode(payload)
    except msgspec.DecodeError as exc:
        raise MessageError("garbage", f"{key}: not a bundle ({exc})") from None
    if bundle.v != BUNDLE_VERSION:
        raise MessageError("wrong_version", f"{key}: bundle version {bundle.v}, expected {BUNDLE_VERSION}")
    if len(bundle.vehicles) != len(bundle.payloads):
        raise MessageError("bad_shape", f"{key}: {len(bundle.vehicles)} vehicles for {len(bundle.payloads)} payloads")
    return [(f"{root}/{vehicle}", f"{root}/{vehicle}/{suffix}", data)
            for vehicle, data in zip(bundle.vehicles, bundle.payloads, strict=True)]


def flatten(key: str, payload: bytes) -> list[tuple[str, bytes]]:
    """What a raw zenoh subscriber heard on `key`, as (key, payload) messages: a bundle's entries each
    under its own vehicle's key, anything else as it is. Raises MessageError for a malformed bundle."""
    if not is_bundle_key(key):
        return [(key, payload)]
    return [(inner, data) for _, inner, data in unpack(key, payload)]
