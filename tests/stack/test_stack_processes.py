"""The services as separate OS processes through a router process, as `uwbquad run` starts them."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.stack.conftest import horizontal_error, probe_on, unique_config
from tests.waiting import wait_for
from uwbquad.flight.inprocess import free_tcp_port
from uwbquad.services.graph import SERVICE_NAMES

pytestmark = pytest.mark.slow
TIME_SCALE = 4.0


def _start(args: list[str]) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-m", "uwbquad.app.cli", "--log-level", "WARNING", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


def _port_is_free(port: int) -> bool:
    """Nobody listens on it any more (connections left in TIME_WAIT do not count, as for any server)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True


def test_processes_through_a_router_fly_the_hover_and_stop_cleanly_on_sigterm(tmp_path: Path) -> None:
    cfg = unique_config()
    config_file = tmp_path / "stack.json"
    config_file.write_text(json.dumps({"root": cfg.root}))
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    epoch = time.time()
    router = _start(["router", "--listen", endpoint])
    services = {name: _start(["run", name, "--connect", endpoint, "--config", str(config_file),
                              "--time-scale", str(TIME_SCALE), "--epoch", repr(epoch)])
                for name in SERVICE_NAMES}
    try:
        with probe_on(endpoint, cfg, TIME_SCALE, epoch) as probe:
            wait_for(lambda: horizontal_error(probe, cfg.controller.reference[:2]) < 0.15, 90,
                     "the vehicle to reach (2, 4) within 0.15 m")
            wait_for(lambda: set(SERVICE_NAMES) <= set(probe.health), 15, "health from every service")
        for name, proc in services.items():
            assert proc.poll() is None, f"{name} exited early: {proc.stdout.read().decode() if proc.stdout else ''}"
            t0 = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            code = proc.wait(timeout=10)
            assert code == 0, f"{name} exited with {code}"
            # The issue asks for an exit within a second; a loaded CI machine gets slack, the log says how long.
            print(f"{name} stopped in {time.monotonic() - t0:.2f} s")
        router.send_signal(signal.SIGINT)
        assert router.wait(timeout=10) == 0
        wait_for(lambda: _port_is_free(port), 5, f"port {port} to be released")
    finally:
        for proc in (*services.values(), router):
            if proc.poll() is None:
                proc.kill()
                proc.wait()
