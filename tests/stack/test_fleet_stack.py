"""`uwbquad up --vehicles 2` over real zenoh with a real router: one process per service hosts both
vehicles, and each vehicle flies to its own setpoint."""

from __future__ import annotations

import contextlib
import json
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from tests.stack.conftest import horizontal_error, probe_on, unique_config
from tests.waiting import wait_for
from uwbquad.common.config import grid_fleet
from uwbquad.flight.inprocess import free_tcp_port
from uwbquad.services.graph import SERVICE_NAMES

pytestmark = pytest.mark.slow
TIME_SCALE = 4.0


def _children(pid: int) -> list[list[str]]:
    """The command lines of the processes `pid` started (Linux /proc)."""
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        for child in (task / "children").read_text().split():
            with contextlib.suppress(FileNotFoundError):
                out.append(Path(f"/proc/{child}/cmdline").read_bytes().decode().split("\0"))
    return out


def test_up_with_two_vehicles_flies_both_to_their_setpoints_with_one_process_per_service(tmp_path: Path) -> None:
    cfg = unique_config()
    config_file = tmp_path / "stack.json"
    config_file.write_text(json.dumps({"root": cfg.root}))
    fleet = grid_fleet(cfg, 2).fleet()
    assert fleet[0].controller.reference != fleet[1].controller.reference
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    proc = subprocess.Popen([sys.executable, "-m", "uwbquad.app.cli", "--log-level", "WARNING", "up", "--vehicles", "2",
                             "--config", str(config_file), "--listen", endpoint, "--port", str(free_tcp_port()),
                             "--time-scale", str(TIME_SCALE)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert proc.stdout is not None
        lines = iter(proc.stdout.readline, "")
        banner = next(line for line in lines if line.startswith("uwbquad up ("))
        assert "2 vehicles (uav0 to uav1)" in banner, banner
        epoch = float(next(line for line in lines if "--epoch" in line).split("--epoch ")[1])
        threading.Thread(target=lambda: all(True for _ in lines), daemon=True).start()  # keep the pipe drained
        with (probe_on(endpoint, fleet[0], TIME_SCALE, epoch) as p0,
              probe_on(endpoint, fleet[1], TIME_SCALE, epoch) as p1):
            for probe, vcfg in ((p0, fleet[0]), (p1, fleet[1])):
                ref = vcfg.controller.reference[:2]
                wait_for(lambda probe=probe, ref=ref: horizontal_error(probe, ref) < 0.15, 120,
                         f"{vcfg.vehicle} to reach {ref} within 0.15 m")
            for probe in (p0, p1):
                wait_for(lambda probe=probe: set(SERVICE_NAMES) <= set(probe.health), 15,
                         "health from every service of each vehicle")
        commands = [c for c in _children(proc.pid) if "run" in c]
        services = sorted(c[c.index("run") + 1] for c in commands)
        assert services == sorted([*SERVICE_NAMES, "dashboard"]), commands  # 4 service processes, not 8
        assert all("--vehicles" in c and c[c.index("--vehicles") + 1] == "2" for c in commands)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 130
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
