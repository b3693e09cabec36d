"""`uwbquad up`'s supervisor: a child that dies is restarted with a doubling delay; the others run on."""

from __future__ import annotations

import json
import subprocess
import sys
import threading

from tests.waiting import wait_for
from uwbquad.app import launcher
from uwbquad.app.stopping import StopRequest
from uwbquad.common.bus.zenoh_config import make_config


def test_a_child_that_keeps_dying_is_restarted_with_a_doubling_delay_and_the_others_run_on() -> None:
    commands = {"uwb": [sys.executable, "-c", "raise SystemExit(3)"],
                "plant": [sys.executable, "-c", "import time; time.sleep(60)"]}
    children = {name: subprocess.Popen(cmd) for name, cmd in commands.items()}
    supervisor = launcher._Supervisor(children, commands, None)
    stop = StopRequest(event=threading.Event())
    watcher = threading.Thread(target=supervisor.watch, args=(stop,), daemon=True)
    watcher.start()
    try:
        wait_for(lambda: supervisor.restarts["uwb"] >= 3, 30, "three restarts of the dying child")
    finally:
        stop.event.set()
        watcher.join(5)
        launcher._terminate(supervisor.children)
    deaths = supervisor.deaths["uwb"]
    assert deaths >= 3
    assert supervisor.delay["uwb"] == min(launcher.RESTART_DELAY * 2 ** deaths, launcher.MAX_RESTART_DELAY)
    assert supervisor.restarts["plant"] == 0 and supervisor.deaths["plant"] == 0
    assert children["plant"] is supervisor.children["plant"]  # never touched


def test_a_child_that_dies_as_the_stop_comes_is_not_restarted() -> None:
    # Ctrl-C reaches the children too: one may die a moment before up hears of the stop.
    commands = {"uwb": [sys.executable, "-c", "raise SystemExit(130)"]}
    children = {name: subprocess.Popen(cmd) for name, cmd in commands.items()}
    supervisor = launcher._Supervisor(children, commands, None)
    supervisor.delay["uwb"] = 2.0  # s: time enough to stop before the restart is due
    stop = StopRequest(event=threading.Event())
    watcher = threading.Thread(target=supervisor.watch, args=(stop,), daemon=True)
    watcher.start()
    wait_for(lambda: "uwb" in supervisor.due, 30, "the death to be seen")
    stop.event.set()
    watcher.join(5)
    assert supervisor.deaths["uwb"] == 1 and supervisor.restarts["uwb"] == 0


def test_a_client_retries_a_lost_router_from_100_ms_unless_its_config_says_otherwise() -> None:
    conf = make_config(mode="client", connect=["tcp/127.0.0.1:9"])
    launcher.reconnect_quickly(conf)
    assert json.loads(conf.get_json("connect/retry"))["period_init_ms"] == 100  # zenoh's own: 1000
    own = make_config(mode="client", extra=['connect/retry:{period_init_ms: 500, period_max_ms: 500}'])
    launcher.reconnect_quickly(own)
    assert json.loads(own.get_json("connect/retry"))["period_init_ms"] == 500
