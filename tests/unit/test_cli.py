"""The command line as a new user meets it: mistakes are one line and exit code 2, every option says
what it does and what it defaults to, outputs are checked before anything flies."""

from __future__ import annotations

import argparse
import socket
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.cli import run_cli
from uwbquad.app import cli
from uwbquad.app.cli import build_parser, main
from uwbquad.app.endpoints import check_endpoint, host_port
from uwbquad.app.launcher import served_url
from uwbquad.common.bus.sim_bus import SimLoop
from uwbquad.common.config import StackConfig
from uwbquad.common.errors import ConfigError
from uwbquad.common.keys import Keys
from uwbquad.flight.nodes import build_node
from uwbquad.services.plant.service import PlantService

pytestmark = pytest.mark.usefixtures("keep_signal_handlers")




def _walk(parser: argparse.ArgumentParser, path: str = "uwbquad") -> Iterator[tuple[str, argparse.ArgumentParser]]:
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _walk(sub, f"{path} {name}")


@pytest.mark.parametrize("argv", [
    ["sim", "--seconds", "inf"],
    ["sim", "--seconds", "nan"],
    ["sim", "--seconds", "-1"],
    ["sim", "--estimator", "ukf"],
    ["run", "rover"],
    ["run", "plant", "--connect", "tcp/x:notaport"],
    ["run", "plant", "--connect", "tcp/127.0.0.1"],
    ["run", "plant", "--connect", "127.0.0.1:7447"],
    ["dashboard", "--connect", "tpc/127.0.0.1:7447"],
    ["run", "plant", "--time-scale", "4"],
    ["run", "plant", "--cfg", "nonsense"],
    ["run", "plant", "--zenoh-config", "/nonexistent/zenoh.json5"],
    ["dashboard", "--port", "70000"],
    ["router", "--mode", "peer"],
    ["router", "--listen", "tcp/0.0.0.0:http"],
    ["up", "--mode", "client"],
    ["up", "--listen", "tcp/127.0.0.1:0"],
    ["bench", "paper", "--seeds", "1"],
    ["bench", "paper", "--seconds", "inf"],
    ["bench", "sigma", "--jobs", "0"],
    ["bench", "tables"],
    [],
])
def test_a_command_line_mistake_is_one_line_on_stderr_and_exit_code_2(
        argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run_cli(argv, capsys)
    assert code == 2
    assert len(err.strip().splitlines()) == 1, err
    assert "Traceback" not in err and ".rs:" not in err and err.startswith("uwbquad")


def test_version_names_the_installed_package(capsys: pytest.CaptureFixture[str]) -> None:
    from importlib.metadata import version

    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"uwbquad {version('uwbquad')}"


@pytest.mark.parametrize("argv", [["--log-level", "ERROR", "sim"], ["sim", "--log-level", "ERROR"],
                                  ["bench", "paper", "--log-level", "ERROR"]])
def test_log_level_is_taken_before_or_after_the_subcommand(argv: list[str]) -> None:
    assert build_parser().parse_args(argv).log_level == "ERROR"
    assert build_parser().parse_args([a for a in argv if a not in ("--log-level", "ERROR")]).log_level == "INFO"


def test_every_option_says_what_it_does_and_shows_its_default() -> None:
    for path, parser in _walk(build_parser()):
        for action in parser._actions:
            if not action.option_strings or action.help == argparse.SUPPRESS:
                continue
            assert action.help, f"{path} {action.option_strings[0]} has no help text"
            if action.default not in (None, False, [], argparse.SUPPRESS):
                shown = parser._get_formatter()._get_help_string(action)  # what --help prints for it
                assert shown and "default" in shown, f"{path} {action.option_strings[0]} hides its default"


def test_the_dashboard_port_has_one_name_on_every_command() -> None:
    for path, parser in _walk(build_parser()):
        flags = {f for a in parser._actions for f in a.option_strings}
        assert "--dashboard-port" not in flags and "--dashboard-host" not in flags, path
        if path in ("uwbquad up", "uwbquad run", "uwbquad dashboard"):
            assert {"--port", "--host"} <= flags, path


def test_up_takes_the_zenoh_flags_as_every_zenoh_command_does() -> None:
    zenoh_flags = {"--mode", "--connect", "--listen", "--zenoh-config", "--cfg"}
    for command in ("up", "run", "dashboard", "router"):
        parser = dict(_walk(build_parser()))[f"uwbquad {command}"]
        assert zenoh_flags <= {f for a in parser._actions for f in a.option_strings}, command


def test_sim_refuses_an_out_path_that_is_a_file_before_flying(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    import uwbquad.flight.sim as sim

    def no_flight(*args: object) -> None:
        raise AssertionError("flew before checking --out")

    monkeypatch.setattr(sim, "simulate", no_flight)
    blocker = tmp_path / "taken"
    blocker.write_text("")
    code, _, err = run_cli(["sim", "--out", str(blocker / "sub")], capsys)
    assert code == 2 and "--out" in err and str(blocker) in err and len(err.splitlines()) == 1


@pytest.mark.parametrize("bench", ["paper", "sigma"])
def test_bench_creates_and_checks_its_out_folder_before_flying(
        bench: str, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    import importlib

    module = importlib.import_module(f"uwbquad.bench.{bench}")
    seen: list[bool] = []

    def no_flights(seeds: int, *args: object, **kwargs: object) -> None:
        out = next(a for a in args if isinstance(a, Path))
        seen.append(out.is_dir())

    monkeypatch.setattr(module, f"run_{bench}", no_flights)
    monkeypatch.setattr(module, "report", lambda *args: "")
    out = tmp_path / "new" / "results"
    assert run_cli(["bench", bench, "--out", str(out)], capsys)[0] == 0
    assert seen == [True]  # the folder exists before the first flight
    (tmp_path / "file").write_text("")
    code, _, err = run_cli(["bench", bench, "--out", str(tmp_path / "file")], capsys)
    assert code == 2 and "is a file" in err and seen == [True]


def test_bench_perf_refuses_a_json_path_it_cannot_write(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run_cli(["bench", "perf", "--json", str(tmp_path)], capsys)
    assert code == 2 and "is a folder" in err


@pytest.mark.parametrize("endpoint", ["tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tls/ground.lab:7447",
                                      "udp/10.0.0.1:7447#iface=eth0", "tcp/192.168.1.10:7447?prio=1-7",
                                      "unixsock-stream//tmp/zenoh.sock"])
def test_well_formed_endpoints_are_accepted(endpoint: str) -> None:
    assert check_endpoint(endpoint, "--connect") == endpoint


@pytest.mark.parametrize("endpoint", ["tcp/x:notaport", "tcp/127.0.0.1", "127.0.0.1:7447", "tcp/:7447",
                                      "tcp/127.0.0.1:0", "tcp/127.0.0.1:65536", "http/127.0.0.1:80", "tcp/"])
def test_malformed_endpoints_are_refused_naming_the_flag(endpoint: str) -> None:
    with pytest.raises(ConfigError, match="--connect"):
        check_endpoint(endpoint, "--connect")


def test_a_listening_endpoint_may_ask_for_any_free_port() -> None:
    assert check_endpoint("tcp/127.0.0.1:0", "--listen", listen=True)
    assert host_port("tcp/[::1]:7447") == ("::1", 7447)
    assert host_port("unixsock-stream//tmp/s") is None


def test_the_served_address_is_one_a_person_can_open() -> None:
    assert served_url("0.0.0.0", 8080) == "http://127.0.0.1:8080/"
    assert served_url("192.168.1.5", 8081) == "http://192.168.1.5:8081/"
    assert served_url("::1", 80) == "http://[::1]:80/"


def test_build_node_builds_a_service_and_refuses_an_unknown_node() -> None:
    cfg = StackConfig()
    bus = SimLoop(0).bus("plant", Keys(cfg.root, cfg.vehicle))
    with build_node("plant", bus, cfg) as plant:
        assert isinstance(plant, PlantService)
    with pytest.raises(ConfigError, match="unknown node 'rover'"):
        build_node("rover", bus, cfg)


def test_build_node_refuses_a_dashboard_port_another_server_holds() -> None:
    cfg = StackConfig()
    bus = SimLoop(0).bus("dashboard", Keys(cfg.root, cfg.vehicle))
    with socket.socket() as other:
        other.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        other.bind(("127.0.0.1", 0))
        other.listen()
        port = other.getsockname()[1]
        with pytest.raises(ConfigError, match=rf"dashboard port {port} .*taken.*--port"):
            build_node("dashboard", bus, cfg, port=port)


def test_a_node_given_no_endpoint_reaches_the_router_on_this_machine() -> None:
    from uwbquad.app.endpoints import endpoints_of

    conf = cli._zenoh_conf(build_parser().parse_args(["run", "plant"]))
    assert endpoints_of(conf, "connect/endpoints") == [cli.DEFAULT_ROUTER]
    given = cli._zenoh_conf(build_parser().parse_args(["run", "plant", "--connect", "tcp/10.0.0.2:7447"]))
    assert endpoints_of(given, "connect/endpoints") == ["tcp/10.0.0.2:7447"]
    peer = cli._zenoh_conf(build_parser().parse_args(["run", "plant", "--mode", "peer"]))
    assert endpoints_of(peer, "connect/endpoints") == []

def test_bench_perf_refuses_a_json_path_that_names_a_folder_to_be(tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run_cli(["bench", "perf", "--json", f"{tmp_path / 'new'}/"], capsys)
    assert code == 2 and "is a folder" in err and not (tmp_path / "new").exists()
