"""Fleet bundles (common/bus/bundle.py): the wire format, its refusals and the publisher's split."""

from __future__ import annotations

import msgspec
import pytest

from uwbquad.common.bus.bundle import (
    BUNDLE_VERSION,
    MAX_BUNDLE_BYTES,
    MAX_BUNDLE_ENTRIES,
    batches,
    bundle_key,
    flatten,
    is_bundle_key,
    pack,
    unpack,
)
from uwbquad.common.config import BusConfig
from uwbquad.common.errors import ConfigError, MessageError


def _raw(body: dict[str, object]) -> bytes:
    return msgspec.msgpack.encode(body)


def test_a_bundle_unpacks_to_each_vehicles_key_and_payload_in_order() -> None:
    key = bundle_key("lab/room1", "health/plant")
    assert key == "lab/room1/@fleet/health/plant" and is_bundle_key(key)
    payloads = [b"\x01", b"", bytes(range(256))]
    entries = unpack(key, pack(["uav0", "uav-2", "uav_1"], payloads))
    assert entries == [("lab/room1/uav0", "lab/room1/uav0/health/plant", payloads[0]),
                       ("lab/room1/uav-2", "lab/room1/uav-2/health/plant", payloads[1]),
                       ("lab/room1/uav_1", "lab/room1/uav_1/health/plant", payloads[2])]
    assert flatten(key, pack(["uav0"], [b"x"])) == [("lab/room1/uav0/health/plant", b"x")]
    assert flatten("lab/room1/uav0/truth", b"y") == [("lab/room1/uav0/truth", b"y")]
    assert not is_bundle_key("lab/room1/uav0/truth")


@pytest.mark.parametrize(("key", "payload", "reason"), [
    ("r/@fleet/truth", b"\xc1", "garbage"),
    ("r/@fleet/truth", _raw({"t": "ranges", "v": BUNDLE_VERSION, "vehicles": [], "payloads": []}), "garbage"),
    ("r/@fleet/truth", _raw({"t": "bundle", "v": BUNDLE_VERSION, "vehicles": ["a/b"], "payloads": [b""]}),
     "garbage"),
    ("r/@fleet/truth", _raw({"t": "bundle", "v": BUNDLE_VERSION, "vehicles": ["a"], "payloads": [b"", b""]}),
     "bad_shape"),
    ("r/@fleet/truth", _raw({"t": "bundle", "v": BUNDLE_VERSION + 1, "vehicles": [], "payloads": []}),
     "wrong_version"),
    ("r/@fleet/truth", _raw({"t": "bundle", "v": BUNDLE_VERSION, "vehicles": ["a"] * (MAX_BUNDLE_ENTRIES + 1),
                             "payloads": [b""] * (MAX_BUNDLE_ENTRIES + 1)}), "garbage"),
    ("r/@fleet/truth", bytes(MAX_BUNDLE_BYTES + 1), "oversize"),
    ("r/uav0/truth", pack(["uav0"], [b""]), "garbage"),
    ("@fleet/truth", pack(["uav0"], [b""]), "garbage"),
    ("r/@fleet/", pack(["uav0"], [b""]), "garbage"),
])
def test_anything_but_a_bundle_on_a_bundle_key_is_refused_with_its_reason(key: str, payload: bytes,
                                                                            reason: str) -> None:
    with pytest.raises(MessageError) as err:
        unpack(key, payload)
    assert err.value.reason == reason
    assert key in err.value.detail or "bundle key" in err.value.detail


def test_a_publisher_splits_a_batch_at_the_entry_and_byte_limits() -> None:
    many = [(f"uav{k % 100}", b"p") for k in range(MAX_BUNDLE_ENTRIES + 3)]
    split = list(batches(many))
    assert [len(v) for v, _ in split] == [MAX_BUNDLE_ENTRIES, 3]
    assert [e for v, p in split for e in zip(v, p, strict=True)] == many
    big = [("uav0", bytes(MAX_BUNDLE_BYTES // 3)) for _ in range(4)]
    split = list(batches(big))
    assert [len(v) for v, _ in split] == [2, 2]
    for vehicles, payloads in split:  # each part is a bundle a receiver takes
        assert len(unpack("r/@fleet/truth", pack(vehicles, payloads))) == len(vehicles)
    assert list(batches([])) == []
    # One entry is always put in a batch, however big (no message type comes near the limit).
    assert [len(v) for v, _ in batches([("uav0", bytes(MAX_BUNDLE_BYTES))])] == [1]


def test_bundle_settings_are_checked() -> None:
    assert BusConfig().bundle and BusConfig().bundle_window == 0.005
    for window in (-0.001, 0.06, float("nan")):
        with pytest.raises(ConfigError, match=r"bus\.bundle_window"):
            BusConfig(bundle_window=window)
