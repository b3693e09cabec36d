"""The whole loop over mutual TLS with the access control of deploy/router-tls.json5, on material made
by deploy/tls/make-certs.sh: strangers and unauthorised publishers are refused, the flight is not."""

from __future__ import annotations

import contextlib
import json
import shutil
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from tests.stack.conftest import Probe, horizontal_error, unique_config
from tests.waiting import wait_for
from uwbquad.common.bus.zenoh_bus import ZenohBus
from uwbquad.common.config import StackConfig
from uwbquad.common.keys import Topic
from uwbquad.common.messages import Command, Setpoint
from uwbquad.flight.inprocess import free_tcp_port
from uwbquad.services.graph import build_service

pytestmark = [pytest.mark.slow, pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")]
DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
TIME_SCALE = 4.0
MACHINE_OF = {"plant": "onboard", "estimator": "onboard", "controller": "onboard", "uwb": "anchors"}
FORGED = [0.3, -0.3, 1.0]  # rad, rad, rad/s: beyond the controller's limits, so never its own command
FAR = [9.0, 9.0, 0.0]      # m, m, rad


def make_certs(out: Path) -> Path:
    subprocess.run(["sh", str(DEPLOY / "tls" / "make-certs.sh"), str(out), "127.0.0.1", "onboard", "anchors",
                    "ground", "intruder"], check=True, capture_output=True)
    return out


def router_config(tls: Path, endpoint: str) -> zenoh.Config:
    """deploy/router-tls.json5 as shipped, but for its endpoint and the material's folder."""
    conf = zenoh.Config.from_file(str(DEPLOY / "router-tls.json5"))
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    for key, name in (("listen_private_key", "router.key"), ("listen_certificate", "router.crt"),
                      ("root_ca_certificate", "ca.crt")):
        conf.insert_json5(f"transport/link/tls/{key}", json.dumps(str(tls / name)))
    return conf


def client_config(tls: Path, endpoint: str, machine: str | None) -> zenoh.Config:
    """deploy/client-tls.json5 for `machine`'s certificate (None: a stranger with no certificate)."""
    conf = zenoh.Config.from_file(str(DEPLOY / "client-tls.json5"))
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("connect/timeout_ms", "5000")
    conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(tls / "ca.crt")))
    if machine is None:
        conf.insert_json5("transport/link/tls/enable_mtls", "false")
        conf.insert_json5("transport/link/tls/connect_private_key", "null")
        conf.insert_json5("transport/link/tls/connect_certificate", "null")
    else:
        conf.insert_json5("transport/link/tls/connect_private_key", json.dumps(str(tls / f"{machine}.key")))
        conf.insert_json5("transport/link/tls/connect_certificate", json.dumps(str(tls / f"{machine}.crt")))
    return conf


class Commands:
    """Every command one subscriber receives."""

    def __init__(self, bus: ZenohBus) -> None:
        self.lock = threading.Lock()
        self.u: list[list[float]] = []
        self.references: list[list[float]] = []
        bus.subscribe(Topic.CMD, Command, self._on_cmd)
        bus.subscribe(Topic.SETPOINT, Setpoint, self._on_setpoint)

    def _on_cmd(self, m: Command) -> None:
        with self.lock:
            self.u.append(list(m.u))

    def _on_setpoint(self, m: Setpoint) -> None:
        with self.lock:
            self.references.append(list(m.reference))


def forger(setpoint: bool) -> Callable[[ZenohBus], None]:
    """Publishes a command beyond the limits (and a setpoint far away) 20 times a second."""
    def build(bus: ZenohBus) -> None:
        def send(t: float) -> None:
            bus.publish(Topic.CMD, Command(stamp=t, u=FORGED, saturated=False, fix_stamp=t))
            if setpoint:
                bus.publish(Topic.SETPOINT, Setpoint(stamp=t, reference=FAR))
        bus.every(0.05, send)
    return build


@contextlib.contextmanager
def spinning(make: Callable[[], ZenohBus], build: Callable[[ZenohBus], Any]) -> Iterator[tuple[ZenohBus, Any]]:
    bus = make()
    node = build(bus)
    stop = threading.Event()
    thread = threading.Thread(target=bus.spin, args=(stop,), daemon=True)
    thread.start()
    try:
        yield bus, node
    finally:
        stop.set()
        bus.stop()
        thread.join(5)
        bus.close()


def test_the_loop_flies_over_mtls_and_the_acl_refuses_strangers_and_unauthorised_publishers(tmp_path: Path) -> None:
    tls = make_certs(tmp_path / "tls")
    cfg: StackConfig = unique_config()
    endpoint = f"tls/127.0.0.1:{free_tcp_port()}"
    epoch = time.time()

    def bus_of(name: str, machine: str) -> Callable[[], ZenohBus]:
        return lambda: ZenohBus.from_config(name, cfg, conf=client_config(tls, endpoint, machine),
                                            time_scale=TIME_SCALE, epoch=epoch, mission_start=0.0)

    with zenoh.open(router_config(tls, endpoint)), contextlib.ExitStack() as stack:
        # A stranger without a certificate does not get a session at all.
        with pytest.raises(zenoh.ZError):
            zenoh.open(client_config(tls, endpoint, None))
        _, probe = stack.enter_context(spinning(bus_of("probe", "onboard"), Probe))
        _, onboard_seen = stack.enter_context(spinning(bus_of("onboard-recorder", "onboard"), Commands))
        _, ground_seen = stack.enter_context(spinning(bus_of("ground-recorder", "ground"), Commands))
        _, intruder_seen = stack.enter_context(spinning(bus_of("intruder-recorder", "intruder"), Commands))
        services = {}
        for name, machine in MACHINE_OF.items():
            _, services[name] = stack.enter_context(
                spinning(bus_of(name, machine), lambda bus, name=name: build_service(name, bus, cfg)))
        # Signed but not authorised for cmd: the ground host, and a host the ACL does not name at all.
        stack.enter_context(spinning(bus_of("ground-forger", "ground"), forger(setpoint=False)))
        stack.enter_context(spinning(bus_of("intruder", "intruder"), forger(setpoint=True)))

        reference = cfg.controller.reference[:2]
        wait_for(lambda: horizontal_error(probe, reference) < 0.15, 120, "the vehicle to reach (2, 4) over mTLS")
        wait_for(lambda: len(onboard_seen.u) > 100 and len(ground_seen.u) > 100, 30, "commands on both hosts")
        with onboard_seen.lock, ground_seen.lock:
            for seen in (onboard_seen, ground_seen):
                assert FORGED not in seen.u  # no host received a forged command through the router
                assert all(max(abs(u[0]), abs(u[1])) <= 0.1 + 1e-12 for u in seen.u)
                assert FAR not in seen.references  # nor the intruder's setpoint
        assert np.allclose(services["controller"].core.reference[:2], reference)
        assert horizontal_error(probe, reference) < 0.5
        assert set(probe.health) >= set(MACHINE_OF)  # every service's health crossed the ACL
        with intruder_seen.lock:  # a certificate the ACL does not name receives nothing either
            assert intruder_seen.u == [] and intruder_seen.references == []


def test_a_fleets_bundles_cross_the_acl_from_the_machine_that_may_publish_them_only(tmp_path: Path) -> None:
    """A fleet process puts bundles on ROOT/@fleet/TOPIC (common/bus/bundle.py): the anchors' bundled
    fixes reach an onboard fleet, a ground fleet's bundled commands do not."""
    from uwbquad.common.config import grid_fleet
    from uwbquad.common.messages import UwbFix

    tls = make_certs(tmp_path / "tls")
    fleet = grid_fleet(unique_config(), 2).fleet()
    endpoint = f"tls/127.0.0.1:{free_tcp_port()}"

    def fleet_of(name: str, machine: str) -> Callable[[], ZenohBus]:
        def make() -> ZenohBus:
            hub = ZenohBus.from_config(name, fleet[0], conf=client_config(tls, endpoint, machine))
            views.setdefault(name, [hub, hub.view(name, fleet[1], seed=1)])
            return hub
        return make

    views: dict[str, list[ZenohBus]] = {}
    fixes: dict[str, int] = {v.vehicle: 0 for v in fleet}
    commands: list[Command] = []
    sent: list[float] = []  # the ground fleet's commands

    def hear(hub: ZenohBus) -> None:
        for bus, v in zip(views["estimator"], fleet, strict=True):
            bus.subscribe(Topic.FIX, UwbFix, lambda m, v=v.vehicle: fixes.__setitem__(v, fixes[v] + 1))
            bus.subscribe(Topic.CMD, Command, commands.append)

    def every_vehicle_publishes(send: Callable[[ZenohBus, float], None]) -> Callable[[ZenohBus], None]:
        def build(hub: ZenohBus) -> None:
            start = hub.now() + 1.0  # the subscriptions cross the router meanwhile
            for bus in views[hub.service]:  # due together: one pass, one bundle
                bus.every(0.05, lambda t, bus=bus: send(bus, t), start=start)
        return build

    def fix(bus: ZenohBus, t: float) -> None:
        bus.publish(Topic.FIX, UwbFix(stamp=t, position=[1.0, 2.0, 1.0], n_used=4, residual_rms=0.01,
                                      filtered=False))

    def cmd(bus: ZenohBus, t: float) -> None:
        bus.publish(Topic.CMD, Command(stamp=t, u=FORGED, saturated=False, fix_stamp=t))
        sent.append(t)

    with zenoh.open(router_config(tls, endpoint)), contextlib.ExitStack() as stack:
        for name, machine, build in (("estimator", "onboard", hear), ("uwb", "anchors", every_vehicle_publishes(fix)),
                                     ("controller", "ground", every_vehicle_publishes(cmd))):
            stack.enter_context(spinning(fleet_of(name, machine), build))
            stack.callback(views[name][1].close)  # the view before its hub
        wait_for(lambda: min(fixes.values()) >= 20, 30, "the anchors' bundled fixes on the onboard fleet")
        assert len(sent) >= 40
        assert commands == []  # the ground's bundles of commands never crossed the router
