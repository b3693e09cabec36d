"""Issue 9, message trust on the deterministic transport: a forged sequence number, fresh boot ids,
oversized payloads, commands beyond the controller's limits, setpoints outside the room, link
settings beyond their maxima or on control topics, and sigma out of range. Each is refused or
bounded where it acts, counted, and the flight goes on."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import Any

import msgpack
import numpy as np
import pytest

from uwbquad.common.bus.base import MAX_PUBLISHERS, SEQ_WINDOW
from uwbquad.common.bus.sim_bus import SimLoop
from uwbquad.common.config import EstimatorConfig, LinkConfig, RoomConfig, StackConfig, UwbConfig, from_dict
from uwbquad.common.constraints import MAX_ANCHORS
from uwbquad.common.errors import ConfigError
from uwbquad.common.keys import Keys, Topic
from uwbquad.common.messages import (
    SCHEMA_VERSION,
    Command,
    EstimatorCommand,
    Message,
    ServiceHealth,
    Setpoint,
    TruthState,
    UwbFix,
    encode,
)
from uwbquad.dashboard.state import MAX_NODES, MAX_PENDING, DashboardState, SetpointRequest
from uwbquad.services.graph import SERVICE_NAMES, build_service

KEYS = Keys("test", "uav0")
U64_MAX = 2**64 - 1


def pack(body: dict[str, Any]) -> bytes:
    return msgpack.packb(body, use_bin_type=True)


def fix_body(seq: int, boot: int = 7, stamp: float = 0.0) -> bytes:
    return pack({"t": "fix", "v": SCHEMA_VERSION, "stamp": stamp, "seq": seq, "boot": boot,
                 "position": [1.0, 2.0, 3.0], "n_used": 4, "residual_rms": 0.01, "filtered": False})


def forged(msg: Message, seq: int, boot: int) -> bytes:
    """`msg` on the wire as a forger would send it: any seq and boot it likes."""
    msg.seq = seq
    msg.boot = boot
    return encode(msg)


class Flight:
    """The whole service graph on one SimLoop, flying cfg's reference, with the truth recorded."""

    def __init__(self, cfg: StackConfig) -> None:
        self.cfg = cfg
        self.loop = SimLoop(cfg.seed)
        self.buses = {n: self.loop.bus(n, KEYS, links=cfg.links, bus_cfg=cfg.bus) for n in SERVICE_NAMES}
        self.services = {n: build_service(n, self.buses[n], cfg) for n in SERVICE_NAMES}
        watcher = self.loop.bus("dashboard", KEYS, bus_cfg=cfg.bus)
        self.truth: list[TruthState] = []
        watcher.subscribe(Topic.TRUTH, TruthState, self.truth.append)

    def at(self, t: float, fn: Callable[[], None]) -> None:
        self.loop.schedule(t, fn)

    def inject(self, topic: Topic, payload: bytes) -> None:
        self.loop.inject(topic, payload, keys=KEYS)

    def positions(self) -> np.ndarray:
        """(n, 3) true positions, m ENU, as the plant published them."""
        return np.array([m.position for m in self.truth])


def unattacked(seconds: float) -> np.ndarray:
    f = Flight(quiet())
    f.loop.run_until(seconds)
    return f.positions()


def quiet() -> StackConfig:
    return StackConfig(root="test", seed=0)


# Reproduction 2: one forged seq blinded a subscriber for good.

@pytest.mark.parametrize(("topic", "victim", "receiver"), [
    (Topic.CMD, "controller", "plant"), (Topic.TRUTH, "plant", "uwb")])
def test_one_forged_seq_with_the_victims_boot_does_not_blind_its_subscribers(
        topic: Topic, victim: str, receiver: str) -> None:
    f = Flight(quiet())
    boot = f.buses[victim].boot
    sample: Message = (Command(stamp=0.0, u=[0.0, 0.0, 0.0], saturated=False, fix_stamp=-1.0) if topic is Topic.CMD
                       else TruthState(stamp=0.0, position=[3.0, 3.0, 1.0], velocity=[0.0] * 3,
                                       attitude=[0.0] * 3, rates=[0.0] * 3))

    def attack() -> None:
        sample.stamp = f.loop.now
        f.inject(topic, forged(sample, U64_MAX, boot))

    f.at(20.0, attack)
    f.loop.run_until(45.0)
    drops = f.buses[receiver].drop_counts()
    assert drops.get(f"{topic.value}/seq_jump") == 1
    assert f"{topic.value}/out_of_order" not in drops
    # The forged message changed nothing: the flight is the unattacked one, bit for bit (on main the
    # vehicle ended 6 m (cmd) and 43 m (truth) away).
    np.testing.assert_array_equal(f.positions(), unattacked(45.0))


def test_a_jump_beyond_the_window_is_dropped_and_only_a_confirmed_one_moves_the_mark() -> None:
    loop = SimLoop(0)
    bus = loop.bus("estimator", KEYS)
    got: list[int] = []
    bus.subscribe(Topic.FIX, UwbFix, lambda m: got.append(m.seq))
    far = 10 * SEQ_WINDOW
    sent = [0, 1, U64_MAX, 2, 2 + SEQ_WINDOW, 3 + SEQ_WINDOW, far, far + 1, far + 2, 4 + SEQ_WINDOW, 5 + SEQ_WINDOW]
    for seq in sent:
        loop.inject(Topic.FIX, fix_body(seq))
    loop.run_until(0.0)
    # 2 + W is within the window of 2; far is a jump, far + 1 confirms it; then the old publisher's
    # next two messages (far below: a jump, then its confirmation) bring the mark back.
    assert got == [0, 1, 2, 2 + SEQ_WINDOW, 3 + SEQ_WINDOW, far + 1, far + 2, 5 + SEQ_WINDOW]
    drops = {k: v for k, v in bus.drop_counts().items() if k.startswith("uwb/fix/")}
    assert drops == {"uwb/fix/seq_jump": 3, "uwb/fix/seq_resync": 2}


# Reproduction 7: fresh boot ids grew every subscriber's memory without limit, uncounted.

def test_sequence_state_per_publisher_is_bounded_and_the_evictions_counted() -> None:
    loop = SimLoop(0)
    bus = loop.bus("estimator", KEYS)
    got: list[int] = []
    bus.subscribe(Topic.FIX, UwbFix, lambda m: got.append(m.boot))
    n = 50 * MAX_PUBLISHERS
    for boot in range(1, n + 1):
        loop.inject(Topic.FIX, fix_body(0, boot=boot))
    loop.run_until(0.0)
    sub = next(s for s in bus._subs if s.topic == Topic.FIX.value)
    assert len(sub.publishers) == MAX_PUBLISHERS
    assert list(sub.publishers) == [(KEYS.key(Topic.FIX), b) for b in range(n - MAX_PUBLISHERS + 1, n + 1)]
    assert bus.drop_counts()["uwb/fix/publisher_evicted"] == n - MAX_PUBLISHERS
    assert got == list(range(1, n + 1))  # valid messages all the same


def test_a_publisher_silent_beyond_max_age_is_forgotten_and_counted() -> None:
    loop = SimLoop(0)
    bus = loop.bus("estimator", KEYS)
    got: list[int] = []
    bus.subscribe(Topic.FIX, UwbFix, lambda m: got.append(m.seq))
    max_age = StackConfig().bus.max_age
    loop.inject(Topic.FIX, fix_body(100, boot=1))
    loop.run_until(0.0)
    loop.schedule(max_age + 1.0, lambda: loop.inject(Topic.FIX, fix_body(3, boot=1, stamp=max_age + 1.0)))
    loop.run_until(max_age + 1.0)
    assert got == [100, 3]  # a new instance of the same boot is heard afresh, not refused as old
    assert bus.drop_counts()["uwb/fix/publisher_expired"] == 1


# Reproduction 6: one 100k-anchor layout froze the dashboard; its queues were unbounded.

def anchors_body(n: int) -> bytes:
    return pack({"t": "anchors", "v": SCHEMA_VERSION, "stamp": 0.0, "seq": 0, "boot": 5,
                 "anchor_ids": list(range(n)), "positions": [1.0] * (3 * n), "occluded": [False] * n,
                 "nlos_bias": [0.6] * n, "nlos_spread": [0.3] * n, "nlos_dropout": [0.3] * n,
                 "heavy_tail": [False] * n})


@pytest.mark.parametrize(("n", "reason"), [(100_000, "oversize"), (MAX_ANCHORS + 1, "bad_shape")])
def test_a_layout_beyond_the_anchor_limit_is_dropped_unread_and_counted(n: int, reason: str) -> None:
    loop = SimLoop(0)
    bus = loop.bus("dashboard", KEYS)
    state = DashboardState(StackConfig(), mission_start=0.0)
    state.attach(bus)
    before = dict(state.anchor_positions)
    loop.inject(Topic.ANCHORS, anchors_body(n))
    loop.inject(Topic.ANCHORS, anchors_body(MAX_ANCHORS))  # the limit itself is a layout
    loop.run_until(0.0)
    assert bus.drop_counts() == {f"uwb/anchors/{reason}": 1}
    assert len(state.anchor_positions) == MAX_ANCHORS and before.keys() <= state.anchor_positions.keys()


def test_the_dashboards_command_queue_is_bounded_and_its_refusals_counted() -> None:
    loop = SimLoop(0)
    bus = loop.bus("dashboard", KEYS)
    state = DashboardState(StackConfig(), mission_start=0.0)
    extra = 10
    for _ in range(MAX_PENDING + extra):
        state.request(SetpointRequest(2.0, 4.0, 0.0))
    assert state.pending()
    assert state.drain(bus) == [] and state.sent == MAX_PENDING and state.refused == extra
    state.request(SetpointRequest(99.0, 4.0, 0.0))  # outside the room: refused by the page, counted too
    assert len(state.drain(bus)) == 1
    assert bus.drop_counts() == {"dashboard/queue_full": extra, "dashboard/refused_command": 1}


def test_the_dashboard_keeps_the_health_of_at_most_max_nodes_services_and_counts_the_rest() -> None:
    loop = SimLoop(0)
    bus = loop.bus("dashboard", KEYS)
    state = DashboardState(StackConfig(), mission_start=0.0)
    state.attach(bus)
    n = 3 * MAX_NODES
    for i in range(n):
        name = f"stranger{i}"
        health = ServiceHealth(stamp=0.0, service=name, received=0, published=0, dropped={}, state="")
        loop.inject(Topic.HEALTH, encode(health), keys=KEYS, service=name)
    loop.run_until(0.0)
    assert len(state.health) == MAX_NODES
    assert bus.drop_counts() == {"health/too_many_nodes": n - MAX_NODES,
                                 "health/publisher_evicted": n - MAX_PUBLISHERS}


# Reproduction 3: any bus member could fly the vehicle.

def test_a_fake_command_is_clipped_to_the_controllers_limit_by_the_plant_and_the_estimator() -> None:
    cfg = quiet()
    loop = SimLoop(0)
    plant_bus, est_bus = loop.bus("plant", KEYS), loop.bus("estimator", KEYS)
    plant = build_service("plant", plant_bus, cfg)
    est = build_service("estimator", est_bus, cfg)
    loop.inject(Topic.CMD, encode(Command(stamp=0.0, u=[1e9, -1e9, 1e9], saturated=False, fix_stamp=-1.0, boot=3)))
    loop.run_until(0.0)
    u_max = np.asarray(cfg.controller.u_max)
    limit = u_max * [1.0, -1.0, 1.0]
    np.testing.assert_array_equal(plant.core.held_command, limit)  # main: the autopilot's 35 deg
    np.testing.assert_array_equal(est.u, limit)                     # main: 1e9 into the prediction
    assert plant_bus.drop_counts() == est_bus.drop_counts() == {"cmd/clipped": 1}


def test_the_controllers_own_commands_are_never_counted_as_clipped() -> None:
    f = Flight(quiet())
    f.loop.run_until(20.0)
    assert "cmd/clipped" not in f.buses["plant"].drop_counts()
    assert "cmd/clipped" not in f.buses["estimator"].drop_counts()


@pytest.mark.parametrize(("reference", "reason"), [
    ([1e9, 4.0, 0.0], "outside_room"), ([2.0, -1e6, 0.0], "outside_room"), ([2.0, 4.0, 7.0], "bad_heading")])
def test_a_setpoint_outside_the_room_is_refused_by_the_controller_and_counted(
        reference: list[float], reason: str) -> None:
    f = Flight(quiet())
    f.at(10.0, lambda: f.inject(Topic.SETPOINT, encode(Setpoint(stamp=10.0, reference=reference, boot=4))))
    f.loop.run_until(30.0)
    np.testing.assert_array_equal(f.services["controller"].core.reference, quiet().controller.reference)
    assert f.buses["controller"].drop_counts() == {f"control/setpoint/{reason}": 1}
    np.testing.assert_array_equal(f.positions(), unattacked(30.0))


def test_a_setpoint_inside_the_configured_room_is_taken() -> None:
    cfg = StackConfig(root="test", room=RoomConfig(x=(-20.0, 20.0), y=(-20.0, 20.0)))
    loop = SimLoop(0)
    bus = loop.bus("controller", KEYS)
    ctl = build_service("controller", bus, cfg)
    loop.inject(Topic.SETPOINT, encode(Setpoint(stamp=0.0, reference=[15.0, -15.0, 0.0])))
    loop.run_until(0.0)
    np.testing.assert_array_equal(ctl.core.reference, [15.0, -15.0, 0.0])


def test_the_dashboard_checks_setpoints_against_the_same_room_as_the_controller() -> None:
    for cfg in (StackConfig(), StackConfig(room=RoomConfig(x=(-20.0, 20.0), y=(-1.0, 1.0)), controller=replace(
            StackConfig().controller, reference=(0.0, 0.0, 0.0)))):
        state = DashboardState(cfg, mission_start=0.0)
        b = state.bounds
        assert (b.x_min, b.x_max, b.y_min, b.y_max) == cfg.room_box


def link_body(topic: str, delay: float = 0.0, loss: float = 0.0, service: str = "estimator", seq: int = 0) -> bytes:
    return pack({"t": "link_cmd", "v": SCHEMA_VERSION, "stamp": 0.0, "seq": seq, "boot": 11, "service": service,
                 "topic": topic, "delay": delay, "jitter": 0.0, "loss": loss})


def test_a_link_delay_beyond_its_maximum_is_refused_and_counted() -> None:
    loop = SimLoop(0)
    est = loop.bus("estimator", KEYS)
    est.subscribe(Topic.FIX, UwbFix, lambda m: None)
    loop.inject(Topic.LINK_CMD, link_body("uwb/fix", delay=1e6))
    loop.run_until(0.0)
    assert est.links.settings()["uwb/fix"].ideal
    assert est.drop_counts() == {"control/link/bad_value": 1}
    with pytest.raises(ConfigError, match=r"^link estimator<-uwb/fix\.delay must be in \[0, 5\] s"):
        LinkConfig("estimator", "uwb/fix", delay=1e6)


def test_control_links_are_never_emulated_so_a_lossy_one_cannot_lock_out_its_undo() -> None:
    loop = SimLoop(0)
    plant = loop.bus("plant", KEYS)
    loop.inject(Topic.LINK_CMD, link_body("control/link", loss=1.0, service="plant"))
    loop.inject(Topic.LINK_CMD, link_body("truth", delay=0.5, service="plant", seq=1))  # still heard
    loop.run_until(0.0)
    settings = plant.links.settings()
    assert settings["control/link"].ideal and settings["truth"].delay == 0.5
    assert plant.drop_counts() == {"control/link/control_link": 1}
    with pytest.raises(ConfigError, match=r"^link plant<-control/link: control topics"):
        LinkConfig("plant", "control/link", loss=1.0)


def test_a_sigma_out_of_range_is_refused_on_the_wire_and_in_configuration() -> None:
    loop = SimLoop(0)
    bus = loop.bus("estimator", KEYS)
    est = build_service("estimator", bus, quiet())
    cmd = EstimatorCommand(stamp=0.0, kind="kf", sigma=1e-300, reset=True)  # type: ignore[arg-type]
    loop.inject(Topic.ESTIMATOR_CMD, encode(cmd))
    loop.run_until(0.0)
    assert est.core.sigma == quiet().estimator.sigma
    assert bus.drop_counts() == {"control/estimator/bad_value": 1}
    with pytest.raises(ConfigError, match=r"^estimator\.sigma must be in"):
        EstimatorConfig(sigma=1e-300)


def test_no_uwb_configuration_may_list_more_anchors_than_a_layout_carries() -> None:
    anchors = [{"id": i, "position": [float(i), 0.0, 1.0]} for i in range(MAX_ANCHORS + 1)]
    with pytest.raises(ConfigError, match=rf"^uwb\.anchors must list 1 to {MAX_ANCHORS} anchors"):
        from_dict(UwbConfig, {"anchors": anchors})
