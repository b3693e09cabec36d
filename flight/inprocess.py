"""The whole stack in one process on real zenoh: a router session and one ZenohBus per service, each
spinning in its own thread. Used by the stack and browser tests and by `bench paper --transport zenoh`.
"""

from __future__ import annotations

import contextlib
import logging
import socket
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import zenoh

from uwbquad.common.bus.zenoh_bus import ZenohBus
from uwbquad.common.bus.zenoh_config import make_config
from uwbquad.common.config import StackConfig
from uwbquad.common.keys import Keys
from uwbquad.services.graph import SERVICE_NAMES, build_service

log = logging.getLogger(__name__)


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Node:
    """One bus with its spinning thread."""

    name: str
    bus: ZenohBus
    stop: threading.Event
    thread: threading.Thread
    service: Any = None


@dataclass
class InProcessStack:
    """Started by `start_stack`; `nodes` by service name; `endpoint` is the router's."""

    cfg: StackConfig
    endpoint: str
    time_scale: float
    epoch: float
    nodes: dict[str, Node] = field(default_factory=dict)

    @property
    def keys(self) -> Keys:
        return Keys(self.cfg.root, self.cfg.vehicle)

    def client_config(self) -> zenoh.Config:
        return make_config(mode="client", connect=[self.endpoint])

    def add(self, name: str, make: Callable[[ZenohBus], Any] | None = None) -> Node:
        """Start a bus named `name` spinning in a thread; `make(bus)` builds what runs on it
        (default: the service of that name). Build happens before spinning starts."""
        bus = ZenohBus(name, self.keys, conf=self.client_config(), links=self.cfg.links, bus_cfg=self.cfg.bus,
                       time_scale=self.time_scale, epoch=self.epoch)
        service = make(bus) if make is not None else build_service(name, bus, self.cfg)
        stop = threading.Event()
        thread = threading.Thread(target=bus.spin, args=(stop,), name=f"bus-{name}", daemon=True)
        node = Node(name, bus, stop, thread, service)
        self.nodes[name] = node
        thread.start()
        return node

    def remove(self, name: str) -> None:
        node = self.nodes.pop(name)
        node.stop.set()
        node.bus.stop()
        node.thread.join(timeout=5.0)
        node.bus.close()


@contextlib.contextmanager
def start_stack(cfg: StackConfig, *, services: Sequence[str] = SERVICE_NAMES, time_scale: float = 1.0,
                port: int | None = None) -> Iterator[InProcessStack]:
    """A router on 127.0.0.1 (multicast off) and the listed services, each on its own session."""
    endpoint = f"tcp/127.0.0.1:{port or free_tcp_port()}"
    with zenoh.open(make_config(mode="router", listen=[endpoint])):
        stack = InProcessStack(cfg, endpoint, time_scale, epoch=time.time())
        try:
            for name in services:
                stack.add(name)
            yield stack
        finally:
            for name in list(stack.nodes):
                stack.remove(name)
