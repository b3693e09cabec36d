"""The dashboard as a node of the graph: built on a bus from the StackConfig, like a service.

`build_dashboard(bus, cfg, host, port)` is what a node builder calls for NodeName.DASHBOARD; the
result is a context manager (and has close()) that stops the web server when the node stops.
"""

from __future__ import annotations

import ipaddress
from collections.abc import Callable
from typing import Any

from uwbquad.common.bus.base import Bus
from uwbquad.common.config import StackConfig
from uwbquad.common.errors import ConfigError
from uwbquad.dashboard.app import Dashboard, FleetDashboard
from uwbquad.dashboard.gate import TokenGate, check_token

DEFAULT_HOST = "127.0.0.1"  # loopback: the page controls the vehicle, so it is not served outside by default
DEFAULT_PORT = 8080


def is_loopback(host: str) -> bool:
    """host names this machine only (127.0.0.0/8, ::1, localhost)."""
    if host.strip("[]").lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False  # a host name: it may resolve to any interface


def check_dashboard_host(host: str, allow_remote: bool) -> None:
    """Refuse (ConfigError) a host other machines reach unless allow_remote."""
    if not allow_remote and not is_loopback(host):
        raise ConfigError(f"dashboard host {host!r} is reachable from other machines and the page has no login "
                          "of its own; serve it on 127.0.0.1 and reach it through an SSH tunnel, or pass "
                          "--allow-remote, which puts it behind a token (--token, or one generated and printed)")


class GatedDashboard:
    """A dashboard whose viser server listens on loopback behind a TokenGate on the public address:
    `port` is the gate's, `url` carries the token; everything else is the Dashboard's."""

    def __init__(self, dashboard: Dashboard, gate: TokenGate) -> None:
        self.dashboard, self.gate = dashboard, gate
        self.port = gate.port

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/?token={self.gate.token}"

    def __getattr__(self, name: str) -> Any:
        return getattr(self.dashboard, name)

    def close(self) -> None:
        """The gate first: it ends its connections to viser, so viser stops with no client of the gate."""
        try:
            self.gate.close()
        finally:
            self.dashboard.close()

    def __enter__(self) -> GatedDashboard:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def build_dashboard(bus: Bus, cfg: StackConfig, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *,
                    allow_remote: bool = False, token: str | None = None) -> Dashboard | GatedDashboard:
    """The dashboard of cfg's vehicle on `bus`, serving http://host:port/ (port 0: any free port;
    a taken port falls back to a free one, see Dashboard.port). It subscribes and schedules its
    timers at once, like build_service; leave it with `with` or close(). The page flies the vehicle,
    so a host other than loopback is refused unless allow_remote (the CLI's --allow-remote) and a
    `token`: viser then serves loopback on a free port and a TokenGate (dashboard/gate.py) serves
    host:port, passing only requests that carry the token."""
    check_dashboard_host(host, allow_remote)
    return _served(lambda h, p: Dashboard(bus, cfg, host=h, port=p), host, port, token)


def build_fleet_dashboard(buses: list[Bus], cfgs: list[StackConfig], host: str = DEFAULT_HOST,
                          port: int = DEFAULT_PORT, *, allow_remote: bool = False,
                          token: str | None = None) -> Dashboard | GatedDashboard:
    """build_dashboard for a fleet: one bus per vehicle config (StackConfig.fleet() order), the same
    host rules and token gate."""
    check_dashboard_host(host, allow_remote)
    return _served(lambda h, p: FleetDashboard(buses, cfgs, host=h, port=p), host, port, token)


def _served(make: Callable[[str, int], Dashboard], host: str, port: int,
            token: str | None) -> Dashboard | GatedDashboard:
    if token is None:
        if not is_loopback(host):
            raise ConfigError(f"dashboard host {host!r} is reachable from other machines: it needs a token "
                              "(--token, or --allow-remote without one to have one generated)")
        return make(host, port)
    check_token(token)
    inner = make("127.0.0.1", 0)
    try:
        gate = TokenGate(host, port, ("127.0.0.1", inner.port), token)
    except BaseException:
        inner.close()
        raise
    return GatedDashboard(inner, gate)
