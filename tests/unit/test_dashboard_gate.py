"""The dashboard on an address other machines reach is behind its token: a real HTTP client and a
real websocket client get 401 without it, and the page and viser's websocket with it."""

from __future__ import annotations

import http.client
from collections.abc import Iterator
from dataclasses import replace

import pytest
import viser
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect
from websockets.typing import Subprotocol

from uwbquad.app.cli import main
from uwbquad.common.bus.sim_bus import SimLoop
from uwbquad.common.config import StackConfig
from uwbquad.common.errors import ConfigError
from uwbquad.common.keys import Keys
from uwbquad.dashboard.gate import TOKEN_COOKIE, check_token, new_token
from uwbquad.dashboard.node import GatedDashboard, build_dashboard

TOKEN = "s3cret-token-for-the-test"
VISER = [Subprotocol(f"viser-v{viser.__version__}")]  # the subprotocol viser's page offers


@pytest.fixture
def gated() -> Iterator[GatedDashboard]:
    cfg = StackConfig()
    cfg = replace(cfg, uwb=replace(cfg.uwb, occlusion_schedule=()))
    bus = SimLoop(cfg.seed).bus("dashboard", Keys(cfg.root, cfg.vehicle), bus_cfg=cfg.bus)
    dash = build_dashboard(bus, cfg, "0.0.0.0", 0, allow_remote=True, token=TOKEN)
    assert isinstance(dash, GatedDashboard)
    with dash:
        yield dash


def get(port: int, path: str, headers: dict[str, str] | None = None) -> http.client.HTTPResponse:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    conn.request("GET", path, headers=headers or {})
    response = conn.getresponse()
    response.read()
    conn.close()
    return response


def test_without_the_token_the_page_is_401_and_the_websocket_is_refused(gated: GatedDashboard) -> None:
    assert get(gated.port, "/").status == 401
    assert get(gated.port, "/?token=wrong-token-of-enough-length").status == 401
    assert get(gated.port, "/", {"Cookie": f"{TOKEN_COOKIE}=wrong"}).status == 401
    with pytest.raises(InvalidStatus) as refused:
        connect(f"ws://127.0.0.1:{gated.port}/", subprotocols=VISER, open_timeout=30)
    assert refused.value.response.status_code == 401
    assert gated.gate.refused == 4


def test_with_the_token_the_page_is_served_and_the_websocket_reaches_viser(gated: GatedDashboard) -> None:
    first = get(gated.port, f"/?token={TOKEN}")
    assert first.status == 303 and first.getheader("Location") == "/"
    cookie = first.getheader("Set-Cookie") or ""
    assert cookie.startswith(f"{TOKEN_COOKIE}={TOKEN};") and "HttpOnly" in cookie
    page = get(gated.port, "/", {"Cookie": cookie.partition(";")[0]})
    assert page.status == 200 and "html" in (page.getheader("Content-Type") or "")
    with connect(f"ws://127.0.0.1:{gated.port}/", subprotocols=VISER,
                 additional_headers={"Cookie": cookie.partition(";")[0]}, open_timeout=30) as ws:
        assert ws.subprotocol == VISER[0]
        assert ws.recv(timeout=30)  # viser's first message to a new client
    with connect(f"ws://127.0.0.1:{gated.port}/?token={TOKEN}", subprotocols=VISER,
                 open_timeout=30) as ws:
        assert ws.recv(timeout=30)
    assert gated.gate.refused == 0
    assert gated.url.endswith(f"/?token={TOKEN}")


def test_closing_the_gate_ends_its_connections_and_closes_its_loop_after_its_thread(gated: GatedDashboard) -> None:
    with connect(f"ws://127.0.0.1:{gated.port}/?token={TOKEN}", subprotocols=VISER, open_timeout=30) as ws:
        assert ws.recv(timeout=30)
        gated.gate.close()
        with pytest.raises(ConnectionClosed):
            while True:
                ws.recv(timeout=30)  # what viser sent before, then the close
    assert gated.gate._loop.is_closed() and not gated.gate._thread.is_alive()
    gated.gate.close()  # again: nothing to do


def test_an_address_other_machines_reach_needs_a_token_and_a_short_one_is_refused() -> None:
    cfg = StackConfig()
    bus = SimLoop(cfg.seed).bus("dashboard", Keys(cfg.root, cfg.vehicle), bus_cfg=cfg.bus)
    with pytest.raises(ConfigError, match="needs a token"):
        build_dashboard(bus, cfg, "0.0.0.0", 0, allow_remote=True)
    with pytest.raises(ConfigError, match="--token must be at least 16"):
        build_dashboard(bus, cfg, "0.0.0.0", 0, allow_remote=True, token="short")
    assert len(new_token()) >= 16


def test_a_short_token_on_the_command_line_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["dashboard", "--host", "0.0.0.0", "--allow-remote", "--token", "abc",
                 "--connect", "tcp/127.0.0.1:9"]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and "--token must be at least 16" in err


@pytest.mark.parametrize("bad", ["token;with-semicolon", 'token"with-quote-', "token+with-plus-", "token%20escaped-",
                                 "token&with=amp-x", "token#fragment-x", "token with space", "token-non-ascii-é"])
def test_a_token_a_url_or_cookie_would_change_is_refused_naming_the_rule(bad: str) -> None:
    with pytest.raises(ConfigError, match=r"each one of \[A-Za-z0-9\._~-\]") as refused:
        check_token(bad)
    assert bad not in str(refused.value)  # a secret stays out of the message


def test_every_allowed_character_logs_in_through_the_printed_address_and_the_cookie() -> None:
    token = "AZaz09._~-" + new_token()
    cfg = StackConfig()
    bus = SimLoop(cfg.seed).bus("dashboard", Keys(cfg.root, cfg.vehicle), bus_cfg=cfg.bus)
    dash = build_dashboard(bus, cfg, "0.0.0.0", 0, allow_remote=True, token=token)
    assert isinstance(dash, GatedDashboard)
    with dash:
        first = get(dash.port, dash.url.partition(f":{dash.port}")[2])  # the path and query uwbquad prints
        assert first.status == 303
        page = get(dash.port, "/", {"Cookie": (first.getheader("Set-Cookie") or "").partition(";")[0]})
        assert page.status == 200 and dash.gate.refused == 0
    assert all(check_token(new_token()) for _ in range(200))


@pytest.mark.parametrize("command", [["up"], ["dashboard"], ["run", "dashboard"]])
def test_the_allow_remote_help_says_the_dashboard_serves_behind_its_token(
        command: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main([*command, "--help"])
    text = capsys.readouterr().out
    # The option's entry: from its line to the next option's.
    entry = text[text.index("\n  --allow-remote"):]
    allow_remote = " ".join(entry[:entry.index("\n  -", 1)].split())
    assert "token gate" in allow_remote and "no login" not in allow_remote, allow_remote
