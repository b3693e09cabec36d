"""SimBus: ordering, timers, link emulation in simulated time, run-time link changes, determinism,
and the receive path's rejection of every class of malformed payload."""

from __future__ import annotations

import itertools
import logging
import math
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from scipy import stats

from uwbquad.common.bus import SimBus, SimLoop, key_matches
from uwbquad.common.config import BusConfig, LinkConfig
from uwbquad.common.errors import ConfigError
from uwbquad.common.keys import Keys, Topic
from uwbquad.common.messages import SCHEMA_VERSION, Command, LinkCommand, ServiceHealth, UwbFix

KEYS = Keys("test", "uav0")
FIX_KEY = KEYS.key(Topic.FIX)


class Recorder:
    """A callback that logs (bus time, message)."""

    def __init__(self, bus: SimBus) -> None:
        self.bus = bus
        self.got: list[tuple[float, Any]] = []

    def __call__(self, msg: Any) -> None:
        self.got.append((self.bus.now(), msg))

    @property
    def seqs(self) -> list[int]:
        return [m.seq for _, m in self.got]


def fix(stamp: float) -> UwbFix:
    return UwbFix(stamp=stamp, position=[1.0, 2.0, 3.0], n_used=4, residual_rms=0.01, filtered=False)


def cmd(stamp: float) -> Command:
    return Command(stamp=stamp, u=[0.0, 0.0, 0.0], saturated=False, fix_stamp=-1.0)


def link_cmd(stamp: float, topic: str, delay: float) -> LinkCommand:
    return LinkCommand(stamp=stamp, service="estimator", topic=topic, delay=delay, jitter=0.0, loss=0.0)


def fix_body(**changes: Any) -> dict[str, Any]:
    """The wire form of a valid UwbFix, written out by hand (not by our encoder)."""
    body: dict[str, Any] = {"t": "fix", "v": SCHEMA_VERSION, "stamp": 1.0, "seq": 0, "boot": 12345,
                            "position": [1.0, 2.0, 3.0], "n_used": 4, "residual_rms": 0.01,
                            "filtered": False}
    body.update(changes)
    return body


def pack(body: Any) -> bytes:
    return msgpack.packb(body, use_bin_type=True)


def fix_drops(bus: SimBus) -> dict[str, int]:
    return {k: v for k, v in bus.drop_counts().items() if k.startswith("uwb/fix/")}


def publish_fixes(bus: SimBus, period: float, start: float | None = None) -> None:
    bus.every(period, lambda now: bus.publish(Topic.FIX, fix(now)), start=start)


# Delivery and timers.

def test_zero_delay_delivery_runs_after_the_publishing_event_at_the_same_time() -> None:
    loop = SimLoop(0)
    uwb, est = loop.bus("uwb", KEYS), loop.bus("estimator", KEYS)
    events: list[str] = []
    est.subscribe(Topic.FIX, UwbFix, lambda m: events.append(f"got {m.seq} at {est.now()}"))

    def burst(now: float) -> None:
        for _ in range(3):
            uwb.publish(Topic.FIX, fix(now))
        events.append("published")

    uwb.every(10.0, burst, start=0.5)
    loop.run_until(1.0)
    assert events == ["published", "got 0 at 0.5", "got 1 at 0.5", "got 2 at 0.5"]


def test_subscribers_receive_each_message_in_subscription_order() -> None:
    loop = SimLoop(0)
    uwb = loop.bus("uwb", KEYS)
    log: list[tuple[str, int]] = []
    def logger(name: str) -> Callable[[UwbFix], None]:
        return lambda m: log.append((name, m.seq))

    for name in ("estimator", "dashboard", "controller"):
        loop.bus(name, KEYS).subscribe(Topic.FIX, UwbFix, logger(name))
    publish_fixes(uwb, 0.1, start=0.0)
    loop.run_until(0.15)
    assert log == [("estimator", 0), ("dashboard", 0), ("controller", 0),
                   ("estimator", 1), ("dashboard", 1), ("controller", 1)]


def test_publish_sets_seq_per_topic_and_the_bus_boot() -> None:
    loop = SimLoop(0)
    uwb, est = loop.bus("uwb", KEYS), loop.bus("estimator", KEYS)
    fixes, cmds = Recorder(est), Recorder(est)
    est.subscribe(Topic.FIX, UwbFix, fixes)
    est.subscribe(Topic.CMD, Command, cmds)
    for _ in range(3):
        uwb.publish(Topic.FIX, fix(0.0))
    uwb.publish(Topic.CMD, cmd(0.0))
    loop.run_until(0.0)
    assert fixes.seqs == [0, 1, 2]
    assert cmds.seqs == [0]
    assert {m.boot for _, m in fixes.got + cmds.got} == {uwb.boot}
    assert uwb.boot != est.boot
    assert 0 <= uwb.boot < 2**31


def test_timer_ticks_on_its_grid_without_drift() -> None:
    loop = SimLoop(0)
    bus = loop.bus("uwb", KEYS)
    ticks: list[float] = []
    bus.every(0.1, ticks.append)
    loop.run_until(1000.05)
    assert len(ticks) == 10_000
    assert ticks[0] == pytest.approx(0.1, abs=1e-15)
    assert ticks[-1] == pytest.approx(1000.0, abs=1e-9)
    assert np.allclose(np.diff(ticks), 0.1, atol=1e-9, rtol=0)


def test_timer_with_start_runs_first_at_start() -> None:
    loop = SimLoop(0)
    bus = loop.bus("uwb", KEYS)
    ticks: list[float] = []
    bus.every(0.5, ticks.append, start=0.0)
    loop.run_until(1.2)
    assert ticks == [0.0, 0.5, 1.0]
    assert loop.now == 1.2


def test_skip_to_runs_no_tick_in_the_gap_but_what_a_link_delayed_and_resumes_on_the_grid() -> None:
    loop = SimLoop(0)
    uwb = loop.bus("uwb", KEYS)
    est = loop.bus("estimator", KEYS, links=[LinkConfig("estimator", "uwb/fix", delay=0.5)])
    got = Recorder(est)
    est.subscribe(Topic.FIX, UwbFix, got)
    ticks: list[float] = []
    uwb.every(0.1, ticks.append)
    loop.run_until(1.0)
    uwb.publish(Topic.FIX, fix(1.0))  # due at the estimator at 1.5, inside the gap
    loop.skip_to(1000.0)
    assert [t for t, _ in got.got] == [1.5]
    assert max(ticks) < 1.55  # the ticks up to the delayed delivery ran, none after it
    assert loop.now == 1000.0
    loop.run_until(1000.25)
    assert ticks[-3:] == pytest.approx([1000.0, 1000.1, 1000.2], abs=1e-9)  # tick k at first + k period
    with pytest.raises(ConfigError, match="before now"):
        loop.skip_to(10.0)


def test_events_at_equal_times_run_in_scheduling_order() -> None:
    loop = SimLoop(0)
    bus = loop.bus("uwb", KEYS)
    order: list[tuple[str, float]] = []
    bus.every(0.5, lambda t: order.append(("a", t)), start=0.5)
    bus.every(0.25, lambda t: order.append(("b", t)), start=0.5)
    bus.every(0.5, lambda t: order.append(("c", t)), start=0.5)
    loop.run_until(1.0)
    # At 1.0: a and c were rescheduled at 0.5, b at 0.75, so b comes last.
    assert order == [("a", 0.5), ("b", 0.5), ("c", 0.5), ("b", 0.75), ("a", 1.0), ("c", 1.0), ("b", 1.0)]


def test_timer_rejects_a_bad_period_or_a_start_in_the_past() -> None:
    loop = SimLoop(0)
    bus = loop.bus("uwb", KEYS)
    loop.run_until(1.0)
    for period in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(ConfigError, match="period"):
            bus.every(period, lambda t: None)
    with pytest.raises(ConfigError, match="start"):
        bus.every(0.1, lambda t: None, start=0.5)
    with pytest.raises(ConfigError, match="before now"):
        loop.run_until(0.5)


def test_failing_timer_is_counted_and_keeps_ticking() -> None:
    loop = SimLoop(0)
    bus = loop.bus("uwb", KEYS)
    ticks: list[float] = []

    def tick(now: float) -> None:
        ticks.append(now)
        if len(ticks) == 2:
            raise RuntimeError("boom")

    bus.every(1.0, tick)
    loop.run_until(4.0)
    assert ticks == [1.0, 2.0, 3.0, 4.0]
    assert bus.drop_counts()["timer/callback_error"] == 1


# Link emulation in simulated time.

def test_link_delay_shifts_every_delivery_by_exactly_the_delay() -> None:
    loop = SimLoop(0)
    uwb = loop.bus("uwb", KEYS)
    est = loop.bus("estimator", KEYS, links=[LinkConfig("estimator", "uwb/fix", delay=0.05)])
    ctl = loop.bus("controller", KEYS)  # no link: ideal
    est_rec, ctl_rec = Recorder(est), Recorder(ctl)
    est.subscribe(Topic.FIX, UwbFix, est_rec)
    ctl.subscribe(Topic.FIX, UwbFix, ctl_rec)
    publish_fixes(uwb, 0.1)
    loop.run_until(10.0)
    assert len(ctl_rec.got) == 100
    assert len(est_rec.got) == 99  # the fix of 10.0 arrives at 10.05, after the end
    assert all(abs(t - m.stamp - 0.05) < 1e-12 for t, m in est_rec.got)
    assert all(t == m.stamp for t, m in ctl_rec.got)


def test_link_loss_fraction_and_its_counter() -> None:
    loop = SimLoop(1)
    uwb = loop.bus("uwb", KEYS)
    est = loop.bus("estimator", KEYS, links=[LinkConfig("estimator", "uwb/fix", loss=0.2)])
    rec = Recorder(est)
    est.subscribe(Topic.FIX, UwbFix, rec)
    publish_fixes(uwb, 0.01)
    loop.run_until(100.005)
    published = 10_000
    lost = fix_drops(est)["uwb/fix/link_loss"]
    assert lost + len(rec.got) == published
    assert stats.binomtest(lost, published, 0.2).pvalue > 1e-3


def test_link_jitter_latency_is_gaussian() -> None:
    loop = SimLoop(2)
    uwb = loop.bus("uwb", KEYS)
    link = LinkConfig("estimator", "uwb/fix", delay=0.1, jitter=0.002)
    est = loop.bus("estimator", KEYS, links=[link])
    rec = Recorder(est)
    est.subscribe(Topic.FIX, UwbFix, rec)
    publish_fixes(uwb, 0.05)
    loop.run_until(250.0)
    latency = np.array([t - m.stamp for t, m in rec.got])
    assert len(latency) >= 4990
    assert stats.kstest(latency, stats.norm(loc=0.1, scale=0.002).cdf).pvalue > 1e-3


def test_jitter_that_reorders_drops_the_late_messages_as_out_of_order() -> None:
    loop = SimLoop(3)
    uwb = loop.bus("uwb", KEYS)
    est = loop.bus("estimator", KEYS, links=[
        LinkConfig("estimator", "uwb/fix", delay=0.05, jitter=0.05, loss=0.1)])
    rec = Recorder(est)
    est.subscribe(Topic.FIX, UwbFix, rec)
    published = []

    def publish(now: float) -> None:
        if now < 20.0:
            uwb.publish(Topic.FIX, fix(now))
            published.append(now)

    uwb.every(0.01, publish)
    loop.run_until(20.5)  # every fix has arrived: P(delay > 0.5 s) ~ Phi(-9)
    drops = fix_drops(est)
    assert drops["uwb/fix/out_of_order"] > 0
    assert len(rec.got) + drops["uwb/fix/link_loss"] + drops["uwb/fix/out_of_order"] == len(published)
    assert all(a < b for a, b in itertools.pairwise(rec.seqs))


def test_link_command_changes_the_named_service_link_at_run_time() -> None:
    loop = SimLoop(0)
    uwb, dash = loop.bus("uwb", KEYS), loop.bus("dashboard", KEYS)
    est, ctl = loop.bus("estimator", KEYS), loop.bus("controller", KEYS)
    est_rec, ctl_rec = Recorder(est), Recorder(ctl)
    est.subscribe(Topic.FIX, UwbFix, est_rec)
    ctl.subscribe(Topic.FIX, UwbFix, ctl_rec)
    publish_fixes(uwb, 0.1, start=0.05)
    dash.every(100.0, lambda now: dash.publish(Topic.LINK_CMD, link_cmd(now, "uwb/fix", 0.3)), start=1.0)
    loop.run_until(3.0)
    latency = [(round(m.stamp, 6), round(t - m.stamp, 6)) for t, m in est_rec.got]
    assert all(lat == 0.0 for stamp, lat in latency if stamp < 1.0)
    assert all(lat == 0.3 for stamp, lat in latency if stamp > 1.0)
    assert all(t == m.stamp for t, m in ctl_rec.got)
    assert est.links.settings()["uwb/fix"].delay == 0.3


def test_link_command_for_an_unknown_topic_is_counted_not_applied() -> None:
    loop = SimLoop(0)
    dash, est = loop.bus("dashboard", KEYS), loop.bus("estimator", KEYS)
    dash.publish(Topic.LINK_CMD, link_cmd(0.0, "nope", 1.0))
    loop.run_until(0.0)
    assert est.drop_counts() == {"control/link/unknown_topic": 1}
    assert "nope" not in est.links.settings()


def run_flight(seed: int) -> list[tuple[Any, ...]]:
    loop = SimLoop(seed)
    links = [LinkConfig("estimator", "uwb/fix", delay=0.02, jitter=0.01, loss=0.1),
             LinkConfig("controller", "uwb/fix", delay=0.0, jitter=0.005, loss=0.3)]
    uwb = loop.bus("uwb", KEYS, links)
    log: list[tuple[Any, ...]] = []

    def listen(bus: SimBus) -> None:
        bus.subscribe(Topic.FIX, UwbFix,
                      lambda m: log.append((bus.service, bus.now(), m.seq, m.boot, m.stamp)))
        bus.subscribe(Topic.HEALTH, ServiceHealth,
                      lambda m: log.append((bus.service, bus.now(), m.service, m.received,
                                            sorted(m.dropped.items()))), service="*")

    for name in ("estimator", "controller", "dashboard"):
        listen(loop.bus(name, KEYS, links))
    publish_fixes(uwb, 0.05)
    loop.run_until(30.0)
    return log


def test_same_seed_gives_identical_delivery_logs() -> None:
    first, second = run_flight(11), run_flight(11)
    assert len(first) > 1000
    assert first == second
    assert first != run_flight(12)


# The receive path: every malformed payload class is dropped with its reason.

MALFORMED = [
    ("garbage", b"\xc1\x00\xff"),
    ("garbage", b""),
    ("garbage", pack([1, 2, 3])),
    ("wrong_version", pack(fix_body(v=SCHEMA_VERSION + 1))),
    ("wrong_version", pack(fix_body(v=SCHEMA_VERSION - 1))),
    ("wrong_version", pack({k: v for k, v in fix_body(v=1, extra=1).items() if k != "n_used"})),  # other layout
    ("wrong_type", pack(fix_body(t="cmd"))),
    ("missing_field", pack({k: v for k, v in fix_body().items() if k != "n_used"})),
    ("missing_field", pack({k: v for k, v in fix_body().items() if k != "seq"})),
    ("missing_field", pack({k: v for k, v in fix_body().items() if k != "v"})),
    ("missing_field", pack({k: v for k, v in fix_body().items() if k != "t"})),
    ("unknown_field", pack(fix_body(extra=1))),
    ("bad_type", pack(fix_body(n_used="4"))),
    ("bad_type", pack(fix_body(position="1,2,3"))),
    ("bad_type", pack(fix_body(filtered=1))),
    ("bad_type", pack(fix_body(residual_rms=None))),
    ("bad_type", pack(fix_body(stamp="now"))),
    ("bad_shape", pack(fix_body(position=[1.0, 2.0]))),
    ("bad_shape", pack(fix_body(position=[1.0, 2.0, 3.0, 4.0]))),
    ("non_finite", pack(fix_body(position=[1.0, math.nan, 3.0]))),
    ("non_finite", pack(fix_body(residual_rms=math.inf))),
    ("non_finite", pack(fix_body(stamp=-math.inf))),
    ("bad_value", pack(fix_body(seq=-1))),
    ("future_stamp", pack(fix_body(stamp=5.0 + 1.5))),
    ("stale_stamp", pack(fix_body(stamp=5.0 - 10.5))),
]


@pytest.mark.parametrize(("reason", "payload"), MALFORMED,
                         ids=[f"{r}-{i}" for i, (r, _) in enumerate(MALFORMED)])
def test_malformed_payload_is_dropped_with_its_reason(reason: str, payload: bytes) -> None:
    loop = SimLoop(0)
    est = loop.bus("estimator", KEYS, bus_cfg=BusConfig(max_future=1.0, max_age=10.0))
    rec = Recorder(est)
    est.subscribe(Topic.FIX, UwbFix, rec)
    loop.run_until(5.0)
    loop.inject(Topic.FIX, payload)
    loop.inject(FIX_KEY, pack(fix_body(stamp=5.0, seq=7)))  # a good one still gets through
    loop.run_until(5.0)
    assert fix_drops(est) == {f"uwb/fix/{reason}": 1}
    assert rec.seqs == [7]
    assert rec.got[0][1] == UwbFix(stamp=5.0, seq=7, boot=12345, position=[1.0, 2.0, 3.0], n_used=4,
                                   residual_rms=0.01, filtered=False)


def test_stamps_at_the_limits_are_accepted() -> None:
    loop = SimLoop(0)
    est = loop.bus("estimator", KEYS, bus_cfg=BusConfig(max_future=1.0, max_age=10.0))
    rec = Recorder(est)
    est.subscribe(Topic.FIX, UwbFix, rec)
    loop.run_until(20.0)
    loop.inject(Topic.FIX, pack(fix_body(stamp=21.0, seq=0)))
    loop.inject(Topic.FIX, pack(fix_body(stamp=10.0, seq=1)))
    loop.run_until(20.0)
    assert rec.seqs == [0, 1]
    assert fix_drops(est) == {}


def test_duplicate_and_reordered_sequence_numbers_are_dropped_per_publisher_boot() -> None:
    loop = SimLoop(0)
    est = loop.bus("estimator", KEYS)
    rec = Recorder(est)
    est.subscribe(Topic.FIX, UwbFix, rec)
    for seq, boot in [(0, 1), (1, 1), (1, 1), (3, 1), (2, 1), (4, 1), (0, 2), (1, 2), (5, 1)]:
        loop.inject(Topic.FIX, pack(fix_body(stamp=0.0, seq=seq, boot=boot)))
    loop.run_until(0.0)
    assert [(m.seq, m.boot) for _, m in rec.got] == [(0, 1), (1, 1), (3, 1), (4, 1), (0, 2), (1, 2), (5, 1)]
    assert fix_drops(est) == {"uwb/fix/duplicate_seq": 1, "uwb/fix/out_of_order": 1}


def test_each_subscription_keeps_its_own_sequence_state() -> None:
    loop = SimLoop(0)
    uwb, est = loop.bus("uwb", KEYS), loop.bus("estimator", KEYS)
    a, b = Recorder(est), Recorder(est)
    est.subscribe(Topic.FIX, UwbFix, a)
    est.subscribe(Topic.FIX, UwbFix, b)
    uwb.publish(Topic.FIX, fix(0.0))
    uwb.publish(Topic.FIX, fix(0.0))
    loop.run_until(0.0)
    assert a.seqs == b.seqs == [0, 1]
    assert fix_drops(est) == {}


def test_callback_exception_is_counted_logged_and_the_service_keeps_going(
        caplog: pytest.LogCaptureFixture) -> None:
    loop = SimLoop(0)
    uwb, est = loop.bus("uwb", KEYS), loop.bus("estimator", KEYS)
    seen: list[int] = []

    def callback(msg: UwbFix) -> None:
        seen.append(msg.seq)
        if msg.seq == 1:
            raise ZeroDivisionError("bad fix")

    est.subscribe(Topic.FIX, UwbFix, callback)
    publish_fixes(uwb, 0.1)
    with caplog.at_level(logging.WARNING, logger="uwbquad.common.bus.base"):
        loop.run_until(0.45)
    assert seen == [0, 1, 2, 3]
    assert fix_drops(est) == {"uwb/fix/callback_error": 1}
    [record] = [r for r in caplog.records if "callback_error" in r.getMessage()]
    assert record.exc_info is not None and record.exc_info[0] is ZeroDivisionError


def test_drop_logging_is_rate_limited_with_the_running_count(
        caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch) -> None:
    wall = [100.0]
    monkeypatch.setattr("uwbquad.common.bus.base.time.monotonic", lambda: wall[0])
    loop = SimLoop(0)
    est = loop.bus("estimator", KEYS)
    est.subscribe(Topic.FIX, UwbFix, lambda m: None)
    with caplog.at_level(logging.WARNING, logger="uwbquad.common.bus.base"):
        for step in range(300):
            wall[0] = 100.0 + 0.02 * step   # 300 garbage payloads over 6 s of wall time
            loop.inject(Topic.FIX, b"\xc1")
            loop.run_until(loop.now)
    lines = [r.getMessage() for r in caplog.records if "uwb/fix/garbage" in r.getMessage()]
    assert len(lines) == 2
    assert "(1 so far)" in lines[0]
    assert "(251 so far)" in lines[1]  # the first drop at or after 5 s: step 250
    assert fix_drops(est) == {"uwb/fix/garbage": 300}


fix_fields = st.sampled_from(["t", "v", "stamp", "seq", "boot", "position", "n_used", "residual_rms",
                              "filtered", "other"])
wire_values = st.recursive(
    st.none() | st.booleans() | st.integers(-2**40, 2**40) | st.floats() | st.text(max_size=5)
    | st.binary(max_size=5),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=3), inner, max_size=3),
    max_leaves=4)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(payloads=st.lists(
    st.binary(max_size=64)
    | st.dictionaries(fix_fields, wire_values).map(lambda d: pack({**fix_body(), **d})),
    min_size=1, max_size=4))
def test_fuzzed_payloads_never_raise_and_are_all_accounted_for(payloads: list[bytes]) -> None:
    loop = SimLoop(0)
    est = loop.bus("estimator", KEYS)
    rec = Recorder(est)
    est.subscribe(Topic.FIX, UwbFix, rec)
    loop.run_until(1.0)
    for payload in payloads:
        loop.inject(Topic.FIX, payload)
    loop.run_until(1.0)
    assert est.received == len(payloads)
    assert len(rec.got) + sum(fix_drops(est).values()) == len(payloads)
    for _, msg in rec.got:
        assert all(math.isfinite(x) for x in msg.position)


# Health, state, keys and closing.

def test_health_messages_carry_each_service_counters_and_state() -> None:
    loop = SimLoop(0)
    uwb, est, dash = (loop.bus(s, KEYS) for s in ("uwb", "estimator", "dashboard"))
    health: list[tuple[float, ServiceHealth]] = []
    dash.subscribe(Topic.HEALTH, ServiceHealth, lambda m: health.append((dash.now(), m)), service="*")
    only_uwb: list[ServiceHealth] = []
    dash.subscribe(Topic.HEALTH, ServiceHealth, only_uwb.append, service="uwb")
    est.subscribe(Topic.FIX, UwbFix, lambda m: None)
    est.set_state("kf")
    publish_fixes(uwb, 0.5, start=0.25)
    loop.inject(Topic.FIX, b"junk", keys=KEYS)
    loop.run_until(3.5)
    assert [(t, m.service) for t, m in health] == [
        (t, s) for t in (1.0, 2.0, 3.0) for s in ("uwb", "estimator", "dashboard")]
    last = {m.service: m for _, m in health if m.stamp == 3.0}
    assert last["estimator"] == ServiceHealth(
        stamp=3.0, seq=2, boot=est.boot, service="estimator", received=7, published=2,
        dropped={"uwb/fix/garbage": 1}, state="kf")
    assert last["uwb"].published == 6 + 2
    assert [m.service for m in only_uwb] == ["uwb"] * 3


def test_key_matching_agrees_with_zenoh() -> None:
    cases = [("a/b/c", "a/b/c"), ("a/b/*", "a/b/c"), ("a/b/*", "a/b"), ("a/b/*", "a/b/c/d"),
             ("a/**", "a"), ("a/**", "a/b/c"), ("a/**/c", "a/c"), ("a/**/c", "a/x/y/c"), ("*/b", "a/b"),
             ("a/*/c/**", "a/b/c"), ("a/*/c/**", "a/b/d"),
             # verbatim chunks (a fleet's bundles, common/bus/bundle.py): only themselves match them
             ("a/*/c", "a/@fleet/c"), ("a/**", "a/@fleet/c"), ("a/**/c", "a/@fleet/c"), ("a/@fleet/*", "a/@fleet/c"),
             ("**/@fleet/**", "a/@fleet/b/c"), ("a/@fleet/c", "a/@fleet/c"), ("**/c", "@x/c")]
    for expr, key in cases:
        assert key_matches(expr, key) == zenoh.KeyExpr(expr).includes(zenoh.KeyExpr(key)), (expr, key)


@settings(max_examples=300, deadline=None)
@given(expr=st.lists(st.sampled_from(["a", "b", "@b", "*", "**"]), min_size=1, max_size=5),
       key=st.lists(st.sampled_from(["a", "b", "@b"]), min_size=1, max_size=5))
def test_key_matching_agrees_with_zenoh_on_random_expressions(expr: list[str], key: list[str]) -> None:
    text = "/".join(expr)
    try:
        zexpr = zenoh.KeyExpr(text)
    except zenoh.ZError:
        assume(False)
        return
    assume(str(zexpr) == text)  # canonical forms only ("**/**" is not one)
    assert key_matches(text, "/".join(key)) == zexpr.includes(zenoh.KeyExpr("/".join(key)))


def test_closed_bus_stops_its_timers_and_deliveries() -> None:
    loop = SimLoop(0)
    uwb, est = loop.bus("uwb", KEYS), loop.bus("estimator", KEYS, links=[
        LinkConfig("estimator", "uwb/fix", delay=0.5)])
    rec = Recorder(est)
    est.subscribe(Topic.FIX, UwbFix, rec)
    ticks: list[float] = []
    est.every(0.1, ticks.append)
    publish_fixes(uwb, 0.1)
    loop.run_until(1.0)
    with est:
        pass
    loop.run_until(5.0)
    assert len(rec.got) == 5      # fixes 0.1 .. 0.5 arrived by 1.0; the rest were in flight or later
    assert len(ticks) == 10
    est.publish(Topic.CMD, cmd(5.0))
    assert est.drop_counts()["cmd/bus_closed"] == 1


def test_inject_by_topic_needs_keys_when_the_loop_has_several() -> None:
    loop = SimLoop(0)
    loop.bus("uwb", KEYS)
    loop.bus("uwb", Keys("test", "uav1"))
    with pytest.raises(ConfigError, match="keys="):
        loop.inject(Topic.FIX, b"x")


def test_unknown_topic_and_alive_publication_are_refused() -> None:
    loop = SimLoop(0)
    bus = loop.bus("uwb", KEYS)
    with pytest.raises(ConfigError, match="topic"):
        bus.publish("no/such", fix(0.0))
    with pytest.raises(ConfigError, match="liveliness"):
        bus.publish(Topic.ALIVE, fix(0.0))
    with pytest.raises(ConfigError, match="liveliness"):
        bus.subscribe(Topic.ALIVE, UwbFix, lambda m: None)
