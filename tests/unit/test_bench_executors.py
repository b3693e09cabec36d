"""The benchmarks' executors refuse what cannot run in one line before anything flies: --executor dask
without dask.distributed installed, a scheduler address that is not one, one nobody answers at (within
a bounded timeout), something that is not a scheduler, and --scheduler mixed with the local pool's
settings; a worker whose versions differ is named with what differs."""

from __future__ import annotations

import socket
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from uwbquad.app.cli import main
from uwbquad.bench import executors
from uwbquad.bench.executors import LocalPool, environment, environment_mismatches, open_executor
from uwbquad.common.errors import ConfigError

_SMALL = ["--seeds", "2", "--seconds", "1"]


def _one_line_error(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "Traceback" not in err[0]
    return err[0]


def test_without_dask_installed_the_dask_executor_says_how_to_install_it(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setitem(sys.modules, "distributed", None)  # `import distributed` now raises ImportError
    assert main(["bench", "paper", *_SMALL, "--executor", "dask", "--out", str(tmp_path)]) == 2
    assert "pip install 'uwbquad[cluster]'" in _one_line_error(capsys)


@pytest.mark.parametrize("address", ["localhost", "tcp://host", "tcp://host:99999", "http://host:8786"])
def test_a_scheduler_address_that_is_not_one_is_refused_naming_it(
        address: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "nlos", *_SMALL, "--scheduler", address, "--out", str(tmp_path)]) == 2
    line = _one_line_error(capsys)
    assert repr(address) in line and "tcp://HOST:PORT" in line


@pytest.mark.parametrize("extra, says", [(["--executor", "local"], "--executor dask"),
                                         (["--jobs", "2"], "--nworkers")])
def test_a_scheduler_with_the_local_pools_settings_is_refused(
        extra: list[str], says: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "sigma", *_SMALL, "--scheduler", "tcp://127.0.0.1:8786", *extra,
                 "--out", str(tmp_path)]) == 2
    assert says in _one_line_error(capsys)


def test_the_local_executor_is_the_process_pool_of_jobs_processes() -> None:
    with open_executor(None, None, 3) as ex:
        assert isinstance(ex, LocalPool) and ex.workers == 3 and ex.where == "local process pool"
    with pytest.raises(ConfigError, match="jobs must be >= 1"):
        LocalPool(0)


def test_an_unreachable_scheduler_is_one_line_naming_it(monkeypatch: pytest.MonkeyPatch, free_port: int,
                                                        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("distributed")
    monkeypatch.setattr(executors, "CONNECT_TIMEOUT", 1.0)
    address = f"tcp://127.0.0.1:{free_port}"  # nothing listens there
    assert main(["bench", "paper", *_SMALL, "--scheduler", address, "--out", str(tmp_path)]) == 2
    line = _one_line_error(capsys)
    assert f"cannot reach a Dask scheduler at {address} within 1 s" in line


@pytest.fixture
def not_a_scheduler() -> Iterator[str]:
    """tcp://127.0.0.1:PORT of a server that answers every connection with an HTTP error and hangs up."""
    server = socket.create_server(("127.0.0.1", 0))
    stop = threading.Event()

    def serve() -> None:
        server.settimeout(0.1)
        while not stop.is_set():
            try:
                conn, _ = server.accept()
            except TimeoutError:
                continue
            with conn:
                conn.sendall(b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n")
    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        yield f"tcp://127.0.0.1:{server.getsockname()[1]}"
    finally:
        stop.set()
        thread.join(timeout=5)
        server.close()


def test_something_that_is_not_a_scheduler_is_one_line_naming_it(
        monkeypatch: pytest.MonkeyPatch, not_a_scheduler: str, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("distributed")
    monkeypatch.setattr(executors, "CONNECT_TIMEOUT", 1.0)
    assert main(["bench", "nlos", *_SMALL, "--scheduler", not_a_scheduler, "--out", str(tmp_path)]) == 2
    assert f"what answers at {not_a_scheduler} is not a Dask scheduler" in _one_line_error(capsys)


def test_a_worker_with_other_versions_or_sources_is_named_with_what_differs() -> None:
    here = environment()
    assert set(here) >= {"python", "uwbquad", "uwbquad sources", "numpy"}
    assert len(here["uwbquad sources"]) == 16
    other = dict(here, numpy="1.0.0", **{"uwbquad sources": "0" * 16})
    problems = environment_mismatches(here, {"tcp://a:1": dict(here), "tcp://b:2": other,
                                             "tcp://c:3": ModuleNotFoundError("No module named 'uwbquad'")})
    assert len(problems) == 2
    assert problems[0].startswith("worker tcp://b:2 has ")
    assert f"numpy 1.0.0 (here {here['numpy']})" in problems[0] and "uwbquad sources 0000" in problems[0]
    assert problems[1] == "worker tcp://c:3 cannot load uwbquad: No module named 'uwbquad'"
