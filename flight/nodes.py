"""Every node that can run on a bus, built one way: the four services and the dashboard.

`uwbquad run` and `uwbquad up` build whatever they run through `build_node`, so the launcher has no
special case for the dashboard. This module sits on the flight floor because it knows both peers
(services/ and dashboard/), which never import each other.
"""

from __future__ import annotations

import contextlib
import errno
import socket
from contextlib import AbstractContextManager
from typing import Any

from uwbquad.common.bus.base import Bus
from uwbquad.common.config import StackConfig
from uwbquad.common.errors import ConfigError
from uwbquad.common.vocabulary import NodeName, ServiceName, choices
from uwbquad.services.graph import build_service


def build_node(name: NodeName | str, bus: Bus, cfg: StackConfig, *, host: str = "127.0.0.1",
               port: int = 8080, allow_remote: bool = False, token: str | None = None, vehicle: int = 0,
               fleet: int = 1) -> AbstractContextManager[Any]:
    """Build node `name` on `bus`; it subscribes and schedules its timers at once. Enter the returned
    context to get the node (a service object, or the dashboard); leaving it releases what the node
    holds (the dashboard's web server). host, port: where the dashboard serves HTTP (port 0: any free
    port); services ignore them. A dashboard port another server holds is refused, not replaced.
    token: the dashboard serves behind a token gate (dashboard.node.build_dashboard)."""
    try:
        node = NodeName(name)
    except ValueError:
        raise ConfigError(f"unknown node {name!r}; nodes are {choices(NodeName)}") from None
    if node is NodeName.DASHBOARD:
        return _build_dashboard(bus, cfg, host, port, allow_remote, token)
    return contextlib.nullcontext(build_service(ServiceName(node), bus, cfg, vehicle=vehicle, fleet=fleet))


def _build_dashboard(bus: Bus, cfg: StackConfig, host: str, port: int,
                     allow_remote: bool = False, token: str | None = None) -> AbstractContextManager[Any]:
    from uwbquad.dashboard.node import build_dashboard

    if not 0 <= port < 65536:
        raise ConfigError(f"dashboard port {port} is not a TCP port (0 to 65535)")
    check_port_free(host, port, what="dashboard", flag="--port")
    dashboard = build_dashboard(bus, cfg, host, port, allow_remote=allow_remote, token=token)
    # viser moves to the next free port when the asked one is taken; a raced port is refused all the same.
    if port and dashboard.port != port:
        dashboard.close()
        raise ConfigError(port_taken_message(port, host, what="dashboard", flag="--port"))
    return dashboard


def port_taken_message(port: int, host: str, *, what: str, flag: str) -> str:
    return f"{what} port {port} on {host} is taken by another program; choose another with {flag}"


def check_port_free(host: str, port: int, *, what: str, flag: str) -> None:
    """Refuse (ConfigError naming the port and `flag`) a TCP port someone already listens on at `host`.
    Probed with SO_REUSEADDR, as servers bind, so connections lingering in TIME_WAIT do not count."""
    if port == 0:
        return
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host.strip("[]"), port))
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise ConfigError(port_taken_message(port, host, what=what, flag=flag)) from None
            raise ConfigError(f"{what} cannot listen on {host}:{port}: {exc.strerror}; choose another with "
                              f"{flag}") from None
