"""Shared fixtures: a free TCP port, a zenoh router on 127.0.0.1 opened in this process, peer/client
configs that reach it, and a key root unique to each test (so tests never hear one another)."""

from __future__ import annotations

import re
import signal
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import pytest
import zenoh

from uwbquad.common.bus.zenoh_config import make_config
from uwbquad.common.keys import Keys
from uwbquad.flight.inprocess import free_tcp_port


@pytest.fixture
def keep_signal_handlers() -> Iterator[None]:
    """A command run in process that got as far as installing its stop handlers must not leave them in
    pytest (use with pytest.mark.usefixtures)."""
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    yield
    for s, handler in saved.items():
        signal.signal(s, handler)


@pytest.fixture
def free_port() -> int:
    return free_tcp_port()


@pytest.fixture
def key_root(request: pytest.FixtureRequest) -> str:
    """"test/<test name>/<random>": a namespace no other test (or run) shares."""
    name = re.sub(r"[^A-Za-z0-9_\-]", "_", request.node.name)[:60]
    return f"test/{name}/{uuid.uuid4().hex[:10]}"


@pytest.fixture
def keys(key_root: str) -> Keys:
    return Keys(root=key_root, vehicle="uav0")


@dataclass(frozen=True)
class Router:
    session: zenoh.Session
    endpoint: str  # "tcp/127.0.0.1:PORT"

    def peer_config(self) -> zenoh.Config:
        """A fresh peer config that connects to this router only (multicast off)."""
        return make_config("peer", connect=[self.endpoint])

    def client_config(self) -> zenoh.Config:
        return make_config("client", connect=[self.endpoint])


@pytest.fixture
def zenoh_router(free_port: int) -> Iterator[Router]:
    """A zenoh router session listening on tcp/127.0.0.1:<free port>, closed after the test."""
    endpoint = f"tcp/127.0.0.1:{free_port}"
    session = zenoh.open(make_config("router", listen=[endpoint]))
    try:
        yield Router(session, endpoint)
    finally:
        session.close()


@pytest.fixture
def zenoh_session(zenoh_router: Router) -> Iterator[Callable[[str], zenoh.Session]]:
    """Opens sessions ("peer" or "client") connected to the test's router; all closed afterwards."""
    opened: list[zenoh.Session] = []

    def open_session(mode: str = "peer") -> zenoh.Session:
        conf = zenoh_router.peer_config() if mode == "peer" else zenoh_router.client_config()
        session = zenoh.open(conf)
        opened.append(session)
        return session

    try:
        yield open_session
    finally:
        for session in opened:
            session.close()
