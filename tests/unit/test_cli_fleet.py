"""`--vehicles N` on the command line: a fleet that cannot fly is one line and exit code 2, before
anything starts; `sim --vehicles N` writes each vehicle's flight."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.cli import run_cli
from uwbquad.app.cli import main

pytestmark = pytest.mark.usefixtures("keep_signal_handlers")




@pytest.fixture
def listed(tmp_path: Path) -> Path:
    path = tmp_path / "fleet.json"
    path.write_text(json.dumps({"vehicles": [{"id": "a", "start": [1, 1, 1], "setpoint": [1.5, 1.5, 0]}]}))
    return path


@pytest.mark.parametrize("argv, words", [
    (["sim", "--vehicles", "101"], "--vehicles must be in [1, 100], got 101"),
    (["up", "--vehicles", "0"], "is not a whole number of 1 or more"),
    (["run", "plant", "--vehicles", "500"], "--vehicles must be in [1, 100], got 500"),
    (["record", "--vehicles", "2", "--vehicle", "uav9"], "--vehicle uav9: the configuration flies uav0, uav1"),
    (["sim", "--vehicles", "3", "--config", "LISTED"], "lists its own 1 vehicles; give one or the other"),
    (["bench", "fleet", "--steps", "1,x"], "--steps must be comma-separated whole numbers"),
    (["bench", "fleet", "--no-zenoh", "--sim-steps", "200"], "bench fleet steps must be in [1, 100], got 200"),
    (["bench", "fleet", "--steps", "1,,2"], "--steps must be comma-separated whole numbers, got '1,,2'"),
    (["bench", "fleet", "--steps", "1,2,"], "--steps must be comma-separated whole numbers"),
    (["bench", "fleet", "--steps", "5,2"], "--steps must list increasing vehicle counts, got '5,2'"),
    (["bench", "fleet", "--no-zenoh", "--sim-steps", "1,1"], "--sim-steps must list increasing vehicle counts"),
    (["sim", "--vehicles", "2", "--workers", "0"], "--workers: '0' is not a whole number of 1 or more"),
    (["sim", "--vehicles", "2", "--workers", "101"], "--workers must be in [1, 100], got 101"),
    (["sim", "--workers", "2"], "--workers 2: one vehicle flies in one process"),
    (["sim", "--vehicles", "2", "--workers", "2", "--record", "MCAP"], "a fleet recording needs --workers 1, got 2"),
    (["run", "plant", "--vehicles", "2", "--resume", "uav0:00", "--resume", "uav0:01", "--connect",
      "tcp/127.0.0.1:9"], "--resume names uav0 more than once"),
])
def test_a_fleet_that_cannot_fly_is_one_line_and_exit_code_2(argv: list[str], words: str, listed: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    files = {"LISTED": str(listed), "MCAP": str(listed.with_suffix(".mcap"))}
    code, _, err = run_cli([files.get(a, a) for a in argv], capsys)
    assert code == 2
    assert err.count("\n") == 1, err
    assert words in err


def test_sim_with_vehicles_writes_each_vehicles_flight(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["sim", "--vehicles", "2", "--seconds", "2", "--out", str(tmp_path)])
    assert code == 0
    out = capsys.readouterr().out
    for v in ("uav0", "uav1"):
        assert (tmp_path / v / "flight.csv").is_file()
        summary = json.loads((tmp_path / v / "summary.json").read_text())
        assert summary["config"]["vehicle"] == v
        assert v in out



def test_a_resume_for_a_vehicle_not_configured_is_one_line_before_waiting_for_a_router() -> None:
    # No router at tcp/127.0.0.1:9: a node that got past its checks would wait for one until killed,
    # hence a process of its own with a deadline.
    cmd = [sys.executable, "-m", "uwbquad.app.cli", "run", "plant", "--vehicles", "2", "--resume", "uav9:00",
           "--connect", "tcp/127.0.0.1:9"]
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    except subprocess.TimeoutExpired:
        pytest.fail("the plant waited for a router instead of refusing --resume uav9")
    assert done.returncode == 2 and done.stderr.count("\n") == 1, done.stderr
    assert "--resume names vehicles ['uav9'], not in the fleet (uav0, uav1)" in done.stderr
