"""Running `uwbquad` in process from a test: its exit code and what it printed."""

from __future__ import annotations

from typing import NamedTuple

import pytest

from uwbquad.app.cli import main


class CliRun(NamedTuple):
    code: int
    out: str
    err: str


def run_cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> CliRun:
    """Exit code, stdout and stderr of `uwbquad argv`, whether it returns or argparse exits."""
    try:
        code = main(argv)
    except SystemExit as exc:
        code = int(exc.code or 0)
    out, err = capsys.readouterr()
    return CliRun(code, out, err)
