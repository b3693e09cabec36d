"""Bus views on real zenoh: the buses of one service for many vehicles share one session and one
spinning thread, yet each keeps its own keys, sequence numbers, counters and timers."""

from __future__ import annotations

import threading
import time

from tests.conftest import Router
from tests.waiting import wait_for
from uwbquad.common.bus.zenoh_bus import ZenohBus
from uwbquad.common.config import StackConfig, grid_fleet
from uwbquad.common.keys import Keys, Topic
from uwbquad.common.messages import UwbFix


def _fix(t: float) -> UwbFix:
    return UwbFix(stamp=t, position=[1.0, 2.0, 1.0], n_used=4, residual_rms=0.01, filtered=False)


def test_views_share_a_session_and_a_thread_and_keep_their_own_keys_sequence_and_timers(
        zenoh_router: Router) -> None:
    fleet = grid_fleet(StackConfig(root="test/fleetviews"), 3).fleet()
    hub = ZenohBus.from_config("estimator", fleet[0], conf=zenoh_router.client_config())
    views = [hub.view("estimator", v, seed=k) for k, v in enumerate(fleet[1:], 1)]
    buses = [hub, *views]
    assert all(v.session is hub.session for v in views)
    got: dict[str, list[tuple[str, int]]] = {v.vehicle: [] for v in fleet}
    threads: set[str] = set()
    ticks = {v.vehicle: 0 for v in fleet}

    def on_fix(vehicle: str):  # type: ignore[no-untyped-def]
        def cb(m: UwbFix) -> None:
            threads.add(threading.current_thread().name)
            got[vehicle].append((vehicle, m.seq))
        return cb

    def on_tick(vehicle: str):  # type: ignore[no-untyped-def]
        def cb(now: float) -> None:
            ticks[vehicle] += 1
        return cb

    for bus, vcfg in zip(buses, fleet, strict=True):
        bus.subscribe(Topic.FIX, UwbFix, on_fix(vcfg.vehicle))
        bus.every(0.02, on_tick(vcfg.vehicle))
    publisher = ZenohBus("uwb", Keys(fleet[0].root, "unused"), conf=zenoh_router.client_config())
    others = [ZenohBus("uwb", Keys(v.root, v.vehicle), conf=zenoh_router.client_config()) for v in fleet]
    stop = threading.Event()
    spinner = threading.Thread(target=hub.spin, args=(stop,), name="one-spinner")
    spinner.start()
    try:
        time.sleep(0.5)  # routes settle: the subscriptions reach the publishers through the router
        for k, pub in enumerate(others):
            for _ in range(k + 2):
                pub.publish(Topic.FIX, _fix(pub.now()))
        wait_for(lambda: all(len(got[v.vehicle]) == k + 2 for k, v in enumerate(fleet)), 10,
                 "every vehicle's view to get its own vehicle's fixes")
        assert threads == {"one-spinner"}
        for k, v in enumerate(fleet):
            assert got[v.vehicle] == [(v.vehicle, s) for s in range(k + 2)]
        wait_for(lambda: all(n >= 5 for n in ticks.values()), 10, "every view's timer to tick in the one thread")
        # Each view publishes under its own vehicle's keys with its own sequence numbers.
        assert {b.publish_key(Topic.CMD) for b in buses} == {f"{v.root}/{v.vehicle}/cmd" for v in fleet}
        assert len({b.boot for b in buses}) == 3
        views[0].close()  # a closed view's timers stop; the others keep ticking in the shared thread
        stopped = ticks[fleet[1].vehicle]
        before = ticks[fleet[2].vehicle]
        wait_for(lambda: ticks[fleet[2].vehicle] >= before + 5, 10, "the open views to keep ticking")
        assert ticks[fleet[1].vehicle] <= stopped + 1
    finally:
        stop.set()
        hub.stop()
        spinner.join(5)
        for b in (*others, publisher, *views, hub):
            b.close()


def test_the_in_process_stack_flies_a_fleet_with_one_session_per_service(zenoh_router: Router) -> None:
    from tests.stack.conftest import Probe, horizontal_error, unique_config
    from uwbquad.flight.inprocess import start_stack

    cfg = grid_fleet(unique_config(), 2)
    fleet = cfg.fleet()
    with start_stack(cfg, time_scale=4.0) as stack:
        assert all(len(stack.nodes[name].services) == 2 and len(stack.nodes[name].views) == 1
                   for name in ("plant", "uwb", "estimator", "controller"))
        node = stack.add("probe", Probe)
        view = node.bus.view("probe", fleet[1], seed=0)  # vehicle 1's probe, spun by the same thread
        node.views.append(view)  # closed with the node
        probes = [node.service, Probe(view)]
        for probe, vcfg in zip(probes, fleet, strict=True):
            ref = vcfg.controller.reference[:2]
            wait_for(lambda probe=probe, ref=ref: horizontal_error(probe, ref) < 0.15, 90,
                     f"{vcfg.vehicle} to reach {ref} within 0.15 m")
