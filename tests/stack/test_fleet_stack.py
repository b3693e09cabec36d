"""`uwbquad up --vehicles 2` over real zenoh with a real router: one process per service hosts both
vehicles, each vehicle flies to its own setpoint, and a killed service comes back with every
vehicle where it was."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.stack.conftest import Probe, horizontal_error, probe_on, unique_config
from tests.waiting import wait_for
from uwbquad.common.config import StackConfig, grid_fleet
from uwbquad.flight.inprocess import free_tcp_port
from uwbquad.services.graph import SERVICE_NAMES

pytestmark = pytest.mark.slow
TIME_SCALE = 4.0


def _children(pid: int) -> dict[int, list[str]]:
    """pid -> command line of the processes `pid` started (Linux /proc)."""
    out = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        for child in (task / "children").read_text().split():
            with contextlib.suppress(FileNotFoundError):
                out[int(child)] = Path(f"/proc/{child}/cmdline").read_bytes().decode().split("\0")
    return out


@dataclass
class Up:
    proc: subprocess.Popen[str]
    lines: list[str]
    fleet: tuple[StackConfig, ...]
    probes: list[Probe]

    def has(self, text: str) -> bool:
        return any(text in line for line in list(self.lines))

    def nodes(self) -> dict[int, list[str]]:
        return {pid: c for pid, c in _children(self.proc.pid).items() if "run" in c}

    def hovering(self, hold: float = 0.0) -> None:
        """Every vehicle within 0.15 m of its setpoint (and staying there `hold` s of bus time)."""
        for probe, vcfg in zip(self.probes, self.fleet, strict=True):
            ref = vcfg.controller.reference[:2]
            since: list[float] = []

            def settled(probe: Probe = probe, ref: tuple[float, ...] = ref, since: list[float] = since) -> bool:
                t = probe.truth
                if t is None or horizontal_error(probe, ref) >= 0.15:
                    since.clear()
                    return False
                since[:] = since or [t.stamp]
                return t.stamp - since[0] >= hold

            wait_for(settled, 120, f"{vcfg.vehicle} to reach {ref} within 0.15 m for {hold:g} s")


@contextlib.contextmanager
def up_two(tmp_path: Path) -> Iterator[Up]:
    cfg = unique_config()
    config_file = tmp_path / "stack.json"
    config_file.write_text(json.dumps({"root": cfg.root, "uwb": {"occlusion_schedule": []}}))
    fleet = grid_fleet(cfg, 2).fleet()
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    proc = subprocess.Popen([sys.executable, "-m", "uwbquad.app.cli", "--log-level", "WARNING", "up", "--vehicles", "2",
                             "--config", str(config_file), "--listen", endpoint, "--port", str(free_tcp_port()),
                             "--time-scale", str(TIME_SCALE)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    assert proc.stdout is not None
    threading.Thread(target=lambda: lines.extend(iter(proc.stdout.readline, "")), daemon=True).start()  # type: ignore[union-attr]
    try:
        wait_for(lambda: any("Ctrl-C stops everything" in x for x in list(lines)) or proc.poll() is not None, 120,
                 "up's banner")
        assert proc.poll() is None, "".join(lines)
        epoch = float(next(x for x in lines if "--epoch" in x).split("--epoch ")[1])
        with (probe_on(endpoint, fleet[0], TIME_SCALE, epoch) as p0,
              probe_on(endpoint, fleet[1], TIME_SCALE, epoch) as p1):
            yield Up(proc, lines, fleet, [p0, p1])
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 130
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_up_with_two_vehicles_flies_both_to_their_setpoints_with_one_process_per_service(tmp_path: Path) -> None:
    with up_two(tmp_path) as up:
        assert up.fleet[0].controller.reference != up.fleet[1].controller.reference
        assert up.has("2 vehicles (uav0 to uav1)")
        up.hovering()
        for probe in up.probes:
            wait_for(lambda probe=probe: set(SERVICE_NAMES) <= set(probe.health), 15,
                     "health from every service of each vehicle")
        commands = list(up.nodes().values())
        services = sorted(c[c.index("run") + 1] for c in commands)
        assert services == sorted([*SERVICE_NAMES, "dashboard"]), commands  # 4 service processes, not 8
        assert all("--vehicles" in c and c[c.index("--vehicles") + 1] == "2" for c in commands)


def test_a_killed_fleet_plant_comes_back_with_every_vehicle_where_it_was(tmp_path: Path) -> None:
    with up_two(tmp_path) as up:
        up.hovering(hold=5.0)  # past the approach's overshoot: hovering
        before = [p.truth for p in up.probes]
        victim = next(pid for pid, c in up.nodes().items() if c[c.index("run") + 1] == "plant")
        os.kill(victim, signal.SIGKILL)
        worst = 0.0

        def back() -> bool:
            nonlocal worst
            for probe, vcfg in zip(up.probes, up.fleet, strict=True):
                worst = max(worst, horizontal_error(probe, vcfg.controller.reference[:2]))
            return all(p.truth is not None and b is not None and p.truth.boot != b.boot
                       for p, b in zip(up.probes, before, strict=True))

        wait_for(back, 30, "truth from the restarted plant for both vehicles", poll=0.01)
        wait_for(lambda: up.has("plant restarted") and up.has("resuming from the last truth"), 5,
                 "up to say it restarted the plant from the last truth")
        settle = time.monotonic() + 3.0
        while time.monotonic() < settle:
            back()
            time.sleep(0.01)
        # Each vehicle continued from its own last truth: near its setpoint, not back at its start.
        assert worst < 0.5, "".join(up.lines)
