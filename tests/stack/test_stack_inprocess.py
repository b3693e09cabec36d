"""The four services on real zenoh sessions in one process, through a router on 127.0.0.1."""

from __future__ import annotations

import math
import threading
from dataclasses import replace

import msgpack
import zenoh

from tests.stack.conftest import Probe, horizontal_error, unique_config
from tests.waiting import wait_for
from uwbquad.common.bus.base import Bus
from uwbquad.common.config import OcclusionEvent
from uwbquad.common.keys import Topic
from uwbquad.common.messages import Command, ImuSample, RangeSet, TruthState, UwbFix, encode
from uwbquad.flight.inprocess import start_stack

TIME_SCALE = 4.0  # bus time runs 4x the wall clock: a 40 s flight takes 10 s


def test_paper_hover_settles_within_15_cm_of_the_setpoint() -> None:
    cfg = unique_config()
    ref = cfg.controller.reference
    with start_stack(cfg, time_scale=TIME_SCALE) as stack:
        probe = stack.add("probe", Probe).service
        wait_for(lambda: probe.truth is not None, 10, "the plant's first truth message")
        # Settled: within 0.15 m and staying there for 5 s of bus time.
        settled_since: list[float] = []

        def settled() -> bool:
            t = probe.truth
            if t is None or horizontal_error(probe, ref[:2]) > 0.15:
                settled_since.clear()
                return False
            if not settled_since:
                settled_since.append(t.stamp)
            return t.stamp - settled_since[0] >= 5.0

        wait_for(settled, 60, "the true position to settle within 0.15 m of (2, 4)")
        assert probe.estimate is not None and probe.estimate.estimator == cfg.estimator.kind


def _garbage_payloads(stamp: float) -> dict[str, bytes]:
    """One malformed payload of each class, named by the reason the bus must count."""
    good = UwbFix(stamp=stamp, position=[2.0, 4.0, 1.0], n_used=6, residual_rms=0.01, filtered=False)
    body = msgpack.unpackb(encode(good))
    def variant(**changes: object) -> bytes:
        return msgpack.packb({**body, **changes})
    return {
        "garbage": b"\x00\xffnot msgpack at all",
        "wrong_version": variant(v=99),
        "wrong_type": encode(ImuSample(stamp=stamp, attitude=[0.0, 0.0, 0.0], rates=[0.0, 0.0, 0.0])),
        "missing_field": msgpack.packb({k: v for k, v in body.items() if k != "residual_rms"}),
        "bad_shape": variant(position=[1.0, 2.0]),
        "bad_type": variant(position="here"),
        "non_finite": variant(position=[math.nan, 4.0, 1.0]),
        "future_stamp": variant(stamp=stamp + 1e6, seq=10**9),
        "stale_stamp": variant(stamp=stamp - 1e6, seq=10**9 + 1),
    }


def test_malformed_messages_on_every_key_are_dropped_and_counted_while_the_loop_keeps_flying() -> None:
    cfg = unique_config()
    ref = cfg.controller.reference
    with start_stack(cfg, time_scale=TIME_SCALE) as stack:
        probe = stack.add("probe", Probe).service
        wait_for(lambda: probe.truth is not None, 10, "the plant's first truth message")
        subscribed = [Topic.TRUTH, Topic.IMU, Topic.FIX, Topic.CMD, Topic.ESTIMATE, Topic.SETPOINT,
                      Topic.ANCHOR_CMD, Topic.ESTIMATOR_CMD, Topic.LINK_CMD]
        with zenoh.open(stack.client_config()) as session:
            stamp = probe.truth.stamp if probe.truth else 0.0
            for _ in range(3):
                for topic in subscribed:
                    for payload in _garbage_payloads(stamp).values():
                        session.put(stack.keys.key(topic), payload)
            # Duplicated and reordered sequence numbers: replay one real command twice, then an older one.
            cmd = Command(stamp=stamp, u=[0.0, 0.0, 0.0], saturated=False, fix_stamp=-1.0, seq=5, boot=12345)
            for seq in (5, 5, 4):
                cmd.seq = seq
                session.put(stack.keys.key(Topic.CMD), encode(cmd))

        def counted() -> bool:
            h = probe.health.get("estimator")
            return h is not None and all(h.dropped.get(f"{Topic.FIX.value}/{r}", 0) >= 3
                                         for r in _garbage_payloads(0.0))
        wait_for(counted, 15, "the estimator to count every class of malformed fix")

        def plant_counted() -> bool:
            h = probe.health.get("plant")
            return h is not None and all(h.dropped.get(f"{Topic.CMD.value}/{r}", 0) >= 1
                                         for r in ("duplicate_seq", "out_of_order"))
        wait_for(plant_counted, 15, "the plant to count the duplicated and the reordered command")
        for name in ("uwb", "controller"):
            wait_for(lambda name=name: sum(probe.health[name].dropped.values()) > 0 if name in probe.health
                     else False, 15, f"{name} to report its drops")
        wait_for(lambda: horizontal_error(probe, ref[:2]) < 0.15, 60, "the vehicle to reach the setpoint anyway")


class Rounds:
    """Every UWB round (boot, stamp, whether anchor 3 was occluded) and every truth stamp."""

    def __init__(self, bus: Bus) -> None:
        self.lock = threading.Lock()
        self.rounds: list[tuple[int, float, bool]] = []
        self.truth_stamps: list[float] = []
        bus.subscribe(Topic.RANGES, RangeSet, self._on_ranges)
        bus.subscribe(Topic.TRUTH, TruthState, self._on_truth)

    def _on_ranges(self, m: RangeSet) -> None:
        with self.lock:
            self.rounds.append((m.boot, m.stamp, m.nlos[m.anchor_ids.index(3)]))

    def _on_truth(self, m: TruthState) -> None:
        with self.lock:
            self.truth_stamps.append(m.stamp)

    def of(self, boot: int) -> list[tuple[int, float, bool]]:
        with self.lock:
            return [r for r in self.rounds if r[0] == boot]


def test_services_wait_for_the_mission_and_a_restarted_uwb_keeps_the_missions_occlusion_schedule() -> None:
    base = unique_config()
    cfg = replace(base, uwb=replace(base.uwb, occluded=(), occlusion_schedule=(OcclusionEvent(2.0, 3),)))
    with start_stack(cfg, time_scale=TIME_SCALE, lead=0.5, observers={"rounds": Rounds}) as stack:
        rounds: Rounds = stack.nodes["rounds"].service
        first = stack.nodes["uwb"].bus.boot
        wait_for(lambda: any(occluded for _, _, occluded in rounds.of(first)), 15,
                 "the schedule to occlude anchor 3 at mission time 2 s")
        stack.remove("uwb")
        restarted = stack.add("uwb").bus
        assert restarted.mission_time() > 2.0
        wait_for(lambda: bool(rounds.of(restarted.boot)), 15, "the restarted UWB service's first round")
        assert rounds.of(restarted.boot)[0][2], "the restarted service started the schedule over"
    # Built during the lead (bus time < 0), the plant waited for the mission: no truth before one period.
    assert rounds.truth_stamps and min(rounds.truth_stamps) >= 1.0 / cfg.plant.rate_hz - 1e-9
