"""deploy/router-tls.json5's access control against what each machine of deploy/machines/ publishes:
every topic its services put, on a vehicle's key and as a fleet bundle (common/bus/bundle.py, whose
"@fleet" chunk no wildcard matches), and nothing another machine's services put."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Any

import pytest
import zenoh

from uwbquad.common.bus.bundle import bundle_key
from uwbquad.common.bus.sim_bus import SimLoop
from uwbquad.common.config import StackConfig
from uwbquad.common.keys import Keys, Topic
from uwbquad.services.graph import SERVICE_NAMES, build_service

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
KEYS = Keys("lab/room1", "uav3")  # any root, any vehicle
# What each node puts (besides its health and liveliness token): the data flow of common/keys.py.
PUBLISHES = {
    "plant": (Topic.TRUTH, Topic.IMU),
    "uwb": (Topic.RANGES, Topic.TDOA, Topic.FIX, Topic.ANCHORS),
    "estimator": (Topic.ESTIMATE, Topic.ANCHOR_HEALTH),
    "controller": (Topic.CMD,),
    "dashboard": (Topic.SETPOINT, Topic.ANCHOR_CMD, Topic.ESTIMATOR_CMD, Topic.LINK_CMD),
}


def _acl() -> dict[str, Any]:
    return json.loads(zenoh.Config.from_file(str(DEPLOY / "router-tls.json5")).get_json("access_control"))


def _machines() -> dict[str, list[str]]:
    """Machine name (its certificate's common name) -> the nodes it runs."""
    machines = {}
    for path in sorted((DEPLOY / "machines").glob("*.toml")):
        m = tomllib.loads(path.read_text())
        machines[m["name"]] = list(m.get("services", [])) + (["dashboard"] if m.get("dashboard") else [])
    return machines


def _allowed(acl: dict[str, Any], subject: str, flow: str, message: str, key: str) -> bool:
    rules = {r["id"]: r for r in acl["rules"]}
    subject_ids = {s["id"] for s in acl["subjects"] if subject in s.get("cert_common_names", [])}
    for policy in acl["policies"]:
        if not subject_ids & set(policy["subjects"]):
            continue
        for rule in (rules[r] for r in policy["rules"]):
            if (rule["permission"] == "allow" and flow in rule["flows"] and message in rule["messages"]
                    and any(zenoh.KeyExpr(e).includes(zenoh.KeyExpr(key)) for e in rule["key_exprs"])):
                return True
    return False


def _puts(topic: Topic, service: str | None = None) -> tuple[str, str]:
    """A topic's key on a vehicle and its fleet bundle's key."""
    key = KEYS.key(topic, service)
    return key, bundle_key(KEYS.root, key[len(KEYS.prefix) + 1:])


def test_the_spec_names_every_topic_a_default_flight_puts() -> None:
    """PUBLISHES is checked against the services themselves: the keys each bus put on in 3 s."""
    loop = SimLoop(0)
    cfg = StackConfig()
    buses = {name: loop.bus(name, Keys(cfg.root, cfg.vehicle)) for name in SERVICE_NAMES}
    for name, bus in buses.items():
        build_service(name, bus, cfg)
    loop.run_until(3.0)
    for name, bus in buses.items():
        put = {key.removeprefix(f"{cfg.root}/{cfg.vehicle}/") for key in bus._seq}
        assert put - {f"health/{name}"} <= {t.value for t in PUBLISHES[name]}, name


@pytest.mark.parametrize("machine", sorted(_machines()))
def test_each_machine_may_put_what_its_nodes_publish_and_nothing_another_machines_do(machine: str) -> None:
    acl = _acl()
    nodes = _machines()[machine]
    for node, topics in PUBLISHES.items():
        for topic in topics:
            for key in _puts(topic):
                assert _allowed(acl, machine, "ingress", "put", key) == (node in nodes), (machine, key)
    for node in nodes:
        for key in _puts(Topic.HEALTH, node):
            assert _allowed(acl, machine, "ingress", "put", key), (machine, key)
    for topic in Topic:  # and every machine hears everything, bundles too
        if topic not in (Topic.HEALTH, Topic.ALIVE):
            for key in _puts(topic):
                assert _allowed(acl, machine, "egress", "put", key), (machine, key)
                assert _allowed(acl, machine, "ingress", "declare_subscriber", key), (machine, key)


def test_a_stranger_may_do_nothing() -> None:
    acl = _acl()
    for topic in (Topic.CMD, Topic.TRUTH, Topic.SETPOINT):
        for key in _puts(topic):
            assert not _allowed(acl, "intruder", "ingress", "put", key)
            assert not _allowed(acl, "intruder", "egress", "put", key)
