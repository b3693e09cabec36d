"""Across hosts: services spread over Linux network namespaces, each with its own address, joined by veth
pairs to a ground namespace that hosts the router. Needs root; skips with the reason otherwise."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.stack.conftest import horizontal_error, probe_on, unique_config
from tests.waiting import wait_for

pytestmark = [pytest.mark.slow, pytest.mark.netns]
TIME_SCALE = 4.0
PORT = 7447


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True)


def _can_make_namespaces() -> str | None:
    if os.geteuid() != 0:
        return "needs root to create network namespaces"
    if shutil.which("ip") is None:
        return "needs iproute2 (ip)"
    probe = f"uq-probe-{uuid.uuid4().hex[:6]}"
    try:
        _ip("netns", "add", probe)
    except subprocess.CalledProcessError as exc:
        return f"cannot create a network namespace: {exc.stderr.decode().strip()}"
    _ip("netns", "del", probe)
    return None


@pytest.fixture
def hosts() -> Iterator[dict[str, str]]:
    """Namespaces ground (router, 10.77.x.1), onboard (10.77.1.2), anchors (10.77.2.2); the test itself
    reaches ground over a third pair (10.77.3.1 here, 10.77.3.2 in ground)."""
    reason = _can_make_namespaces()
    if reason:
        pytest.skip(reason)
    tag = uuid.uuid4().hex[:5]
    ns = {"ground": f"uq-g-{tag}", "onboard": f"uq-o-{tag}", "anchors": f"uq-a-{tag}"}
    veths: list[str] = []
    try:
        for name in ns.values():
            _ip("netns", "add", name)
            _ip("-n", name, "link", "set", "lo", "up")
        for i, (peer, peer_addr) in enumerate((("onboard", "10.77.1.2"), ("anchors", "10.77.2.2")), start=1):
            a, b = f"uqg{i}{tag}", f"uqp{i}{tag}"
            _ip("link", "add", a, "type", "veth", "peer", "name", b)
            veths.append(a)
            _ip("link", "set", a, "netns", ns["ground"])
            _ip("link", "set", b, "netns", ns[peer])
            _ip("-n", ns["ground"], "addr", "add", f"10.77.{i}.1/24", "dev", a)
            _ip("-n", ns[peer], "addr", "add", f"{peer_addr}/24", "dev", b)
            _ip("-n", ns["ground"], "link", "set", a, "up")
            _ip("-n", ns[peer], "link", "set", b, "up")
        a, b = f"uqh{tag}", f"uqt{tag}"
        _ip("link", "add", a, "type", "veth", "peer", "name", b)
        veths.append(a)
        _ip("link", "set", b, "netns", ns["ground"])
        _ip("addr", "add", "10.77.3.1/24", "dev", a)
        _ip("-n", ns["ground"], "addr", "add", "10.77.3.2/24", "dev", b)
        _ip("link", "set", a, "up")
        _ip("-n", ns["ground"], "link", "set", b, "up")
        yield ns
    finally:
        for name in ns.values():
            subprocess.run(["ip", "netns", "del", name], capture_output=True)
        for v in veths:
            subprocess.run(["ip", "link", "del", v], capture_output=True)


def _start_in(ns: str, args: list[str]) -> subprocess.Popen[bytes]:
    return subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-m", "uwbquad.app.cli", "--log-level",
                             "WARNING", *args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def test_flight_across_three_namespaces_recovers_after_a_service_is_killed_and_restarted(
        hosts: dict[str, str], tmp_path: Path) -> None:
    cfg = unique_config()
    config_file = tmp_path / "stack.json"
    config_file.write_text(json.dumps({"root": cfg.root}))
    epoch = time.time()
    common = ["--config", str(config_file), "--time-scale", str(TIME_SCALE), "--epoch", repr(epoch)]
    procs: dict[str, subprocess.Popen[bytes]] = {
        "router": _start_in(hosts["ground"], ["router", "--listen", f"tcp/0.0.0.0:{PORT}"])}

    def start(name: str, where: str, router_ip: str) -> None:
        procs[name] = _start_in(hosts[where], ["run", name, "--connect", f"tcp/{router_ip}:{PORT}", *common])

    for name in ("plant", "estimator", "controller"):
        start(name, "onboard", "10.77.1.1")
    start("uwb", "anchors", "10.77.2.1")
    ref = cfg.controller.reference[:2]
    try:
        with probe_on(f"tcp/10.77.3.2:{PORT}", cfg, TIME_SCALE, epoch) as probe:
            wait_for(lambda: horizontal_error(probe, ref) < 0.15, 120, "the hover across namespaces")
            procs["estimator"].send_signal(signal.SIGKILL)
            procs["estimator"].wait(10)
            # Without estimates the controller is silent; the plant holds, then levels off (failsafe).
            t_killed = probe.truth.stamp if probe.truth else 0.0
            wait_for(lambda: probe.truth is not None and probe.truth.stamp > t_killed + 2.0, 30,
                     "two seconds of flight without an estimator")
            start("estimator", "onboard", "10.77.1.1")
            stamp_restart = probe.truth.stamp if probe.truth else 0.0
            wait_for(lambda: probe.estimate is not None and probe.estimate.stamp > stamp_restart, 30,
                     "estimates from the restarted estimator")
            wait_for(lambda: horizontal_error(probe, ref) < 0.15, 120, "recovery to the setpoint")
        for name, proc in procs.items():
            assert proc.poll() is None, f"{name} died"
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in procs.values():
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
