"""The dashboard as a node of the graph: built on a bus from the StackConfig, like a service.

`build_dashboard(bus, cfg, host, port)` is what a node builder calls for NodeName.DASHBOARD; the
result is a context manager (and has close()) that stops the web server when the node stops.
"""

from __future__ import annotations

import ipaddress

from uwbquad.common.bus.base import Bus
from uwbquad.common.config import StackConfig
from uwbquad.common.errors import ConfigError
from uwbquad.dashboard.app import Dashboard, FleetDashboard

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
        raise ConfigError(f"dashboard host {host!r} is reachable from other machines and the page has no login; "
                          "serve it on 127.0.0.1 and reach it through an SSH tunnel, or pass --allow-remote "
                          "on a trusted network")


def build_dashboard(bus: Bus, cfg: StackConfig, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *,
                    allow_remote: bool = False) -> Dashboard:
    """The dashboard of cfg's vehicle on `bus`, serving http://host:port/ (port 0: any free port;
    a taken port falls back to a free one, see Dashboard.port). It subscribes and schedules its
    timers at once, like build_service; leave it with `with` or close(). The page flies the vehicle
    and has no login, so a host other than loopback is refused unless allow_remote (the CLI's
    --allow-remote) says the network is trusted."""
    check_dashboard_host(host, allow_remote)
    return Dashboard(bus, cfg, host=host, port=port)


def build_fleet_dashboard(buses: list[Bus], cfgs: list[StackConfig], host: str = DEFAULT_HOST,
                          port: int = DEFAULT_PORT, *, allow_remote: bool = False) -> FleetDashboard:
    """build_dashboard for a fleet: one bus per vehicle config (StackConfig.fleet() order)."""
    check_dashboard_host(host, allow_remote)
    return FleetDashboard(buses, cfgs, host=host, port=port)
