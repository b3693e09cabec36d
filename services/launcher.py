"""Running services on real zenoh: one service per process (`run`), a router (`router`), and the whole
stack on one machine (`up`: a router in this process, every service as its own OS process)."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from types import FrameType

import zenoh

from common.bus.zenoh_bus import ZenohBus
from common.bus.zenoh_config import make_config
from common.config import StackConfig
from common.keys import Keys
from services.graph import SERVICE_NAMES, build_service

log = logging.getLogger(__name__)

STOP_GRACE = 3.0  # s a child gets to exit after SIGTERM before it is killed


def _stop_on_signals(stop: threading.Event) -> None:
    def handler(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def run_service(name: str, cfg: StackConfig, conf: zenoh.Config, *, time_scale: float = 1.0,
                epoch: float | None = None, stop: threading.Event | None = None,
                dashboard_bind: tuple[str, int] = ("127.0.0.1", 8080)) -> None:
    """Run service `name` on a zenoh session until `stop` is set (or SIGINT/SIGTERM in the main thread)."""
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        _stop_on_signals(stop)
    epoch = time.time() if epoch is None else epoch
    keys = Keys(cfg.root, cfg.vehicle)
    with ZenohBus(name, keys, conf=conf, links=cfg.links, bus_cfg=cfg.bus, time_scale=time_scale,
                  epoch=epoch) as bus:
        if name == "dashboard":
            from dashboard.app import Dashboard

            Dashboard(bus, cfg, host=dashboard_bind[0], port=dashboard_bind[1])
        else:
            build_service(name, bus, cfg)
        log.info("%s running for vehicle %s under %s", name, cfg.vehicle, keys.prefix)
        bus.spin(stop)
    log.info("%s stopped", name)


def run_router(conf: zenoh.Config, stop: threading.Event | None = None) -> None:
    """A zenoh router in this Python process (there is no zenohd here), until stopped."""
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        _stop_on_signals(stop)
    with zenoh.open(conf):
        log.info("router up")
        stop.wait()
    log.info("router stopped")


def up(cfg: StackConfig, config_path: Path | None, *, listen: str = "tcp/127.0.0.1:7447",
       time_scale: float = 1.0, dashboard: bool = True, dashboard_host: str = "127.0.0.1",
       dashboard_port: int = 8080, services: Sequence[str] = SERVICE_NAMES) -> int:
    """The whole stack on this machine. Blocks until Ctrl-C; returns a process exit code."""
    stop = threading.Event()
    _stop_on_signals(stop)
    epoch = time.time()
    router_conf = make_config(mode="router", listen=[listen])
    connect = listen.replace("0.0.0.0", "127.0.0.1")
    children: dict[str, subprocess.Popen[bytes]] = {}
    with zenoh.open(router_conf):
        common = ["--connect", connect, "--time-scale", str(time_scale), "--epoch", repr(epoch)]
        if config_path is not None:
            common += ["--config", str(config_path)]
        names = list(services) + (["dashboard"] if dashboard else [])
        for name in names:
            extra = ["--host", dashboard_host, "--port", str(dashboard_port)] if name == "dashboard" else []
            cmd = [sys.executable, "-m", "services.cli", "run", name, *common, *extra]
            children[name] = subprocess.Popen(cmd, env=dict(os.environ, PYTHONUNBUFFERED="1"))
        print(f"uwbquad up: router on {listen}; services {', '.join(names)} (pids "
              f"{', '.join(str(p.pid) for p in children.values())}); vehicle {cfg.vehicle} under {cfg.root}/")
        if dashboard:
            print(f"dashboard: http://{dashboard_host}:{dashboard_port}/   (Ctrl-C stops everything)")
        else:
            print("Ctrl-C stops everything")
        code = 0
        while not stop.wait(0.2):
            dead = {n: p.returncode for n, p in children.items() if p.poll() is not None}
            if dead:
                log.error("service(s) exited: %s; stopping the stack", dead)
                code = 1
                break
        _terminate(children)
    print("uwbquad up: stopped")
    return code


def _terminate(children: dict[str, subprocess.Popen[bytes]]) -> None:
    for p in children.values():
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + STOP_GRACE
    for name, p in children.items():
        try:
            p.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            log.warning("%s did not stop within %.0f s; killing it", name, STOP_GRACE)
            p.kill()
            p.wait()
