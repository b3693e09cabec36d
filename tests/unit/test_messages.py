"""The wire codec: every message type round-trips as itself, every key is required, hostile payloads
are refused with a stable reason found without reading msgspec's words, and AnchorLayout and the
partial AnchorCommand carry what the UWB service holds."""

from __future__ import annotations

import math
from typing import Any

import msgpack
import msgspec
import numpy as np
import pytest

from uwbquad.common import messages
from uwbquad.common.bus.sim_bus import SimLoop
from uwbquad.common.config import UwbConfig
from uwbquad.common.errors import MessageError
from uwbquad.common.keys import Keys, Topic
from uwbquad.common.messages import (
    SCHEMA_VERSION,
    AnchorCommand,
    AnchorLayout,
    Command,
    Estimate,
    EstimatorCommand,
    ImuSample,
    LinkCommand,
    Message,
    RangeSet,
    ServiceHealth,
    Setpoint,
    TruthState,
    UwbFix,
    decode,
    encode,
)
from uwbquad.services.uwb.service import UwbService

KEYS = Keys("test", "uav0")
V3 = [1.0, 2.0, 3.0]

# One valid message of every type, every field set away from its zero.
SAMPLES: list[Message] = [
    TruthState(stamp=1.0, seq=3, boot=9, position=V3, velocity=V3, attitude=V3, rates=V3),
    ImuSample(stamp=1.0, seq=3, boot=9, attitude=V3, rates=V3),
    RangeSet(stamp=1.0, seq=3, boot=9, anchor_ids=[0, 1], ranges=[2.5, 0.0], valid=[True, False],
             nlos=[False, True]),
    UwbFix(stamp=1.0, seq=3, boot=9, position=V3, n_used=5, residual_rms=0.02, filtered=True),
    Estimate(stamp=1.0, seq=3, boot=9, estimator="mcc_kf", state=[0.5] * 10, covariance=[0.1] * 100,
             innovation=[0.2] * 5, nis=1.5, mcc_weight=0.8, trace_p=3.0, accepted=False, fix_stamp=0.95),
    Command(stamp=1.0, seq=3, boot=9, u=[0.01, -0.02, 0.3], saturated=True, fix_stamp=0.95),
    Setpoint(stamp=1.0, seq=3, boot=9, reference=[2.0, 4.0, 0.5]),
    AnchorCommand(stamp=1.0, seq=3, boot=9, anchor_id=2, occluded=True, nlos_bias=0.7, nlos_spread=0.2,
                  nlos_dropout=0.4, heavy_tail=True),
    AnchorCommand(stamp=1.0, seq=3, boot=9, anchor_id=2, nlos_bias=0.7),
    EstimatorCommand(stamp=1.0, seq=3, boot=9, kind="gated_kf", sigma=2.5, reset=True),  # type: ignore[arg-type]
    LinkCommand(stamp=1.0, seq=3, boot=9, service="estimator", topic="uwb/fix", delay=0.1, jitter=0.01, loss=0.2),
    AnchorLayout(stamp=1.0, seq=3, boot=9, anchor_ids=[0, 1], positions=[0.0, 0.0, 2.5, 6.0, 0.0, 0.4],
                 occluded=[False, True], nlos_bias=[0.6, 0.7], nlos_spread=[0.3, 0.2], nlos_dropout=[0.3, 0.4],
                 heavy_tail=[False, True]),
    ServiceHealth(stamp=1.0, seq=3, boot=9, service="uwb", received=10, published=4,
                  dropped={"uwb/fix/garbage": 2}, state="ranging"),
]
SAMPLE_IDS = [f"{type(m).__name__}-{i}" for i, m in enumerate(SAMPLES)]


def body_of(msg: Message) -> dict[str, Any]:
    body: dict[str, Any] = msgpack.unpackb(encode(msg))
    return body


@pytest.mark.parametrize("msg", SAMPLES, ids=SAMPLE_IDS)
def test_every_message_type_round_trips_as_itself(msg: Message) -> None:
    back = decode(encode(msg), type(msg))
    assert type(back) is type(msg)
    assert back == msg
    assert encode(back) == encode(msg)
    assert body_of(msg)["v"] == SCHEMA_VERSION


def test_every_topic_but_liveliness_names_the_message_it_carries() -> None:
    # The recorder, the replay and the launcher read a key's type from this table: a topic left out
    # would be recorded without its type.
    assert set(messages.TOPIC_MESSAGES) == set(Topic) - {Topic.ALIVE}


def test_an_anchor_layout_carries_each_anchors_heavy_tail() -> None:
    layout = next(m for m in SAMPLES if isinstance(m, AnchorLayout))
    assert decode(encode(layout), AnchorLayout).heavy_tail == [False, True]
    short = msgspec.structs.replace(layout, heavy_tail=[True])
    with pytest.raises(MessageError) as err:
        decode(encode(short), AnchorLayout)
    assert err.value.reason == "bad_shape"


@pytest.mark.parametrize(("msg", "key"), [(m, k) for m in SAMPLES for k in body_of(m)],
                         ids=[f"{type(m).__name__}-{k}" for m in SAMPLES for k in body_of(m)])
def test_every_key_is_required_on_the_wire(msg: Message, key: str) -> None:
    body = body_of(msg)
    del body[key]
    with pytest.raises(MessageError) as err:
        decode(msgpack.packb(body), type(msg))
    assert (err.value.reason, err.value.field) == ("missing_field", key)


def test_a_partial_anchor_command_sends_its_unset_fields_as_nil() -> None:
    body = body_of(AnchorCommand(stamp=0.0, anchor_id=4, occluded=False))
    assert {k: body[k] for k in ("occluded", "nlos_bias", "nlos_spread", "nlos_dropout", "heavy_tail")} == {
        "occluded": False, "nlos_bias": None, "nlos_spread": None, "nlos_dropout": None, "heavy_tail": None}


FIX = UwbFix(stamp=1.0, position=V3, n_used=4, residual_rms=0.01, filtered=False)


def fix_payload(**changes: Any) -> bytes:
    return msgpack.packb({**body_of(FIX), **changes})


HOSTILE = [
    ("garbage", b"\xc1"),
    ("garbage", msgpack.packb("fix")),
    ("wrong_type", fix_payload(t="cmd")),
    ("wrong_type", msgpack.packb({"t": ""})),
    ("wrong_version", fix_payload(v=1)),
    ("wrong_version", fix_payload(v=SCHEMA_VERSION + 1, extra=True)),
    ("unknown_field", fix_payload(extra=True)),
    ("bad_type", fix_payload(n_used=4.0)),
    ("bad_type", fix_payload(position=None)),
    ("bad_shape", fix_payload(position=[1.0])),
    ("non_finite", fix_payload(position=[1.0, math.nan, 3.0])),
    ("non_finite", fix_payload(residual_rms=-math.inf)),
    ("bad_value", fix_payload(seq=-1)),
    ("bad_value", msgpack.packb({**body_of(SAMPLES[9]), "kind": "ukf"})),
    ("bad_value", msgpack.packb({**body_of(SAMPLES[2]), "ranges": [2.5, -0.1]})),
    ("bad_value", msgpack.packb({**body_of(SAMPLES[7]), "nlos_dropout": 1.5})),
    ("bad_type", msgpack.packb({**body_of(SAMPLES[7]), "occluded": "yes"})),
    ("bad_type", msgpack.packb({**body_of(SAMPLES[12]), "dropped": {"x": "1"}})),
]
HOSTILE_TYPES = [UwbFix] * 13 + [EstimatorCommand, RangeSet, AnchorCommand, AnchorCommand, ServiceHealth]


@pytest.mark.parametrize(("reason", "payload", "expected"), [(r, p, t) for (r, p), t in zip(HOSTILE, HOSTILE_TYPES,
                                                                                               strict=True)],
                         ids=[f"{r}-{i}" for i, (r, _) in enumerate(HOSTILE)])
def test_hostile_payloads_are_refused_with_their_reason(reason: str, payload: bytes, expected: type[Message]) -> None:
    with pytest.raises(MessageError) as err:
        decode(payload, expected)
    assert err.value.reason == reason


def test_reasons_do_not_depend_on_the_words_of_msgspecs_errors(monkeypatch: pytest.MonkeyPatch) -> None:
    decode(encode(FIX), UwbFix)  # builds the codec

    class Mute:
        def decode(self, payload: bytes) -> Any:
            raise msgspec.ValidationError("something else entirely")

    monkeypatch.setattr(messages._codecs[UwbFix], "decoder", Mute())
    for (reason, payload), expected in zip(HOSTILE, HOSTILE_TYPES, strict=True):
        if expected is UwbFix:
            with pytest.raises(MessageError) as err:
                decode(payload, UwbFix)
            assert err.value.reason == reason, payload


def test_the_error_names_the_field_and_what_is_wrong() -> None:
    with pytest.raises(MessageError) as err:
        decode(fix_payload(position=[1.0, math.nan, 3.0]), UwbFix)
    assert (err.value.field, err.value.problem) == ("position[1]", "must be a finite number, got nan")
    assert "fix.position[1]" in err.value.detail


def _uwb_layouts(commands: list[AnchorCommand]) -> tuple[UwbConfig, list[AnchorLayout]]:
    cfg = UwbConfig(occlusion_schedule=())
    loop = SimLoop(0)
    UwbService(loop.bus("uwb", KEYS), cfg, np.random.default_rng(0))
    dash = loop.bus("dashboard", KEYS)
    layouts: list[AnchorLayout] = []
    dash.subscribe(Topic.ANCHORS, AnchorLayout, layouts.append)
    for k, cmd in enumerate(commands):
        loop.schedule(0.1 * (k + 1), dash.publish, Topic.ANCHOR_CMD, cmd)
    loop.run_until(0.1 * (len(commands) + 1))
    return cfg, layouts


def test_a_partial_anchor_command_changes_only_the_fields_it_gives() -> None:
    cfg, layouts = _uwb_layouts([AnchorCommand(stamp=0.1, anchor_id=2, occluded=True),
                                 AnchorCommand(stamp=0.2, anchor_id=2, nlos_bias=1.25, heavy_tail=True),
                                 AnchorCommand(stamp=0.3, anchor_id=2, occluded=False)])
    after = [lay for lay in layouts if lay.stamp > 0.0]
    assert len(after) == 3
    i = after[0].anchor_ids.index(2)
    rows = [(lay.occluded[i], lay.nlos_bias[i], lay.nlos_spread[i], lay.nlos_dropout[i], lay.heavy_tail[i])
            for lay in after]
    assert rows == [(True, cfg.nlos_bias, cfg.nlos_spread, cfg.nlos_dropout, False),
                    (True, 1.25, cfg.nlos_spread, cfg.nlos_dropout, True),
                    (False, 1.25, cfg.nlos_spread, cfg.nlos_dropout, True)]
    others = [j for j in range(len(after[-1].anchor_ids)) if j != i]
    assert all(after[-1].nlos_bias[j] == cfg.nlos_bias and not after[-1].heavy_tail[j] for j in others)
