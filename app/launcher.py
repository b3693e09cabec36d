"""Running services on real zenoh: one service per process (`run`), a router (`router`), and the whole
stack on one machine (`up`: a router in this process, every service as its own OS process)."""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import FrameType

import zenoh

from uwbquad.app.manifest import MachineManifest
from uwbquad.common.bus.base import check_time
from uwbquad.common.bus.zenoh_bus import ZenohBus
from uwbquad.common.bus.zenoh_config import make_config
from uwbquad.common.config import StackConfig
from uwbquad.common.errors import ConfigError
from uwbquad.common.keys import Keys
from uwbquad.services.graph import SERVICE_NAMES, build_service

log = logging.getLogger(__name__)

STOP_GRACE = 3.0  # s a child gets to exit after SIGTERM before it is killed
MISSION_LEAD = 3.0  # s of wall time from `up` to its mission start: the children start and build meanwhile


def _stop_on_signals(stop: threading.Event) -> None:
    def handler(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def run_service(name: str, cfg: StackConfig, conf: zenoh.Config, *, time_scale: float = 1.0,
                epoch: float | None = None, mission_start: float | None = None,
                stop: threading.Event | None = None,
                dashboard_bind: tuple[str, int] = ("127.0.0.1", 8080)) -> None:
    """Run service `name` on a zenoh session until `stop` is set (or SIGINT/SIGTERM in the main thread).
    `mission_start`: bus time (s) the mission began (`uwbquad up` passes its own); default now."""
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        _stop_on_signals(stop)
    if epoch is None:
        if time_scale != 1.0:
            raise ConfigError("--epoch is required with --time-scale other than 1, so that every process "
                              "shares one bus clock")
        epoch = 0.0  # bus time = Unix time: processes on NTP-synchronised machines agree
    keys = Keys(cfg.root, cfg.vehicle)
    with ZenohBus.from_config(name, cfg, conf=conf, time_scale=time_scale, epoch=epoch,
                              mission_start=mission_start) as bus, contextlib.ExitStack() as running:
        if mission_start is None:
            log.info("%s: the mission starts now, at bus time %r s (pass --mission-start to join another)",
                     name, bus.mission_start)
        if name == "dashboard":
            from uwbquad.dashboard.app import Dashboard

            running.enter_context(Dashboard(bus, cfg, host=dashboard_bind[0], port=dashboard_bind[1]))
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


def up(cfg: StackConfig, config_path: Path | None, machine: MachineManifest, *,
       mission_start: float | None = None) -> int:
    """Run what `machine` lists on this machine: a router in this process if it hosts one, and each
    service (and the dashboard) as its own OS process. Blocks until Ctrl-C; returns an exit code.
    Every child gets one `mission_start` (bus time, s; default: MISSION_LEAD s of wall time from now)."""
    stop = threading.Event()
    _stop_on_signals(stop)
    whole_stack = set(machine.services) == set(SERVICE_NAMES)
    if not whole_stack and machine.time_scale != 1.0:
        raise ConfigError("a time scale other than 1 needs the whole stack on one machine (one shared epoch)")
    # At time scale 1 bus time is Unix time, so a dashboard or service started later on any machine
    # agrees with it; a scaled stack counts from its own start (joining processes need its --epoch).
    epoch = 0.0 if machine.time_scale == 1.0 else time.time()
    if mission_start is None:  # rounded to the ms: it is printed for people to copy
        mission_start = round((time.time() - epoch + MISSION_LEAD) * machine.time_scale, 3)
    check_time("--mission-start", mission_start)
    children: dict[str, subprocess.Popen[bytes]] = {}
    with contextlib.ExitStack() as stack:
        if machine.router_listen:
            stack.enter_context(zenoh.open(make_config(mode="router", listen=[machine.router_listen])))
        common = ["--connect", machine.endpoint, "--time-scale", str(machine.time_scale), "--epoch", repr(epoch),
                  "--mission-start", repr(mission_start)]
        log_level = ["--log-level", logging.getLevelName(logging.getLogger().level)]
        if config_path is not None:
            common += ["--config", str(config_path)]
        names = list(machine.services) + (["dashboard"] if machine.dashboard else [])
        for name in names:
            extra = (["--host", machine.dashboard_host, "--port", str(machine.dashboard_port)]
                     if name == "dashboard" else [])
            cmd = [sys.executable, "-m", "uwbquad.app.cli", *log_level, "run", name, *common, *extra]
            children[name] = subprocess.Popen(cmd, env=dict(os.environ, PYTHONUNBUFFERED="1"))
        where = f"router on {machine.router_listen}" if machine.router_listen else f"router at {machine.endpoint}"
        print(f"uwbquad up ({machine.name}): {where}; running {', '.join(names) or 'nothing else'}; "
              f"vehicle {cfg.vehicle} under {cfg.root}/")
        if machine.dashboard:
            host = "127.0.0.1" if machine.dashboard_host == "0.0.0.0" else machine.dashboard_host
            print(f"dashboard: http://{host}:{machine.dashboard_port}/")
        joining = f"--mission-start {mission_start!r}" + (f" --epoch {epoch!r}" if epoch else "")
        print(f"the mission starts at bus time {mission_start!r} s: processes that join it need {joining}")
        print("Ctrl-C stops everything", flush=True)
        code = 0
        while not stop.wait(0.2):
            dead = {n: p.returncode for n, p in children.items() if p.poll() is not None}
            if dead:
                log.error("service(s) exited: %s; stopping the stack", dead)
                code = 1
                break
        _terminate(children)
    print("uwbquad up: stopped", flush=True)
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
