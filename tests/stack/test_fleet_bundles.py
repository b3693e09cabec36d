"""Fleet bundles on real zenoh (common/bus/bundle.py, ZenohBus): a fleet process puts each topic of a
pass as one bundle, a fleet process hears every vehicle's messages from it as if they had come on the
vehicles' own keys, and a hostile bundle gets no further than a hostile message on those keys."""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import replace

import pytest
import zenoh

from tests.conftest import Router
from tests.waiting import wait_for
from uwbquad.common.bus.bundle import MAX_BUNDLE_BYTES, bundle_key, pack, unpack
from uwbquad.common.bus.zenoh_bus import ZenohBus
from uwbquad.common.config import BusConfig, StackConfig, grid_fleet
from uwbquad.common.keys import Topic
from uwbquad.common.messages import UwbFix, encode

ROOT = "test/bundles"


def _fix(t: float, **envelope: int) -> UwbFix:
    return UwbFix(stamp=t, position=[1.0, 2.0, 1.0], n_used=4, residual_rms=0.01, filtered=False, **envelope)


def _fleet(n: int, **bus: float | bool) -> tuple[StackConfig, ...]:
    return grid_fleet(StackConfig(root=ROOT, bus=replace(BusConfig(), **bus)), n).fleet()  # type: ignore[arg-type]


@contextmanager
def _spinning(router: Router, service: str, fleet: tuple[StackConfig, ...]) -> Iterator[list[ZenohBus]]:
    """One process's fleet of `service` (a bus and its views, as `uwbquad run --vehicles N` builds
    them), spun by one thread until the block ends."""
    hub = ZenohBus.from_config(service, fleet[0], conf=router.client_config())
    buses = [hub, *(hub.view(service, v, seed=k) for k, v in enumerate(fleet[1:], 1))]
    stop = threading.Event()
    thread = threading.Thread(target=hub.spin, args=(stop,), name=f"{service}-spinner")
    thread.start()
    try:
        yield buses
    finally:
        stop.set()
        hub.stop()
        thread.join(5)
        for bus in reversed(buses):
            bus.close()


def _listen(session: zenoh.Session, key: str, into: list[tuple[str, bytes]]) -> None:
    session.declare_subscriber(key, lambda s: into.append((str(s.key_expr), s.payload.to_bytes())))


@pytest.mark.parametrize("bundle", [True, False])
def test_a_fleet_puts_a_pass_as_one_bundle_per_topic_and_a_fleet_hears_each_vehicle_in_order(
        zenoh_router: Router, zenoh_session: Callable[[str], zenoh.Session], bundle: bool) -> None:
    fleet = _fleet(3, bundle=bundle)
    raw = zenoh_session("client")
    per_key: list[tuple[str, bytes]] = []
    bundles: list[tuple[str, bytes]] = []
    _listen(raw, f"{ROOT}/*/uwb/fix", per_key)
    _listen(raw, bundle_key(ROOT, "uwb/fix"), bundles)
    got: dict[str, list[int]] = {v.vehicle: [] for v in fleet}
    with _spinning(zenoh_router, "estimator", fleet) as hearing:
        for bus, v in zip(hearing, fleet, strict=True):
            bus.subscribe(Topic.FIX, UwbFix, lambda m, v=v.vehicle: got[v].append(m.seq))
        with _spinning(zenoh_router, "uwb", fleet) as publishing:
            start = publishing[0].now() + 0.5  # the subscriptions reach the publishers meanwhile
            for bus in publishing:  # the three vehicles' timers fall due together: one pass
                bus.every(0.05, lambda now, bus=bus: bus.publish(Topic.FIX, _fix(now)), start=start)
            wait_for(lambda: all(len(seqs) >= 10 for seqs in got.values()), 20,
                     "every vehicle's view to hear ten fixes of its own vehicle")
        for seqs in got.values():  # each vehicle's own sequence: nothing lost, nothing reordered
            assert seqs == list(range(len(seqs)))
    if bundle:
        assert per_key == []  # "@fleet" is verbatim: the wildcard never matches a bundle
        assert len(bundles) >= 10
        assert all([prefix for prefix, _, _ in unpack(key, payload)] == [f"{ROOT}/{v.vehicle}" for v in fleet]
                   for key, payload in bundles)
    else:
        assert bundles == []
        assert {key for key, _ in per_key} == {f"{ROOT}/{v.vehicle}/uwb/fix" for v in fleet}


def test_a_fleet_publish_from_another_thread_is_put_at_once_on_its_vehicles_key(
        zenoh_router: Router, zenoh_session: Callable[[str], zenoh.Session]) -> None:
    fleet = _fleet(2)
    raw = zenoh_session("client")
    per_key: list[tuple[str, bytes]] = []
    _listen(raw, f"{ROOT}/*/uwb/fix", per_key)
    with _spinning(zenoh_router, "uwb", fleet) as publishing:
        threading.Event().wait(0.5)  # the raw subscription reaches the publisher through the router
        publishing[1].publish(Topic.FIX, _fix(publishing[1].now()))
        wait_for(lambda: len(per_key) == 1, 10, "the fix on uav1's own key")
    assert per_key[0][0] == f"{ROOT}/uav1/uwb/fix"


def test_a_hostile_bundle_is_refused_as_a_bundle_or_as_each_of_its_messages(
        zenoh_router: Router, zenoh_session: Callable[[str], zenoh.Session]) -> None:
    fleet = _fleet(2)
    raw = zenoh_session("client")
    put = raw.declare_publisher(bundle_key(ROOT, "uwb/fix"), congestion_control=zenoh.CongestionControl.BLOCK).put
    got: dict[str, list[int]] = {v.vehicle: [] for v in fleet}
    with _spinning(zenoh_router, "estimator", fleet) as hearing:
        hub, uav1 = hearing
        for bus, v in zip(hearing, fleet, strict=True):
            bus.subscribe(Topic.FIX, UwbFix, lambda m, v=v.vehicle: got[v].append(m.seq))
        threading.Event().wait(0.5)  # the subscriptions reach the raw publisher through the router

        def dropped(bus: ZenohBus, name: str) -> int:
            return bus.health().dropped.get(name, 0)

        put(b"\xc1 not a bundle")
        wait_for(lambda: dropped(hub, "bundle/garbage") == 1, 10, "the garbage counted as a refused bundle")
        fix = encode(_fix(hub.now(), boot=7, seq=0))
        put(pack(["uav1", "uav9"], [fix, fix]))  # uav9 is nobody here: its entry is left alone
        wait_for(lambda: got["uav1"] == [0], 10, "uav1 to hear the bundled fix")
        put(pack(["uav1"], [fix]))  # the same message again
        wait_for(lambda: dropped(uav1, "uwb/fix/duplicate_seq") == 1, 10, "the replayed fix counted on uav1")
        put(pack(["uav1"], [bytes(5000)]))  # beyond UwbFix.MAX_BYTES
        wait_for(lambda: dropped(uav1, "uwb/fix/oversize") == 1, 10, "the oversize entry counted on uav1")
        put(bytes(MAX_BUNDLE_BYTES + 1))
        wait_for(lambda: dropped(hub, "bundle/oversize") == 1, 10, "the oversize bundle refused unread")
        assert got == {"uav0": [], "uav1": [0]}


def test_a_fleet_holds_a_timer_pass_while_the_next_vehicles_timer_falls_due_in_the_window(
        zenoh_router: Router, zenoh_session: Callable[[str], zenoh.Session]) -> None:
    """The tags range in turn: timers a millisecond apart, each one vehicle's, go out as one bundle."""
    fleet = _fleet(3, bundle_window=0.05)
    raw = zenoh_session("client")
    bundles: list[tuple[str, bytes]] = []
    _listen(raw, bundle_key(ROOT, "uwb/fix"), bundles)
    with _spinning(zenoh_router, "uwb", fleet) as publishing:
        start = publishing[0].now() + 0.5
        for k, bus in enumerate(publishing):
            bus.every(0.2, lambda now, bus=bus: bus.publish(Topic.FIX, _fix(now)), start=start + 0.001 * k)
        wait_for(lambda: sum(len(unpack(k, p)) for k, p in bundles) >= 15, 20, "five rounds of three fixes")
    whole = [len(unpack(key, payload)) == 3 for key, payload in bundles]
    assert sum(whole) >= len(whole) // 2, f"bundles of {[len(unpack(k, p)) for k, p in bundles]} fixes"
