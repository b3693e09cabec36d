"""`uwbquad bench faults` on real zenoh, short: one kill and one forged message through the CLI, a
forged fleet bundle, and the router restart the issue's reproductions left out. The goals' times are
the benchmark's to print (no timed assertions here): these check that each fault is flown, measured
and refused."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from uwbquad.bench.faults import DEVIATION_GOAL, run_faults

pytestmark = pytest.mark.slow


def test_bench_faults_flies_a_kill_and_a_forged_seq_and_prints_the_table(tmp_path: Path) -> None:
    out = tmp_path / "faults.json"
    done = subprocess.run([sys.executable, "-m", "uwbquad.app.cli", "--log-level", "ERROR", "bench", "faults",
                           "--only", "forged-seq-cmd,kill-controller", "--json", str(out)],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert lines[0].split()[:4] == ["fault", "topic", "gap", "s"]
    rows = {line.split()[0]: line.split() for line in lines[2:4]}
    assert set(rows) == {"kill-controller", "forged-seq-cmd"}  # in FAULTS order, kills first
    assert lines[2].startswith("kill-controller")
    for row in rows.values():
        assert row[1] == "cmd" and row[4] in ("PASS", "FAIL")
        float(row[2]), float(row[3])  # the gap and the worst deviation were measured
    results = {r["fault"]: r for r in json.loads(out.read_text())}
    assert results["kill-controller"]["gap"] is not None  # the restarted controller's commands came
    # One message with the controller's boot and seq 2^64-1: refused by each of its subscribers,
    # which go on taking the real commands (the topic never went silent for good).
    forged = results["forged-seq-cmd"]
    assert {"plant: cmd/seq_jump", "estimator: cmd/seq_jump", "bench: cmd/seq_jump"} <= set(forged["refusals"])
    assert forged["gap"] is not None and forged["worst"] < DEVIATION_GOAL
    assert "forged-seq-cmd: refusals" in done.stdout and "faults met their goals" in lines[-1]


def test_the_loop_comes_back_by_itself_after_its_router_is_killed_and_restarted() -> None:
    (result,) = run_faults(["router-restart"])
    assert result.fault == "router-restart" and result.gap is not None  # cmd flowed again, no hand action
    assert result.worst < DEVIATION_GOAL


def test_a_forged_fleet_bundle_is_refused_and_counted_by_each_subscriber_of_the_commands() -> None:
    """Garbage on the commands' bundle key, then a bundle of u = 1e9 for the vehicle among hundreds of
    entries for vehicles nobody flies: each subscriber counts the garbage, clips the command as it
    clips one on the vehicle's own key, and the commands go on."""
    (result,) = run_faults(["forged-bundle"])
    assert {"plant: bundle/garbage", "estimator: bundle/garbage", "plant: cmd/clipped",
            "estimator: cmd/clipped"} <= set(result.refusals), result.refusals
    assert result.gap is not None and result.worst < DEVIATION_GOAL
