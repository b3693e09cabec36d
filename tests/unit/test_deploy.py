"""deploy/ as documented: the router keeps a config file's endpoints, the TLS script makes X.509 v3
material with the extensions zenoh requires, the systemd units restart fast and pass the mission start."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path
from typing import Any

import pytest
import zenoh

from uwbquad.app import launcher
from uwbquad.app.cli import main

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


def routed_config(monkeypatch: pytest.MonkeyPatch, argv: list[str]) -> zenoh.Config:
    seen: dict[str, Any] = {}

    def fake_run_router(conf: zenoh.Config, stop: object = None) -> int:
        seen["conf"] = conf
        return 0

    monkeypatch.setattr(launcher, "run_router", fake_run_router)
    assert main(["router", *argv]) == 0
    return seen["conf"]


def test_router_keeps_the_listen_endpoints_of_its_zenoh_config(monkeypatch: pytest.MonkeyPatch) -> None:
    conf = routed_config(monkeypatch, ["--zenoh-config", str(DEPLOY / "router-tls.json5")])
    assert json.loads(conf.get_json("listen/endpoints")) == ["tls/0.0.0.0:7447"]
    assert json.loads(conf.get_json("access_control/enabled")) is True


def test_router_without_a_config_listens_on_the_default_tcp_port(monkeypatch: pytest.MonkeyPatch) -> None:
    conf = routed_config(monkeypatch, [])
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/0.0.0.0:7447"]


def certificate_text(path: Path) -> str:
    return subprocess.run(["openssl", "x509", "-in", str(path), "-noout", "-text"], check=True,
                          capture_output=True, text=True).stdout


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")
def test_make_certs_makes_v3_certificates_with_the_extensions_zenoh_requires(tmp_path: Path) -> None:
    out = tmp_path / "tls"
    subprocess.run(["sh", str(DEPLOY / "tls" / "make-certs.sh"), str(out), "192.168.1.10", "onboard", "ground"],
                   check=True, capture_output=True)
    ca, router, onboard = (certificate_text(out / f"{n}.crt") for n in ("ca", "router", "onboard"))
    for text in (ca, router, onboard):
        assert "Version: 3 (0x2)" in text
    assert re.search(r"Basic Constraints: critical\s+CA:TRUE", ca)
    assert re.search(r"Basic Constraints: critical\s+CA:FALSE", router)
    assert "IP Address:192.168.1.10" in router and "TLS Web Server Authentication" in router
    assert re.search(r"Subject: CN ?= ?onboard", onboard) and "TLS Web Client Authentication" in onboard
    for name in ("ca", "router", "onboard", "ground"):
        assert (out / f"{name}.key").stat().st_mode & 0o077 == 0  # keys readable by their owner only
    verified = subprocess.run(["openssl", "verify", "-CAfile", str(out / "ca.crt"), str(out / "onboard.crt"),
                               str(out / "router.crt")], capture_output=True, text=True)
    assert verified.returncode == 0, verified.stdout + verified.stderr


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")
def test_make_certs_refuses_a_machine_name_the_acl_cannot_hold(tmp_path: Path) -> None:
    done = subprocess.run(["sh", str(DEPLOY / "tls" / "make-certs.sh"), str(tmp_path), "router.local", "on board"],
                          capture_output=True, text=True)
    assert done.returncode == 2 and "machine name 'on board'" in done.stderr


@pytest.mark.parametrize("unit", ["uwbquad@.service", "uwbquad-router.service"])
def test_systemd_units_restart_well_under_the_drift_budget(unit: str) -> None:
    text = (DEPLOY / unit).read_text()
    (delay,) = re.findall(r"^RestartSec=(\d+)ms$", text, flags=re.M)
    assert int(delay) <= 500  # ms; a hovering vehicle may go 2 s without a service
    assert "StartLimitIntervalSec=0" in text  # never gives up restarting


def test_the_service_unit_passes_the_mission_start() -> None:
    assert "--mission-start ${UWBQUAD_MISSION_START}" in (DEPLOY / "uwbquad@.service").read_text()


@pytest.mark.parametrize("argv", [["run", "dashboard", "--host", "0.0.0.0", "--connect", "tcp/127.0.0.1:9"],
                                  ["dashboard", "--host", "192.168.1.10", "--connect", "tcp/127.0.0.1:9"],
                                  ["up", "--host", "0.0.0.0", "--listen", "tcp/127.0.0.1:9"]])
def test_the_dashboard_refuses_a_host_other_machines_reach_without_allow_remote(
        argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and "--allow-remote" in err and "no login" in err


@pytest.mark.parametrize("host, loopback", [("127.0.0.1", True), ("127.0.0.5", True), ("::1", True),
                                            ("[::1]", True), ("localhost", True), ("0.0.0.0", False),
                                            ("::", False), ("192.168.1.10", False), ("ground.local", False)])
def test_only_loopback_hosts_pass_without_allow_remote(host: str, loopback: bool) -> None:
    from uwbquad.common.errors import ConfigError
    from uwbquad.dashboard.node import check_dashboard_host

    check_dashboard_host(host, allow_remote=True)
    if loopback:
        check_dashboard_host(host, allow_remote=False)
    else:
        with pytest.raises(ConfigError, match="--allow-remote"):
            check_dashboard_host(host, allow_remote=False)
