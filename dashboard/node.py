"""The dashboard as a node of the graph: built on a bus from the StackConfig, like a service.

`build_dashboard(bus, cfg, host, port)` is what a node builder calls for NodeName.DASHBOARD; the
result is a context manager (and has close()) that stops the web server when the node stops.
"""

from __future__ import annotations

from uwbquad.common.bus.base import Bus
from uwbquad.common.config import StackConfig
from uwbquad.dashboard.app import Dashboard

DEFAULT_HOST = "127.0.0.1"  # loopback: the page controls the vehicle, so it is not served outside by default
DEFAULT_PORT = 8080


def build_dashboard(bus: Bus, cfg: StackConfig, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT) -> Dashboard:
    """The dashboard of cfg's vehicle on `bus`, serving http://host:port/ (port 0: any free port;
    a taken port falls back to a free one, see Dashboard.port). It subscribes and schedules its
    timers at once, like build_service; leave it with `with` or close()."""
    return Dashboard(bus, cfg, host=host, port=port)
