"""The whole stack in one process on real zenoh: a router session and one ZenohBus per service, each
spinning in its own thread. Used by the stack and browser tests and by `bench paper --transport zenoh`.

Time: the mission starts at bus time 0, `lead` s of wall time after start_stack is called; bus time
runs from -lead * time_scale meanwhile, so nodes built during the lead (observers first, then the
services) are spinning, with their routes settled, when the mission begins. Every bus gets the
stack's epoch, mission start and the configuration's seed (ZenohBus.from_config).
"""

from __future__ import annotations

import contextlib
import logging
import math
import socket
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import zenoh

from uwbquad.common.bus.zenoh_bus import ZenohBus
from uwbquad.common.bus.zenoh_config import make_config
from uwbquad.common.config import StackConfig
from uwbquad.common.errors import ConfigError
from uwbquad.common.keys import Keys
from uwbquad.services.graph import SERVICE_NAMES, build_service, link_seed

log = logging.getLogger(__name__)


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Node:
    """One bus with its spinning thread; for a fleet, `views` are the other vehicles' buses sharing
    the bus's session and thread, and `services` every vehicle's service in fleet order."""

    name: str
    bus: ZenohBus
    stop: threading.Event
    thread: threading.Thread
    service: Any = None
    views: list[ZenohBus] = field(default_factory=list)
    services: list[Any] = field(default_factory=list)


@dataclass
class InProcessStack:
    """Started by `start_stack`; `nodes` by node name; `endpoint` is the router's; `epoch` the wall
    time (s since 1970) of bus time 0; `mission_start` the bus time (s) the mission begins."""

    cfg: StackConfig
    endpoint: str
    time_scale: float
    epoch: float
    mission_start: float = 0.0
    nodes: dict[str, Node] = field(default_factory=dict)

    @property
    def keys(self) -> Keys:
        return Keys(self.cfg.root, self.cfg.vehicle)

    def client_config(self) -> zenoh.Config:
        return make_config(mode="client", connect=[self.endpoint])

    def add(self, name: str, make: Callable[[ZenohBus], Any] | None = None) -> Node:
        """Start a bus named `name` spinning in a thread; `make(bus)` builds what runs on it
        (default: the service of that name, for every vehicle of a fleet on one session and thread;
        `make` gets vehicle 0's bus). Build happens before spinning starts."""
        fleet = self.cfg.fleet()
        bus = ZenohBus.from_config(name, fleet[0], conf=self.client_config(), time_scale=self.time_scale,
                                   epoch=self.epoch, mission_start=self.mission_start)
        views: list[ZenohBus] = []
        services: list[Any] = []
        if make is not None:
            service = make(bus)
        else:
            service = build_service(name, bus, fleet[0], fleet=len(fleet))
            services.append(service)
            for k, vcfg in enumerate(fleet[1:], 1):
                view = bus.view(name, vcfg, seed=link_seed(self.cfg.seed, k))
                views.append(view)
                services.append(build_service(name, view, vcfg, vehicle=k, fleet=len(fleet)))
        stop = threading.Event()
        thread = threading.Thread(target=bus.spin, args=(stop,), name=f"bus-{name}", daemon=True)
        node = Node(name, bus, stop, thread, service, views, services)
        self.nodes[name] = node
        thread.start()
        return node

    def remove(self, name: str) -> None:
        node = self.nodes.pop(name)
        node.stop.set()
        node.bus.stop()
        node.thread.join(timeout=5.0)
        for view in node.views:
            view.close()
        node.bus.close()


@contextlib.contextmanager
def start_stack(cfg: StackConfig, *, services: Sequence[str] = SERVICE_NAMES, time_scale: float = 1.0,
                port: int | None = None, lead: float = 0.0,
                observers: Mapping[str, Callable[[ZenohBus], Any]] | None = None) -> Iterator[InProcessStack]:
    """A router on 127.0.0.1 (multicast off), then the `observers` (name -> make(bus), e.g. a
    recorder that must hear everything from the first message), then the listed services, each on
    its own session. The mission starts at bus time 0, `lead` s of wall time from now."""
    if not (math.isfinite(lead) and lead >= 0):
        raise ConfigError(f"stack lead must be a finite number of s >= 0, got {lead!r}")
    endpoint = f"tcp/127.0.0.1:{port or free_tcp_port()}"
    with zenoh.open(make_config(mode="router", listen=[endpoint])):
        stack = InProcessStack(cfg, endpoint, time_scale, epoch=time.time() + lead, mission_start=0.0)
        try:
            for name, make in (observers or {}).items():
                stack.add(name, make)
            for name in services:
                stack.add(name)
            yield stack
        finally:
            for name in list(stack.nodes):
                stack.remove(name)
