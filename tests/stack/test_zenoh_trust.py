"""Issue 9 on real zenoh: a forged sequence number from a raw publisher does not blind the
subscriber (reproduction 2), and a flood finds the receive queue (one per fleet process) bounded,
counted, with oversized payloads never queued (reproduction 6's flood behind the layout)."""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import pytest
import zenoh

from tests.conftest import Router
from tests.stack.test_zenoh_bus import Inbox, raw_fix, wait_until
from uwbquad.common.bus import zenoh_bus
from uwbquad.common.bus.zenoh_bus import ZenohBus
from uwbquad.common.keys import Keys, Topic
from uwbquad.common.messages import UwbFix


@contextmanager
def spin_until_exit(bus: ZenohBus) -> Iterator[None]:
    """bus spins in a thread until the block ends (the bus stays usable for another spin)."""
    stop = threading.Event()
    thread = threading.Thread(target=bus.spin, kwargs={"stop": stop}, name=f"spin-{bus.service}")
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join(timeout=5.0)
        assert not thread.is_alive()


def probe_route(pub: zenoh.Publisher, inbox: Inbox) -> int:
    """Put good fixes (boot 99, seq 0, 1, ...) until one arrives; the next seq to use."""
    sent: list[int] = []

    def probe() -> bool:
        sent.append(len(sent))
        pub.put(raw_fix(seq=sent[-1]))
        return bool(inbox.got)

    assert wait_until(probe)
    assert wait_until(lambda: inbox.got[-1][1].seq == sent[-1])
    return len(sent)


def fix_drops(bus: ZenohBus) -> dict[str, int]:
    return {k: v for k, v in bus.drop_counts().items() if k.startswith("uwb/fix/")}


def test_a_forged_seq_from_a_raw_publisher_does_not_blind_the_subscriber(
        zenoh_router: Router, zenoh_session: Callable[[str], zenoh.Session], keys: Keys) -> None:
    raw = zenoh_session("client")
    with ZenohBus("estimator", keys, conf=zenoh_router.peer_config()) as est:
        inbox = Inbox(est)
        est.subscribe(Topic.FIX, UwbFix, inbox)
        pub = raw.declare_publisher(keys.key(Topic.FIX), congestion_control=zenoh.CongestionControl.BLOCK)
        with spin_until_exit(est):
            seq = probe_route(pub, inbox)
            pub.put(raw_fix(seq=2**64 - 1))  # the same boot as the real publisher (99)
            for k in range(3):
                pub.put(raw_fix(seq=seq + k))
            assert wait_until(lambda: inbox.got[-1][1].seq == seq + 2), inbox.got[-3:]
        pub.undeclare()
        assert [m.seq for _, m in inbox.got[-3:]] == [seq, seq + 1, seq + 2]
        assert fix_drops(est) == {"uwb/fix/seq_jump": 1}


def test_a_flood_finds_the_receive_queue_bounded_and_counted(
        zenoh_router: Router, zenoh_session: Callable[[str], zenoh.Session], keys: Keys,
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(zenoh_bus, "MAX_QUEUE", 8)
    raw = zenoh_session("client")
    with ZenohBus("estimator", keys, conf=zenoh_router.peer_config()) as est:
        inbox = Inbox(est)
        est.subscribe(Topic.FIX, UwbFix, inbox)
        pub = raw.declare_publisher(keys.key(Topic.FIX), congestion_control=zenoh.CongestionControl.BLOCK)
        with spin_until_exit(est):
            seq = probe_route(pub, inbox)
        delivered = len(inbox.got)
        flood = 100
        pub.put(raw_fix(seq=seq, position=[1.0] * 20_000))  # 180 kB: beyond UwbFix.MAX_BYTES
        for k in range(flood):
            pub.put(raw_fix(seq=seq + 1 + k))
        # Nothing spins: zenoh's threads queue 8 and refuse the rest.
        assert wait_until(lambda: sum(est._refused.values()) == flood - 8 + 1), est._refused
        with spin_until_exit(est):
            assert wait_until(lambda: len(inbox.got) == delivered + 8)
            assert wait_until(lambda: fix_drops(est) == {"uwb/fix/queue_full": flood - 8, "uwb/fix/oversize": 1})
        pub.undeclare()
        assert [m.seq for _, m in inbox.got[delivered:]] == list(range(seq + 1, seq + 9))


def test_a_flood_on_every_vehicle_of_a_fleet_finds_one_bound_for_the_queue_they_share(
        zenoh_router: Router, zenoh_session: Callable[[str], zenoh.Session], monkeypatch: pytest.MonkeyPatch) -> None:
    """A fleet's views share one receive queue: MAX_QUEUE bounds it, not each view (three views held
    three times the bound before)."""
    from uwbquad.common.config import StackConfig, grid_fleet

    monkeypatch.setattr(zenoh_bus, "MAX_QUEUE", 8)
    fleet = grid_fleet(StackConfig(root="test/fleetflood"), 3).fleet()
    raw = zenoh_session("client")
    hub = ZenohBus.from_config("estimator", fleet[0], conf=zenoh_router.peer_config())
    buses = [hub, *(hub.view("estimator", v, seed=k) for k, v in enumerate(fleet[1:], 1))]
    try:
        inboxes = [Inbox(bus) for bus in buses]
        for bus, inbox in zip(buses, inboxes, strict=True):
            bus.subscribe(Topic.FIX, UwbFix, inbox)
        pubs = [raw.declare_publisher(Keys(v.root, v.vehicle).key(Topic.FIX),
                                      congestion_control=zenoh.CongestionControl.BLOCK) for v in fleet]
        with spin_until_exit(hub):
            seqs = [probe_route(pub, inbox) for pub, inbox in zip(pubs, inboxes, strict=True)]
        delivered = [len(inbox.got) for inbox in inboxes]
        flood = 20
        for k in range(flood):
            for pub, seq in zip(pubs, seqs, strict=True):
                pub.put(raw_fix(seq=seq + k))
        # Nothing spins: zenoh's threads queue 8 of the 60 in all and refuse the rest.
        assert wait_until(lambda: sum(sum(b._refused.values()) for b in buses) == 3 * flood - 8)
        with spin_until_exit(hub):
            assert wait_until(lambda: sum(len(i.got) for i in inboxes) == sum(delivered) + 8)
        for pub in pubs:
            pub.undeclare()
    finally:
        for bus in reversed(buses):
            bus.close()
