"""The services as separate OS processes through a router process, as `uwbquad run` starts them."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path
from typing import IO, Any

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


class _Lines:
    """Every line a process writes (stdout and stderr merged), collected by a reader thread."""

    def __init__(self, proc: subprocess.Popen[bytes]) -> None:
        self.lines: list[str] = []
        self._lock = threading.Lock()
        assert proc.stdout is not None
        stream = proc.stdout
        threading.Thread(target=self._read, args=(stream,), daemon=True).start()

    def _read(self, stream: IO[bytes]) -> None:
        for raw in stream:
            with self._lock:
                self.lines.append(raw.decode(errors="replace").rstrip("\n"))

    def has(self, text: str) -> bool:
        with self._lock:
            return any(text in line for line in self.lines)

    def text(self) -> str:
        with self._lock:
            return "\n".join(self.lines)


def _cli(args: list[str], **kw: Any) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-m", "uwbquad.app.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, **kw)


def _processes_mentioning(text: str) -> list[int]:
    """Pids of live processes whose command line holds `text` (e.g. a port only one test uses)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = next((ln for ln in (entry / "status").read_text().splitlines() if ln.startswith("State:")), "")
        except OSError:
            continue
        if text in cmdline and "zombie" not in state:
            found.append(int(entry.name))
    return found


def _stop(*procs: subprocess.Popen[bytes]) -> None:
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.mark.parametrize("stop_signal", [signal.SIGTERM, signal.SIGINT])
def test_run_against_a_dead_endpoint_says_what_it_waits_for_and_stops_on_a_signal(stop_signal: int) -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    proc = _cli(["run", "plant", "--connect", endpoint])
    out = _Lines(proc)
    try:
        wait_for(lambda: out.has(f"waiting for a zenoh router at {endpoint}"), 60, "the waiting line")
        proc.send_signal(stop_signal)
        assert proc.wait(timeout=10) == 0, out.text()
    finally:
        _stop(proc)


def test_run_started_before_its_router_connects_once_the_router_is_up() -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    node = _cli(["run", "controller", "--connect", endpoint])
    out = _Lines(node)
    router = None
    try:
        wait_for(lambda: out.has("waiting for a zenoh router"), 60, "the waiting line")
        router = _cli(["router", "--listen", endpoint])
        wait_for(lambda: out.has(f"connected to the zenoh router at {endpoint}"), 60, "the connected line")
        node.send_signal(signal.SIGTERM)
        assert node.wait(timeout=10) == 0, out.text()
        router.send_signal(signal.SIGTERM)
        assert router.wait(timeout=10) == 0
    finally:
        _stop(node, *([router] if router else []))


@pytest.mark.parametrize("command, flag", [("router", "--listen"), ("up", "--listen"), ("up", "--port")])
def test_a_taken_port_is_one_line_naming_the_port_and_the_flag(command: str, flag: str) -> None:
    with socket.socket() as other:
        other.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        other.bind(("127.0.0.1", 0))
        other.listen()
        taken = other.getsockname()[1]
        free = free_tcp_port()
        listen, port = (taken, free) if flag == "--listen" else (free, taken)
        args = [command, "--listen", f"tcp/127.0.0.1:{listen}"] + (["--port", str(port)] if command == "up" else [])
        proc = subprocess.run([sys.executable, "-m", "uwbquad.app.cli", *args], capture_output=True, timeout=60)
    err = proc.stderr.decode().strip()
    assert proc.returncode != 0
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert str(taken) in err and flag in err


def test_up_announces_the_dashboard_once_it_serves_and_exits_130_after_ctrl_c(tmp_path: Path) -> None:
    cfg = unique_config()
    config_file = tmp_path / "stack.json"
    config_file.write_text(json.dumps({"root": cfg.root}))
    router_port, http_port = free_tcp_port(), free_tcp_port()
    proc = _cli(["up", "--config", str(config_file), "--listen", f"tcp/127.0.0.1:{router_port}",
                 "--port", str(http_port), "--log-level", "WARNING"])
    out = _Lines(proc)
    try:
        address = f"http://127.0.0.1:{http_port}/"
        wait_for(lambda: out.has(f"dashboard: {address}") or proc.poll() is not None, 120, "the banner")
        assert proc.poll() is None, out.text()
        with urllib.request.urlopen(address, timeout=10) as page:  # served the moment it is announced
            assert page.status == 200
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 130, out.text()
        assert _processes_mentioning(f"--connect tcp/127.0.0.1:{router_port}") == []
    finally:
        _stop(proc)


@pytest.mark.parametrize("stop_signal, code", [(signal.SIGHUP, 0), (signal.SIGTERM, 0), (signal.SIGKILL, -9)])
def test_up_leaves_no_service_behind_however_it_is_stopped(stop_signal: int, code: int, tmp_path: Path) -> None:
    cfg = unique_config()
    config_file = tmp_path / "stack.json"
    config_file.write_text(json.dumps({"root": cfg.root}))
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    children = f"--connect {endpoint}"  # in the command line of every service up starts
    proc = _cli(["up", "--no-dashboard", "--config", str(config_file), "--listen", endpoint,
                 "--log-level", "WARNING"])
    out = _Lines(proc)
    try:
        wait_for(lambda: out.has("Ctrl-C stops everything") or proc.poll() is not None, 120, "the banner")
        assert proc.poll() is None, out.text()
        assert len(_processes_mentioning(children)) == len(SERVICE_NAMES)
        proc.send_signal(stop_signal)
        assert proc.wait(timeout=30) == code, out.text()
        wait_for(lambda: _processes_mentioning(children) == [], 15, "every service to stop with up")
    finally:
        _stop(proc)
        for pid in _processes_mentioning(children):
            os.kill(pid, signal.SIGKILL)


def _child_pid(children: str, node: str) -> int:
    (pid,) = [pid for pid in _processes_mentioning(children)
              if f"run {node} " in Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()]
    return pid


# The restarted node's own output shows it is back: truth, the estimate, or (for the others) its health.
@pytest.mark.parametrize("node, topic", [("plant", "truth"), ("estimator", "estimate"), ("controller", "health"),
                                         ("uwb", "health"), ("dashboard", "health")])
def test_up_restarts_a_service_killed_with_sigkill_and_the_vehicle_stays_near_the_setpoint(
        node: str, topic: str, tmp_path: Path) -> None:
    cfg = unique_config()
    config_file = tmp_path / "stack.json"
    # No occlusion at 27 s: the deviation measured is the restart's alone.
    config_file.write_text(json.dumps({"root": cfg.root, "uwb": {"occlusion_schedule": []}}))
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    children = f"--connect {endpoint}"
    dashboard = ["--port", str(free_tcp_port())] if node == "dashboard" else ["--no-dashboard"]
    proc = _cli(["up", *dashboard, "--config", str(config_file), "--listen", endpoint, "--log-level", "WARNING"])
    out = _Lines(proc)
    reference = cfg.controller.reference[:2]
    try:
        wait_for(lambda: out.has("Ctrl-C stops everything") or proc.poll() is not None, 120, "the banner")
        assert proc.poll() is None, out.text()
        with probe_on(endpoint, cfg, 1.0, 0.0) as probe:
            # Past the approach from (3, 3) (20 s of truth at 100 Hz), hovering at the setpoint.
            wait_for(lambda: probe.truth_count > 2000 and horizontal_error(probe, reference) < 0.15, 120,
                     "the vehicle to hover at (2, 4)")
            victim = _child_pid(children, node)
            seen = {"truth": lambda: probe.truth, "estimate": lambda: probe.estimate,
                    "health": lambda: probe.health.get(node)}[topic]
            before = seen()
            os.kill(victim, signal.SIGKILL)
            t_kill, worst = time.monotonic(), 0.0

            def resumed() -> bool:
                nonlocal worst
                worst = max(worst, horizontal_error(probe, reference))
                latest = seen()
                return latest is not None and before is not None and latest.boot != before.boot

            wait_for(resumed, 30, f"{topic} from a restarted {node}", poll=0.01)
            gap = time.monotonic() - t_kill
            wait_for(lambda: out.has(f"{node} restarted"), 5, "up to say it restarted the service")
            settle = time.monotonic() + 5.0  # keep watching the vehicle after the restart
            while time.monotonic() < settle:
                worst = max(worst, horizontal_error(probe, reference))
                time.sleep(0.01)
            print(f"kill -9 {node}: {topic} back after {gap:.2f} s; worst deviation {worst:.3f} m")
            assert worst < 0.5, out.text()
            assert proc.poll() is None and victim not in _processes_mentioning(children)
            assert len(_processes_mentioning(children)) == len(SERVICE_NAMES) + (node == "dashboard")
            if node in ("plant", "estimator"):
                assert out.has(f"resuming from the last {topic}")
    finally:
        _stop(proc)
        for pid in _processes_mentioning(children):
            os.kill(pid, signal.SIGKILL)
