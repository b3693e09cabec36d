"""ZenohBus on real zenoh sessions: a Python router on 127.0.0.1 (free port, multicast off) and
peers/clients connected to it, all in this process. Waits are events with deadlines; the few
wall-time bounds are loose (a 200 ms injected delay must show between 190 and 600 ms)."""

from __future__ import annotations

import argparse
import itertools
import json
import math
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import replace
from typing import Any

import msgpack
import pytest
import zenoh

from tests.conftest import Router
from uwbquad.app.launcher import run_service
from uwbquad.common.bus.sim_bus import SimLoop
from uwbquad.common.bus.zenoh_bus import ZenohBus
from uwbquad.common.bus.zenoh_config import add_zenoh_args, config_from_args, make_config
from uwbquad.common.config import BusConfig, LinkConfig, StackConfig
from uwbquad.common.errors import ConfigError
from uwbquad.common.keys import Keys, Topic
from uwbquad.common.messages import SCHEMA_VERSION, LinkCommand, ServiceHealth, UwbFix

DEADLINE = 5.0  # s: how long any awaited event may take before the test fails


def wait_until(predicate: Callable[[], bool], timeout: float = DEADLINE) -> bool:
    """Poll `predicate` every 10 ms until it holds or `timeout` s pass."""
    give_up = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > give_up:
            return False
        time.sleep(0.01)
    return True


@contextmanager
def spinning(*buses: ZenohBus) -> Iterator[None]:
    """Each bus spins in its own thread; on exit stop() and join (failing if a thread hangs)."""
    threads = [threading.Thread(target=bus.spin, name=f"spin-{bus.service}") for bus in buses]
    for t in threads:
        t.start()
    try:
        yield
    finally:
        for bus in buses:
            bus.stop()
        for t in threads:
            t.join(timeout=DEADLINE)
        assert not any(t.is_alive() for t in threads), "spin did not return after stop()"


def fix(stamp: float) -> UwbFix:
    return UwbFix(stamp=stamp, position=[1.0, 2.0, 3.0], n_used=4, residual_rms=0.01, filtered=False)


def fix_publisher(bus: ZenohBus, period: float = 0.05) -> float:
    """Publish a fix every `period` s until the test ends (subscriptions take a moment to route);
    returns the time of the first tick."""
    start = bus.now()
    bus.every(period, lambda now: bus.publish(Topic.FIX, fix(now)),
              start=start)
    return start


class Inbox:
    """Collects (bus time at delivery, message) and signals when `n` have arrived."""

    def __init__(self, bus: ZenohBus, n: int = 1) -> None:
        self.bus = bus
        self.n = n
        self.got: list[tuple[float, Any]] = []
        self.full = threading.Event()

    def __call__(self, msg: Any) -> None:
        self.got.append((self.bus.now(), msg))
        if len(self.got) >= self.n:
            self.full.set()


def test_publish_subscribe_round_trip_through_the_router(zenoh_router: Router, keys: Keys) -> None:
    with (ZenohBus("uwb", keys, conf=zenoh_router.client_config()) as uwb,
          ZenohBus("estimator", keys, conf=zenoh_router.peer_config()) as est):
        inbox = Inbox(est, n=3)
        est.subscribe(Topic.FIX, UwbFix, inbox)
        fix_publisher(uwb)
        with spinning(uwb, est):
            assert inbox.full.wait(DEADLINE)
        first_seq = inbox.got[0][1].seq
        for i, (t, msg) in enumerate(inbox.got):
            assert msg == UwbFix(stamp=msg.stamp, seq=first_seq + i, boot=uwb.boot, n_used=4,
                                 position=[1.0, 2.0, 3.0], residual_rms=0.01, filtered=False)
            assert msg.stamp <= t
        assert {k: v for k, v in est.drop_counts().items() if k.startswith("uwb/fix/")} == {}


def test_injected_delay_is_observed_in_wall_time(zenoh_router: Router, keys: Keys) -> None:
    session = zenoh.open(zenoh_router.peer_config())
    try:
        uwb = ZenohBus("uwb", keys, session=session)
        est = ZenohBus("estimator", keys, conf=zenoh_router.peer_config(),
                       links=[LinkConfig("estimator", "uwb/fix", delay=0.2)])
        inbox = Inbox(est, n=5)
        est.subscribe(Topic.FIX, UwbFix, inbox)
        fix_publisher(uwb)
        with spinning(uwb, est):
            assert inbox.full.wait(DEADLINE)
        latencies = [t - msg.stamp for t, msg in inbox.got]
        assert all(0.19 <= lat <= 0.6 for lat in latencies), latencies
        uwb.close()
        est.close()
        assert not session.is_closed()  # a session passed in belongs to the caller
    finally:
        session.close()


def test_time_scale_paces_timers_and_links_in_bus_time(zenoh_router: Router, keys: Keys) -> None:
    # At 4x, 0.4 s of bus time is 0.1 s of wall time; latency and periods are measured on the bus clock.
    epoch = time.time()
    with (ZenohBus("uwb", keys, conf=zenoh_router.peer_config(), time_scale=4.0, epoch=epoch) as uwb,
          ZenohBus("estimator", keys, conf=zenoh_router.peer_config(), time_scale=4.0, epoch=epoch,
                   links=[LinkConfig("estimator", "uwb/fix", delay=0.8)]) as est):
        assert 0.0 <= est.now() < 4.0 * DEADLINE
        inbox = Inbox(est, n=4)
        est.subscribe(Topic.FIX, UwbFix, inbox)
        start = fix_publisher(uwb, period=0.4)
        with spinning(uwb, est):
            assert inbox.full.wait(DEADLINE)
        latencies = [t - msg.stamp for t, msg in inbox.got]
        assert all(0.79 <= lat <= 2.4 for lat in latencies), latencies
        # The k-th tick (seq k, or later if ticks were skipped) never runs before start + k * 0.4.
        assert all(msg.stamp >= start + msg.seq * 0.4 for _, msg in inbox.got), (start, inbox.got)


def test_link_command_over_zenoh_reconfigures_the_named_service(zenoh_router: Router, keys: Keys) -> None:
    with (ZenohBus("dashboard", keys, conf=zenoh_router.peer_config()) as dash,
          ZenohBus("estimator", keys, conf=zenoh_router.peer_config()) as est):
        dash.every(0.05, lambda now: dash.publish(Topic.LINK_CMD, LinkCommand(
            stamp=now, service="estimator", topic="uwb/fix", delay=0.15, jitter=0.01, loss=0.05)))
        with spinning(dash, est):
            assert wait_until(lambda: "uwb/fix" in est.links.settings())
        settings = est.links.settings()["uwb/fix"]
        assert (settings.delay, settings.jitter, settings.loss) == (0.15, 0.01, 0.05)
        assert "uwb/fix" not in dash.links.settings()


def raw_fix(**changes: Any) -> bytes:
    body: dict[str, Any] = {"t": "fix", "v": SCHEMA_VERSION, "stamp": time.time(), "seq": 0, "boot": 99,
                            "position": [1.0, 2.0, 3.0], "n_used": 4, "residual_rms": 0.01,
                            "filtered": False}
    body.update(changes)
    return msgpack.packb({k: v for k, v in body.items() if v is not ...}, use_bin_type=True)  # ...: left out


def test_malformed_payloads_from_a_raw_publisher_are_dropped_and_counted(
        zenoh_router: Router, zenoh_session: Callable[[str], zenoh.Session], keys: Keys) -> None:
    raw = zenoh_session("client")
    with ZenohBus("estimator", keys, conf=zenoh_router.peer_config()) as est:
        inbox = Inbox(est, n=1)
        est.subscribe(Topic.FIX, UwbFix, inbox)
        pub = raw.declare_publisher(keys.key(Topic.FIX), congestion_control=zenoh.CongestionControl.BLOCK)
        with spinning(est):
            # Probe with good fixes (boot 98) until one gets through (zenoh may drop what is put while
            # the route is still being set up, even once matching_status is true); then one last probe,
            # after which nothing of ours is in flight; then the batch, once.
            sent: list[int] = []

            def probe() -> bool:
                sent.append(len(sent))
                pub.put(raw_fix(boot=98, seq=sent[-1]))
                return bool(inbox.got)

            assert wait_until(probe)
            pub.put(raw_fix(boot=98, seq=len(sent)))
            assert wait_until(lambda: inbox.got[-1][1].seq == len(sent))
            received_before = est.received
            now = time.time()
            payloads = [
                b"\xc1 not msgpack", raw_fix(v=7), raw_fix(t="cmd"), raw_fix(position=[1.0, 2.0]),
                raw_fix(residual_rms=math.nan), raw_fix(n_used=None), raw_fix(n_used=...),
                raw_fix(stamp=now + 60.0),
                raw_fix(stamp=now - 60.0), raw_fix(seq=5), raw_fix(seq=5), raw_fix(seq=4),
                raw_fix(seq=6),  # the only good one after seq 5: last, so it marks the end
            ]
            for payload in payloads:
                pub.put(payload)
            assert wait_until(lambda: [m.seq for _, m in inbox.got if m.boot == 99] == [5, 6]), inbox.got
        pub.undeclare()
        assert {k: v for k, v in est.drop_counts().items() if k.startswith("uwb/fix/")} == {
            "uwb/fix/garbage": 1, "uwb/fix/wrong_version": 1, "uwb/fix/wrong_type": 1,
            "uwb/fix/bad_shape": 1, "uwb/fix/non_finite": 1, "uwb/fix/bad_type": 1, "uwb/fix/missing_field": 1,
            "uwb/fix/future_stamp": 1, "uwb/fix/stale_stamp": 1, "uwb/fix/duplicate_seq": 1,
            "uwb/fix/out_of_order": 1}
        assert est.received == received_before + len(payloads)


def test_liveliness_appears_and_disappears_when_a_bus_closes(zenoh_router: Router, keys: Keys) -> None:
    changes: list[tuple[str, bool]] = []
    with ZenohBus("dashboard", keys, conf=zenoh_router.peer_config()) as dash:
        dash.watch_liveliness(lambda name, alive: changes.append((name, alive)))
        with spinning(dash):
            assert wait_until(lambda: ("dashboard", True) in changes)
            uwb = ZenohBus("uwb", keys, conf=zenoh_router.client_config())
            assert wait_until(lambda: ("uwb", True) in changes)
            assert dash.alive_services() == {"dashboard", "uwb"}
            uwb.close()
            assert wait_until(lambda: ("uwb", False) in changes)
            assert dash.alive_services() == {"dashboard"}
        assert changes == [("dashboard", True), ("uwb", True), ("uwb", False)]


def test_stop_returns_spin_promptly_from_another_thread(zenoh_router: Router, keys: Keys) -> None:
    with ZenohBus("uwb", keys, conf=zenoh_router.peer_config()) as bus:
        bus.every(3600.0, lambda now: None)  # nothing due for an hour: spin would sleep
        started = threading.Event()
        bus.call_soon(started.set)
        thread = threading.Thread(target=bus.spin)
        thread.start()
        assert started.wait(DEADLINE)
        t0 = time.monotonic()
        bus.stop()
        thread.join(timeout=DEADLINE)
        assert not thread.is_alive()
        assert time.monotonic() - t0 < 1.0  # loose: the design target is ~0.1 s


def test_spin_returns_when_its_stop_event_is_set_or_its_timeout_passes(
        zenoh_router: Router, keys: Keys) -> None:
    with ZenohBus("uwb", keys, conf=zenoh_router.peer_config()) as bus:
        stop = threading.Event()
        thread = threading.Thread(target=bus.spin, args=(stop,))
        thread.start()
        stop.set()
        thread.join(timeout=DEADLINE)
        assert not thread.is_alive()
        ticks: list[float] = []
        bus.every(0.02, ticks.append)
        bus.spin(timeout=0.3)
        assert ticks  # it ran timers while spinning
        assert all(b > a for a, b in itertools.pairwise(ticks))


def test_callbacks_and_call_soon_run_in_the_spinning_thread_and_errors_are_counted(
        zenoh_router: Router, keys: Keys) -> None:
    with (ZenohBus("uwb", keys, conf=zenoh_router.peer_config()) as uwb,
          ZenohBus("estimator", keys, conf=zenoh_router.peer_config()) as est):
        threads: set[str] = set()

        def callback(msg: UwbFix) -> None:
            threads.add(threading.current_thread().name)
            raise ValueError("service bug")

        est.subscribe(Topic.FIX, UwbFix, callback)
        est.call_soon(lambda: threads.add(threading.current_thread().name))
        est.call_soon(lambda: 1 / 0)
        fix_publisher(uwb)
        with spinning(uwb, est):
            assert wait_until(lambda: est.drop_counts().get("uwb/fix/callback_error", 0) >= 3)
        assert threads == {"spin-estimator"}
        assert est.drop_counts()["call_soon/callback_error"] == 1


def test_no_thread_is_left_alive_after_close(zenoh_router: Router, keys: Keys) -> None:
    baseline = set(threading.enumerate())
    uwb = ZenohBus("uwb", keys, conf=zenoh_router.client_config())
    est = ZenohBus("estimator", keys, conf=zenoh_router.peer_config())
    inbox = Inbox(est)
    est.subscribe(Topic.FIX, UwbFix, inbox)
    est.watch_liveliness(lambda name, alive: None)
    fix_publisher(uwb)
    with spinning(uwb, est):
        assert inbox.full.wait(DEADLINE)
    assert set(threading.enumerate()) - baseline  # zenoh made callback threads
    uwb.close()
    est.close()
    est.close()  # idempotent
    assert wait_until(lambda: set(threading.enumerate()) <= baseline), set(threading.enumerate()) - baseline
    uwb.publish(Topic.FIX, fix(0.0))
    assert uwb.drop_counts()["uwb/fix/bus_closed"] == 1


def test_health_is_published_over_zenoh(zenoh_router: Router, keys: Keys) -> None:
    with (ZenohBus("uwb", keys, conf=zenoh_router.peer_config(), bus_cfg=BusConfig(health_period=0.05)) as uwb,
          ZenohBus("dashboard", keys, conf=zenoh_router.peer_config()) as dash):
        uwb.set_state("ranging")
        inbox = Inbox(dash, n=2)
        dash.subscribe(Topic.HEALTH, ServiceHealth, inbox, service="uwb")
        with spinning(uwb, dash):
            assert inbox.full.wait(DEADLINE)
        health = inbox.got[-1][1]
        assert (health.service, health.state, health.boot) == ("uwb", "ranging", uwb.boot)
        assert health.published == health.seq  # only health so far, each counted before the next


def test_the_mission_clock_is_given_or_starts_when_the_bus_is_built(zenoh_router: Router, keys: Keys) -> None:
    epoch = time.time() - 100.0
    with (ZenohBus("uwb", keys, conf=zenoh_router.peer_config(), time_scale=2.0, epoch=epoch,
                   mission_start=150.0) as given,
          ZenohBus("estimator", keys, conf=zenoh_router.peer_config(), time_scale=2.0, epoch=epoch) as default):
        assert (given.time_scale, given.mission_start) == (2.0, 150.0)
        assert given.mission_time(160.0) == 10.0
        before = given.now()
        elapsed = given.mission_time()
        assert before - 150.0 <= elapsed <= given.now() - 150.0
        # Default: the bus time at construction (about 200 s here: 100 s of wall time at 2x).
        assert 200.0 <= default.mission_start <= default.now()
    with pytest.raises(ConfigError, match="mission_start"):
        ZenohBus("uwb", keys, conf=zenoh_router.peer_config(), mission_start=math.inf)


def sim_link_losses(cfg: StackConfig, n: int) -> int:
    """How many of n fixes the estimator's configured uwb/fix link loses on SimLoop(cfg.seed)."""
    loop = SimLoop(cfg.seed)
    keys = Keys(cfg.root, cfg.vehicle)
    uwb, est = loop.bus("uwb", keys), loop.bus("estimator", keys, links=cfg.links)
    est.subscribe(Topic.FIX, UwbFix, lambda m: None)
    for i in range(n):
        uwb.publish(Topic.FIX, lossy_fix(float(i)))
    loop.run_until(0.0)
    return est.drop_counts().get("uwb/fix/link_loss", 0)


def lossy_fix(stamp: float) -> UwbFix:
    return UwbFix(stamp=stamp, position=[0.0, 0.0, 0.0], n_used=0, residual_rms=0.0, filtered=False)


def test_uwbquad_run_draws_link_loss_from_the_configurations_seed(zenoh_router: Router, key_root: str) -> None:
    n = 200
    cfg = StackConfig(root=key_root, seed=7, links=(LinkConfig("estimator", "uwb/fix", loss=0.5),),
                      bus=BusConfig(health_period=0.1, max_age=1e9, max_future=1e9))
    # The seed decides which (and so how many) fixes are lost: seeds 7 and 0 lose different numbers.
    expected = sim_link_losses(cfg, n)
    assert expected != sim_link_losses(replace(cfg, seed=0), n)
    stop = threading.Event()
    service = threading.Thread(target=run_service, args=("estimator", cfg, zenoh_router.client_config()),
                               kwargs={"stop": stop}, daemon=True)
    keys = Keys(cfg.root, cfg.vehicle)
    with ZenohBus("uwb", keys, conf=zenoh_router.peer_config(), bus_cfg=cfg.bus) as uwb:
        health: list[ServiceHealth] = []
        uwb.subscribe(Topic.HEALTH, ServiceHealth, health.append, service="estimator")
        service.start()
        try:
            with spinning(uwb):
                assert wait_until(lambda: bool(health)), "the estimator's first health message"
                for i in range(n):
                    uwb.publish(Topic.FIX, lossy_fix(uwb.now() - n + i))
                assert wait_until(lambda: health[-1].received >= n), health[-1:]
        finally:
            stop.set()
            service.join(DEADLINE)
    assert not service.is_alive()
    assert health[-1].received == n
    assert health[-1].dropped.get("uwb/fix/link_loss", 0) == expected


# zenoh configuration helpers.

def test_make_config_sets_the_keys_of_stack_facts() -> None:
    conf = make_config("client", connect=["tcp/127.0.0.1:7447"], extra=["transport/unicast/max_links:2"],
                       wait_for_router=True)
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("scouting/delay")) == 0
    assert json.loads(conf.get_json("connect/timeout_ms")) == -1
    assert json.loads(conf.get_json("transport/unicast/max_links")) == 2


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"mode": "server"}, "mode"),
    ({"extra": ["no-colon"]}, "KEY:JSON5VALUE"),
    ({"extra": ["not/a/key:1"]}, "not/a/key"),
    ({"extra": ["mode:{"]}, "mode"),
])
def test_make_config_refuses_bad_values_naming_them(kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        make_config(**kwargs)


def test_cli_flags_build_the_same_config(tmp_path: Any) -> None:
    parser = argparse.ArgumentParser()
    add_zenoh_args(parser)
    ns = parser.parse_args(["--mode", "router", "--listen", "tcp/127.0.0.1:7448",
                            "--cfg", "connect/timeout_ms:-1", "--cfg", 'metadata:{"name":"x:y"}'])
    conf = config_from_args(ns)
    assert json.loads(conf.get_json("mode")) == "router"
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7448"]
    assert json.loads(conf.get_json("connect/timeout_ms")) == -1
    assert json.loads(conf.get_json("metadata")) == {"name": "x:y"}
    path = tmp_path / "zenoh.json5"
    path.write_text('{ mode: "client", connect: { endpoints: ["tcp/10.0.0.1:7447"] } }')
    conf = config_from_args(parser.parse_args(["--zenoh-config", str(path), "--connect", "tcp/127.0.0.1:9"]))
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:9"]
    assert json.loads(config_from_args(parser.parse_args([])).get_json("mode")) == "peer"
    client = config_from_args(parser.parse_args(["--mode", "client", "--connect", "tcp/127.0.0.1:9"]))
    assert json.loads(client.get_json("connect/timeout_ms")) == -1  # a client waits for its router
    service_parser = argparse.ArgumentParser()
    add_zenoh_args(service_parser, default_mode="client")
    assert json.loads(config_from_args(service_parser.parse_args([])).get_json("mode")) == "client"
    with pytest.raises(ConfigError, match=r"missing\.json5"):
        config_from_args(parser.parse_args(["--zenoh-config", str(tmp_path / "missing.json5")]))
