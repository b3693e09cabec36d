"""The replay of a recording whose live estimator joined after the recorder and heard the uwb service's
publications of one instant in another order than the recorder did (as on zenoh, where a node that has
just joined can): it starts from what the live estimator started from, and reproduces every estimate."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import msgspec
import pytest

from uwbquad.common.bus.sim_bus import SimLoop
from uwbquad.common.config import StackConfig, from_dict
from uwbquad.common.keys import Keys, Topic
from uwbquad.common.messages import AnchorHealthSet, Estimate, RangeSet, UwbFix, decode, encode
from uwbquad.common.vocabulary import ServiceName
from uwbquad.flight.mcap_io import WIRE_ENCODING, McapRecorder, read_recording
from uwbquad.flight.replay import FAST_STEP, replay
from uwbquad.flight.sim import simulate
from uwbquad.services.graph import build_service

JOIN = 2.0  # s: the live estimator's bus is built then; it hears nothing until its first health (zenoh-like)


def _late_estimator(src: Path, dst: Path, *, fix_first: int, late_set: float | None = None,
                    blackout: tuple[float, float] | None = None) -> Path:
    """`src` (a sim recording) with its estimator's outputs replaced by those of an estimator that joined
    at JOIN, heard its inputs only from its first health on, and heard the first `fix_first` fixes after its
    first layout before the range set of their stamp, and the first two range sets (and fixes) recorded
    after `late_set` s after the IMU sample that follows them; within `blackout` (s) every range is invalid
    and every fix failed (the estimator loses its position), and the first fix after it reached the
    estimator before its range set. The recorder's order of the inputs is kept."""
    rec = read_recording(src)
    keys = Keys(rec.metadata["root"], rec.metadata["vehicle"])
    cfg = from_dict(StackConfig, json.loads(rec.metadata["config"]))
    outputs = {keys.key(Topic.ESTIMATE), keys.key(Topic.ANCHOR_HEALTH), keys.key(Topic.HEALTH, ServiceName.ESTIMATOR)}
    inputs = [(m.channel, m.data, m.log_time / 1e9) for m in rec.messages
              if m.encoding == WIRE_ENCODING and m.channel not in outputs]
    fix_key, ranges_key, layout_key = keys.key(Topic.FIX), keys.key(Topic.RANGES), keys.key(Topic.ANCHORS)
    if blackout is not None:
        inputs = [(key, _blacked_out(key, data, keys), t) if blackout[0] <= t <= blackout[1] else (key, data, t)
                  for key, data, t in inputs]
    heard = [i for i in inputs if i[2] > JOIN + cfg.bus.health_period]
    layout = next(n for n, i in enumerate(heard) if i[0] == layout_key)
    swapped = 0
    for n in range(layout, len(heard)):
        if heard[n][0] == fix_key and swapped < fix_first and heard[n - 1][0] == ranges_key:
            heard[n - 1], heard[n] = heard[n], heard[n - 1]
            swapped += 1
    assert swapped == fix_first
    if late_set is not None:  # two range sets (and fixes) held until an IMU sample stamped after both
        sets = [n for n, i in enumerate(heard) if i[0] in (ranges_key, fix_key) and i[2] > late_set][:4]
        assert [heard[n][0] for n in sets] == [ranges_key, fix_key] * 2
        held = [heard[n] for n in sets]
        imu = next(n for n in range(sets[-1], len(heard)) if heard[n][0] == keys.key(Topic.IMU))
        heard = [i for n, i in enumerate(heard[:imu + 1]) if n not in sets] + held + heard[imu + 1:]
    if blackout is not None:
        n = next(n for n, i in enumerate(heard) if i[0] == fix_key and i[2] > blackout[1])
        assert heard[n - 1][0] == ranges_key
        heard[n - 1], heard[n] = heard[n], heard[n - 1]
    loop = SimLoop(cfg.seed)
    loop.run_until(JOIN)
    build_service(ServiceName.ESTIMATOR, loop.bus(ServiceName.ESTIMATOR, keys, bus_cfg=cfg.bus), cfg)
    published: list[tuple[str, bytes, float]] = []
    loop.tap(lambda key, data, t: published.append((key, data, t)) if key in outputs else None)
    t = JOIN
    for key, data, t_rec in heard:
        t = max(t, t_rec)
        loop.schedule(t, loop.inject, key, data)
    loop.run_until(inputs[-1][2])
    # The recorder's order: by time, the inputs before what the estimator published at the same time.
    merged = sorted([(t, 0, n, key, data) for n, (key, data, t) in enumerate(inputs)]
                    + [(t, 1, n, key, data) for n, (key, data, t) in enumerate(published)])
    meta = {k: v for k, v in rec.metadata.items() if k not in ("schema_version", "root", "vehicle")}
    with McapRecorder(dst, keys, metadata=meta) as w:
        for t_put, _, _, key, data in merged:
            w.put(key, data, t_put)
    return dst


def _blacked_out(key: str, data: bytes, keys: Keys) -> bytes:
    if key == keys.key(Topic.RANGES):
        r = decode(data, RangeSet)
        return encode(msgspec.structs.replace(r, valid=[False] * len(r.valid)))
    if key == keys.key(Topic.FIX):
        return encode(msgspec.structs.replace(decode(data, UwbFix), position=[0.0, 0.0, 0.0], n_used=0))
    return data


def _first_stamps(path: Path) -> tuple[float, float]:
    """(first AnchorHealthSet stamp, first Estimate's fix_stamp) of `path`."""
    rec = read_recording(path)
    health = next(decode(m.data, AnchorHealthSet).stamp for m in rec.on("uwbquad/uav0/estimate/anchors"))
    first = next(decode(m.data, Estimate).fix_stamp for m in rec.on("uwbquad/uav0/estimate")
                 if m.encoding == WIRE_ENCODING)
    return health, first


@pytest.mark.parametrize(("fix_first", "late_set"), [(3, None), (0, None), (0, 5.0)])
def test_an_estimator_that_joined_late_is_replayed_from_what_it_heard_in_the_order_it_heard_it(
        fix_first: int, late_set: float | None, tmp_path: Path) -> None:
    # fix_first 3: the start fix reached the live estimator before its own range set, which it then fused
    # (no estimate until the next period); 0: the recorder's order throughout; late_set: two range sets
    # that reached it after the next IMU sample (their estimates, predicted to it, have one stamp).
    simulate(StackConfig(), 8.0, record=tmp_path / "flight.mcap")
    late = _late_estimator(tmp_path / "flight.mcap", tmp_path / "late.mcap", fix_first=fix_first, late_set=late_set)
    health, first = _first_stamps(late)
    assert (first > health) == (fix_first > 0)
    stamps = [decode(m.data, Estimate).stamp for m in read_recording(late).on("uwbquad/uav0/estimate")
              if m.encoding == WIRE_ENCODING]
    assert (len(set(stamps)) < len(stamps)) == (late_set is not None)
    s = replay(late).summary
    vs = s["vs_recorded"]
    assert s["start_fix_taken_before_its_range_set"] is (fix_first > 0)
    assert vs["matched"] == vs["recorded"] == vs["replayed"] > 50
    assert vs["max_abs_state_diff"] == 0.0


def test_a_fix_that_reached_a_lost_estimator_before_its_range_set_is_replayed_before_it(tmp_path: Path) -> None:
    # Lost for 0.4 s (no valid range), the live estimator re-started at the first real fix, which it heard
    # before that instant's range set: the replay finds it where its AnchorHealthSets first differ.
    simulate(StackConfig(), 8.0, record=tmp_path / "flight.mcap")
    late = _late_estimator(tmp_path / "flight.mcap", tmp_path / "late.mcap", fix_first=0, blackout=(5.0, 5.4))
    s = replay(late).summary
    vs = s["vs_recorded"]
    assert s["fixes_taken_before_their_range_set"] == 1
    assert vs["matched"] == vs["recorded"] == vs["replayed"] > 50
    assert vs["max_abs_state_diff"] == 0.0


def test_a_forged_start_fix_stamp_is_recorded_and_replayed_as_a_dropped_fix(tmp_path: Path) -> None:
    # A fix decodes (finite) but stamps 1e308 s: no estimator period holds it (period_index overflowed),
    # nor MCAP's uint64 ns (the recorder's writer stopped). It is recorded, and the replay drops and counts it.
    simulate(StackConfig(), 4.0, record=tmp_path / "flight.mcap")
    rec = read_recording(tmp_path / "flight.mcap")
    fix_key = "uwbquad/uav0/uwb/fix"
    health, _ = _first_stamps(tmp_path / "flight.mcap")
    wire = [m for m in rec.messages if m.encoding == WIRE_ENCODING]
    s1 = next(n for n, m in enumerate(wire) if m.channel == "uwbquad/uav0/uwb/ranges"
              and decode(m.data, RangeSet).stamp == health)
    forged = max(n for n, m in enumerate(wire[:s1]) if m.channel == fix_key)  # the start fix
    meta = {k: v for k, v in rec.metadata.items() if k not in ("schema_version", "root", "vehicle")}
    with McapRecorder(tmp_path / "forged.mcap", Keys(), metadata=meta, overflow="wait") as w:
        for n, m in enumerate(wire):
            data = encode(msgspec.structs.replace(decode(m.data, UwbFix), stamp=1e308)) if n == forged else m.data
            w.put(m.channel, data, m.log_time / 1e9)
    assert w.stats.raw[fix_key] == sum(m.channel == fix_key for m in wire)
    s = replay(tmp_path / "forged.mcap").summary
    assert s["skipped"] == {"uwb/fix/future_stamp": 1}
    assert s["vs_recorded"]["matched"] > 30


def test_a_stop_ends_a_fast_replay_and_its_search_for_fixes_before_their_range_set(tmp_path: Path) -> None:
    # Ctrl-C (the CLI's stop event) ran on through every headless search pass and the whole --fast run.
    simulate(StackConfig(), 30.0, record=tmp_path / "flight.mcap")
    late = _late_estimator(tmp_path / "flight.mcap", tmp_path / "late.mcap", fix_first=0, blackout=(5.0, 5.4))
    whole = replay(late)
    assert whole.summary["fix_race_passes"] >= 2 and whole.estimates[-1, 0] > 25.0
    stop = threading.Event()
    stop.set()
    cut = replay(late, stop=stop)
    assert cut.summary["fix_race_passes"] == 1
    assert 0 < len(cut.estimates) < len(whole.estimates)
    assert cut.estimates[-1, 0] < FAST_STEP + 1.0  # one step run, from the recording's start


def test_a_forged_first_estimate_does_not_leave_out_every_fix(tmp_path: Path) -> None:
    # The first Estimate decodes but names a fix_stamp of 1e308 s, after its own stamp (no estimator
    # makes one so): taken for the start, every fix before it was left out and nothing matched.
    simulate(StackConfig(), 4.0, record=tmp_path / "flight.mcap")
    rec = read_recording(tmp_path / "flight.mcap")
    wire = [m for m in rec.messages if m.encoding == WIRE_ENCODING]
    first = next(n for n, m in enumerate(wire) if m.channel == "uwbquad/uav0/estimate")
    meta = {k: v for k, v in rec.metadata.items() if k not in ("schema_version", "root", "vehicle")}
    with McapRecorder(tmp_path / "forged.mcap", Keys(), metadata=meta, overflow="wait") as w:
        for n, m in enumerate(wire):
            data = encode(msgspec.structs.replace(decode(m.data, Estimate), fix_stamp=1e308)) if n == first else m.data
            w.put(m.channel, data, m.log_time / 1e9)
    s = replay(tmp_path / "forged.mcap").summary
    assert s["fixes_before_the_recorded_start"] <= 1
    assert s["vs_recorded"]["matched"] == s["vs_recorded"]["recorded"] - 1 > 30
