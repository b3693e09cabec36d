"""bench faults without a stack: the fault names --only takes, and the table's rows."""

from __future__ import annotations

import pytest

from uwbquad.app.cli import main
from uwbquad.bench.faults import FAULTS, FaultResult, parse_only, report
from uwbquad.common.errors import ConfigError


def test_only_takes_fault_names_in_the_benchmarks_order_and_refuses_a_stranger() -> None:
    assert parse_only(None) == list(FAULTS)
    assert parse_only("forged-cmd, kill-plant") == ["kill-plant", "forged-cmd"]
    with pytest.raises(ConfigError, match="unknown fault kill-router"):
        parse_only("kill-plant,kill-router")


def test_an_unknown_fault_is_one_line_before_anything_starts(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "faults", "--only", "kill-everything"]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and "unknown fault kill-everything" in err


def test_the_table_gives_each_fault_its_verdict_and_the_goals_it_missed() -> None:
    ok = FaultResult("kill-plant", "truth", 1.2, 0.14, {"resumes within 2 s": True, "stays within 0.5 m": True})
    late = FaultResult("kill-dashboard", "page", None, 0.2, {"resumes within 2 s": False, "stays within 0.5 m": True},
                       {"bench: health/publisher_expired": 1})
    text = report([ok, late])
    rows = text.splitlines()
    assert rows[2].split() == ["kill-plant", "truth", "1.20", "0.140", "PASS", "-"]
    assert rows[3].split()[:5] == ["kill-dashboard", "page", "never", "0.200", "FAIL"]
    assert rows[3].endswith("resumes within 2 s")
    assert "kill-dashboard: refusals bench: health/publisher_expired +1" in text
    assert "1 of 2 faults met their goals" in text
