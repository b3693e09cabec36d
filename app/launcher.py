"""Running nodes on real zenoh: one node per process (`run`), a router (`router`), and the whole stack
on one machine (`up`: a router in this process, every node as its own OS process).

`up` supervises its children: a node that dies (a crash, kill -9) is started again after
RESTART_DELAY, the delay doubling up to MAX_RESTART_DELAY while it keeps dying within STABLE_RUN of
its start, and the others fly on; the dashboard is restarted the same way and never stops the flight.
A restarted plant resumes from the last truth the stack published, not from its initial position,
and a restarted estimator from the last estimate: `up` keeps the newest `truth` and `estimate`
payloads its router session sees and hands the one a restarted node needs to it with --resume (for a
fleet, each vehicle's own, as --resume VEHICLE:HEX).

Every blocking step listens to SIGINT, SIGTERM and SIGHUP: a client waiting for its router retries in
the open with a line saying what it waits for, and stops at once when asked.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import logging
import os
import re
import select
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import zenoh

from uwbquad.app.endpoints import endpoints_of, host_port
from uwbquad.app.manifest import MachineManifest
from uwbquad.app.stopping import STOP_SIGNALS, StopRequest
from uwbquad.common.bus.base import check_time
from uwbquad.common.bus.bundle import bundle_key, flatten
from uwbquad.common.bus.zenoh_bus import ZenohBus
from uwbquad.common.bus.zenoh_config import RECONNECT, make_config
from uwbquad.common.config import StackConfig
from uwbquad.common.errors import ConfigError, MessageError
from uwbquad.common.keys import Keys, Topic
from uwbquad.common.messages import TOPIC_MESSAGES, decode
from uwbquad.common.vocabulary import NodeName, ServiceName
from uwbquad.dashboard.gate import TOKEN_ENV
from uwbquad.flight.nodes import build_node, check_port_free, port_taken_message
from uwbquad.services.graph import link_seed

log = logging.getLogger(__name__)

STOP_GRACE = 10.0     # s a child gets to exit after SIGTERM before it is killed (3 s was too short
#                       on a loaded machine: a recorder closing its file, a zenoh session closing)
MISSION_LEAD = 3.0    # s of wall time from `up` to its mission start: the children start and build meanwhile
FIRST_RETRY = 0.2     # s before a client's second try to reach its router; doubles up to MAX_RETRY
MAX_RETRY = 5.0       # s
REPORT_EVERY = 10.0   # s between two "still waiting" lines
# What a restarted node continues from: the newest message of this topic the stack published.
RESUMES_FROM = {NodeName.PLANT: Topic.TRUTH, NodeName.ESTIMATOR: Topic.ESTIMATE}
RESTART_DELAY = 0.2      # s from a child's death to its restart: far under a 2 s gap's drift budget
MAX_RESTART_DELAY = 5.0  # s, the backoff's ceiling for a child that keeps dying
STABLE_RUN = 10.0        # s a restarted child must live for its backoff to start again from RESTART_DELAY
# How a child that was asked to stop may end: cleanly, or killed by the stop signal before its
# handlers were installed (still importing), or through KeyboardInterrupt (130).
_STOPPED_CODES = {0, 130, *(-int(s) for s in STOP_SIGNALS)}


def _zenoh_reason(exc: BaseException) -> str:
    """zenoh's error without the Rust source locations it appends."""
    return re.sub(r"\s+at \S+\.rs:\d+\.?", "", str(exc)).strip()


def _open_interruptibly(conf: zenoh.Config, stop: threading.Event) -> tuple[zenoh.Session | None, str | None]:
    """zenoh.open in a worker thread, so that a stop signal is honoured while zenoh blocks.
    Returns (session, None), (None, zenoh's reason), or (None, None) when stopped first."""
    box: dict[str, object] = {}
    done = threading.Event()

    def attempt() -> None:
        try:
            box["session"] = zenoh.open(conf)
        except BaseException as exc:  # reported to the caller's thread
            box["error"] = _zenoh_reason(exc)
        finally:
            done.set()

    threading.Thread(target=attempt, name="zenoh-open", daemon=True).start()
    while not done.wait(0.1):
        if stop.is_set():
            return None, None  # the process is stopping; the attempt is abandoned with it
    session = box.get("session")
    return (session if isinstance(session, zenoh.Session) else None), (str(box["error"]) if "error" in box else None)


def reconnect_quickly(conf: zenoh.Config) -> None:
    """A client config retries a lost router from 100 ms (RECONNECT) unless it sets connect/retry itself."""
    if json.loads(conf.get_json("connect/retry")) is None:
        conf.insert_json5("connect/retry", RECONNECT)


def open_client(conf: zenoh.Config, stop: threading.Event, who: str) -> zenoh.Session | None:
    """Open a zenoh client session, retrying until its router answers (None if stopped first). Says
    once what it waits for, then again every REPORT_EVERY s. Each try gives up at once
    (connect/timeout_ms 0) so retries, not zenoh, do the waiting."""
    where = ", ".join(endpoints_of(conf, "connect/endpoints")) or "(no endpoint)"
    delay, waiting_since, last_report = FIRST_RETRY, 0.0, 0.0
    while True:
        session, reason = _open_interruptibly(conf, stop)
        if session is not None:
            if waiting_since:
                log.warning("%s: connected to the zenoh router at %s after %.0f s", who, where,
                            time.monotonic() - waiting_since)
            return session
        if stop.is_set():
            return None
        now = time.monotonic()
        if not waiting_since:
            waiting_since = last_report = now
            log.warning("%s: waiting for a zenoh router at %s (%s); retrying until one answers, Ctrl-C stops",
                        who, where, reason)
        elif now - last_report >= REPORT_EVERY:
            last_report = now
            log.warning("%s: still waiting for a zenoh router at %s (%.0f s); retrying", who, where,
                        now - waiting_since)
        if stop.wait(delay):
            return None
        delay = min(2 * delay, MAX_RETRY)


def open_listening(conf: zenoh.Config, stop: threading.Event, what: str = "zenoh router") -> zenoh.Session | None:
    """Open a router or peer session that listens; a listening port someone else holds is one
    ConfigError naming the port and --listen (None if stopped first)."""
    session, reason = _open_interruptibly(conf, stop)
    if session is not None or reason is None:
        return session
    for endpoint in endpoints_of(conf, "listen/endpoints"):
        hp = host_port(endpoint)
        if hp is not None and endpoint.startswith("tcp/"):
            check_port_free(hp[0], hp[1], what=what, flag="--listen")
    raise ConfigError(f"{what} did not start: {reason}")


def _stop_request(stop: StopRequest | threading.Event | None) -> StopRequest:
    """`stop` as a StopRequest: a plain Event (a caller's own stop) is wrapped; None installs the
    signal handlers (main thread only)."""
    if isinstance(stop, threading.Event):
        return StopRequest(event=stop)
    return stop or StopRequest().install()


def _die_with_parent(parent_pid: int) -> None:
    """Linux: get SIGTERM when the launching process dies, however it dies (no orphans)."""
    if not sys.platform.startswith("linux"):
        return
    PR_SET_PDEATHSIG = 1
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM))
    if os.getppid() != parent_pid:  # it died before prctl took effect
        os.kill(os.getpid(), signal.SIGTERM)


def run_service(name: NodeName | str, cfg: StackConfig, conf: zenoh.Config, *, time_scale: float = 1.0,
                epoch: float | None = None, mission_start: float | None = None,
                stop: StopRequest | threading.Event | None = None,
                dashboard_bind: tuple[str, int] = ("127.0.0.1", 8080), ready_fd: int | None = None,
                parent_pid: int | None = None, retry: bool = True,
                resume: bytes | Mapping[str, bytes] | None = None,
                allow_remote: bool = False, token: str | None = None) -> int:
    """Run node `name` on a zenoh session until `stop` (default: SIGINT, SIGTERM or SIGHUP in the main
    thread). A client retries until its router answers (retry=False: zenoh's own connect timeout
    stands). `mission_start`: bus time (s) the mission began (`uwbquad up` passes its own); default now.
    ready_fd: write "NAME URL" there once the node runs (how `up` learns it serves). resume: the
    payload a restarted node continues from (RESUMES_FROM: a plant's last truth, an estimator's last
    estimate) instead of starting afresh; for a fleet, a payload per vehicle id (vehicles left out
    start afresh). token: the dashboard serves behind a token gate (dashboard/gate.py); its address
    with the token is printed once unless `up` prints it.
    A fleet (cfg.vehicles): this one process hosts node `name` of every vehicle, each on its own bus
    view of one session (ZenohBus.view), all spun by one thread; the dashboard shows them all."""
    node_name = NodeName(name)
    if parent_pid is not None:
        _die_with_parent(parent_pid)
    stop = _stop_request(stop)
    if epoch is None:
        if time_scale != 1.0:
            raise ConfigError("--epoch is required with --time-scale other than 1, so that every process "
                              "shares one bus clock")
        epoch = 0.0  # bus time = Unix time: processes on NTP-synchronised machines agree
    if node_name is NodeName.DASHBOARD:  # before waiting for a router, which may take long
        _check_dashboard_host(dashboard_bind[0], allow_remote)
        check_port_free(*dashboard_bind, what="dashboard", flag="--port")
    fleet = cfg.fleet()
    resumes = _resumes(resume, fleet)  # a vehicle not in the fleet: refused before waiting for a router
    if resumes and node_name not in RESUMES_FROM:
        raise ConfigError(f"--resume is for {', '.join(RESUMES_FROM)}, not the {node_name}")
    client = json.loads(conf.get_json("mode")) == "client"
    if client and retry:
        conf.insert_json5("connect/timeout_ms", "0")
    if client:
        reconnect_quickly(conf)
    who = str(node_name)
    session = open_client(conf, stop.event, who) if client else open_listening(conf, stop.event, "zenoh")
    if session is None:
        log.info("%s stopped before it connected", node_name)
        return 0
    with contextlib.ExitStack() as running:
        running.callback(session.close)
        bus = running.enter_context(ZenohBus.from_config(who, fleet[0], session=session, time_scale=time_scale,
                                                         epoch=epoch, mission_start=mission_start))
        # Views close before the bus whose session and thread they share (the ExitStack unwinds LIFO).
        buses = [bus, *(running.enter_context(bus.view(who, v, seed=link_seed(cfg.seed, k)))
                        for k, v in enumerate(fleet[1:], 1))]
        if mission_start is None:
            log.info("%s: the mission starts now, at bus time %r s (pass --mission-start to join another)",
                     who, bus.mission_start)
        node: Any
        nodes: dict[str, Any] = {}  # vehicle -> its node (a fleet's dashboard is one node for all)
        if node_name is NodeName.DASHBOARD and len(fleet) > 1:
            node = running.enter_context(_build_fleet_dashboard(buses, fleet, dashboard_bind, allow_remote, token))
        else:
            node = running.enter_context(build_node(node_name, bus, fleet[0], host=dashboard_bind[0],
                                                    port=dashboard_bind[1], allow_remote=allow_remote, token=token,
                                                    fleet=len(fleet)))
            nodes[fleet[0].vehicle] = node
            for k, (view, vcfg) in enumerate(zip(buses[1:], fleet[1:], strict=True), 1):
                nodes[vcfg.vehicle] = running.enter_context(build_node(node_name, view, vcfg, vehicle=k,
                                                                       fleet=len(fleet)))
        for vehicle, payload in resumes.items():
            topic = RESUMES_FROM[node_name]
            try:
                nodes[vehicle].resume(decode(payload, TOPIC_MESSAGES[topic]))
            except MessageError as exc:
                raise ConfigError(f"--resume: not a {topic} message: {exc}") from None
        url = ""
        if node_name is NodeName.DASHBOARD:
            url = served_url(dashboard_bind[0], int(node.port), token)
            log.info("dashboard serving on %s", served_url(dashboard_bind[0], int(node.port)))
            if token and ready_fd is None:
                print(f"dashboard: {url}", flush=True)
        log.info("%s running for %s under %s/", node_name, _vehicles_text(fleet), cfg.root)
        if ready_fd is not None:
            os.write(ready_fd, f"{node_name} {url}\n".encode())
            os.close(ready_fd)
        _spin_off_main_thread(bus, stop, who)
    log.info("%s stopped", node_name)
    return 0


def _resumes(resume: bytes | Mapping[str, bytes] | None, fleet: Sequence[StackConfig]) -> dict[str, bytes]:
    """What each vehicle's node continues from: `resume` is one vehicle's payload (bytes: the first
    vehicle's) or a payload per vehicle id; a vehicle not in the fleet is refused."""
    if resume is None:
        return {}
    if isinstance(resume, bytes):
        return {fleet[0].vehicle: resume}
    ids = [v.vehicle for v in fleet]
    unknown = sorted(set(resume) - set(ids))
    if unknown:
        raise ConfigError(f"--resume names vehicles {unknown}, not in the fleet ({', '.join(ids)})")
    return dict(resume)


def _vehicles_text(fleet: Sequence[StackConfig]) -> str:
    if len(fleet) == 1:
        return f"vehicle {fleet[0].vehicle}"
    return f"{len(fleet)} vehicles ({fleet[0].vehicle} to {fleet[-1].vehicle})"


def _build_fleet_dashboard(buses: Sequence[ZenohBus], fleet: Sequence[StackConfig], bind: tuple[str, int],
                           allow_remote: bool, token: str | None) -> contextlib.AbstractContextManager[object]:
    from uwbquad.dashboard.node import build_fleet_dashboard

    check_port_free(*bind, what="dashboard", flag="--port")
    dashboard = build_fleet_dashboard(list(buses), list(fleet), bind[0], bind[1], allow_remote=allow_remote,
                                      token=token)
    if bind[1] and dashboard.port != bind[1]:  # a raced port is refused, as for one vehicle (flight.nodes)
        dashboard.close()
        raise ConfigError(port_taken_message(bind[1], bind[0], what="dashboard", flag="--port"))
    return dashboard


def _check_dashboard_host(host: str, allow_remote: bool) -> None:
    """The dashboard's own refusal of a non-loopback host (dashboard.node.build_dashboard), made
    before anything waits or starts."""
    from uwbquad.dashboard.node import check_dashboard_host

    check_dashboard_host(host, allow_remote)


def _spin_off_main_thread(bus: ZenohBus, stop: StopRequest, who: str) -> None:
    """bus.spin in a thread of its own while the main thread, where signal handlers run, waits for the
    stop. On CPython 3.11 a signal handled inside SimpleQueue.get(timeout) that outlasts the timeout
    leaves the get blocked for good, and spin waits on one."""
    failure: list[BaseException] = []

    def spin() -> None:
        try:
            bus.spin(stop.event)
        except BaseException as exc:  # raised again in the main thread
            failure.append(exc)

    spinner = threading.Thread(target=spin, name=f"bus-{who}", daemon=True)
    spinner.start()
    while spinner.is_alive() and not stop.event.wait(0.2):
        pass
    bus.stop()
    spinner.join()
    if failure:
        raise failure[0]


def served_url(host: str, port: int, token: str | None = None) -> str:
    """The address a person opens for a server bound to host:port (all interfaces: this machine's),
    with the dashboard's token if it has one."""
    shown = {"0.0.0.0": "127.0.0.1", "::": "[::1]", "": "127.0.0.1"}.get(host, f"[{host}]" if ":" in host else host)
    return f"http://{shown}:{port}/" + (f"?token={token}" if token else "")


def run_router(conf: zenoh.Config, stop: StopRequest | threading.Event | None = None) -> int:
    """A zenoh router in this Python process (there is no zenohd here), until stopped."""
    stop = _stop_request(stop)
    session = open_listening(conf, stop.event)
    if session is None:
        return 0
    with session:
        log.info("zenoh router listening on %s", ", ".join(endpoints_of(conf, "listen/endpoints")) or "zenoh's default")
        stop.event.wait()
    log.info("router stopped")
    return 0


def up(cfg: StackConfig, config_path: Path | None, machine: MachineManifest, router_conf: zenoh.Config | None = None,
       *, connect: Sequence[str] = (), mission_start: float | None = None, stop: StopRequest | None = None,
       ready_timeout: float = 60.0, allow_remote: bool = False, token: str | None = None,
       vehicles: int | None = None, before_nodes: Callable[[], None] | None = None) -> int:
    """Run what `machine` lists on this machine: a router in this process if it hosts one (router_conf,
    default: listening on machine.router_listen), and each node as its own OS process connected to
    `connect` (default: machine.endpoint). Prints the banner once every node runs; blocks until SIGINT,
    SIGTERM or SIGHUP. A node that exits by itself once running is restarted (module docstring).
    Exit code: 130 after Ctrl-C, 0 after SIGTERM or SIGHUP, 1 when a node fails to start or does not
    stop cleanly. Every child gets one `mission_start` (bus time,
    s; default: MISSION_LEAD s of wall time from now). token: the dashboard's (passed to it in
    TOKEN_ENV, never on a command line others can read); the banner prints its address with it.
    `vehicles`: the `--vehicles N` each child is given (cfg is then already common.config.grid_fleet's);
    each node process hosts every vehicle. before_nodes: called once the router listens, before the
    nodes start."""
    stop = stop or StopRequest().install()
    whole_stack = set(machine.services) == set(ServiceName)
    if not whole_stack and machine.time_scale != 1.0:
        raise ConfigError("a time scale other than 1 needs the whole stack on one machine (one shared epoch)")
    # At time scale 1 bus time is Unix time, so a dashboard or service started later on any machine
    # agrees with it; a scaled stack counts from its own start (joining processes need its --epoch).
    epoch = 0.0 if machine.time_scale == 1.0 else time.time()
    if mission_start is None:  # rounded to the ms: it is printed for people to copy
        mission_start = round((time.time() - epoch + MISSION_LEAD) * machine.time_scale, 3)
    check_time("--mission-start", mission_start)
    if machine.dashboard:  # before the router opens
        _check_dashboard_host(machine.dashboard_host, allow_remote)
    children: dict[str, subprocess.Popen[bytes]] = {}
    commands: dict[str, list[str]] = {}
    last_seen: _Latest | None = None
    names = [NodeName(s) for s in machine.services] + ([NodeName.DASHBOARD] if machine.dashboard else [])
    with contextlib.ExitStack() as stack:
        if machine.router_listen:
            conf = router_conf or make_config(mode="router", listen=[machine.router_listen])
            router = open_listening(conf, stop.event)
            if router is None:
                return _stopped_code(stop)
            stack.callback(router.close)
            last_seen = _Latest(router, [Keys(v.root, v.vehicle) for v in cfg.fleet()], list(RESUMES_FROM.values()))
            stack.callback(last_seen.close)
        if machine.dashboard:
            check_port_free(machine.dashboard_host, machine.dashboard_port, what="dashboard", flag="--port")
        if before_nodes is not None:  # e.g. up --record: its recorder joins before anything publishes
            before_nodes()
        read_end, write_end = os.pipe()
        stack.callback(os.close, read_end)
        common = ["--time-scale", repr(machine.time_scale), "--epoch", repr(epoch),
                  "--mission-start", repr(mission_start),
                  "--parent", str(os.getpid()), "--log-level", logging.getLevelName(logging.getLogger().level)]
        for endpoint in connect or [machine.endpoint]:
            common += ["--connect", endpoint]
        if config_path is not None:
            common += ["--config", str(config_path)]
        if vehicles is not None:
            common += ["--vehicles", str(vehicles)]
        if token:  # the children and their restarts (_Supervisor starts them with os.environ) inherit it
            os.environ[TOKEN_ENV] = token
        try:
            for name in names:
                extra = (["--host", machine.dashboard_host, "--port", str(machine.dashboard_port)]
                         + (["--allow-remote"] if allow_remote else []) if name is NodeName.DASHBOARD else [])
                commands[name] = [sys.executable, "-m", "uwbquad.app.cli", "run", str(name), *common, *extra]
                children[name] = subprocess.Popen([*commands[name], "--ready-fd", str(write_end)],
                                                  env=dict(os.environ, PYTHONUNBUFFERED="1"), pass_fds=(write_end,))
        finally:
            os.close(write_end)
        code = _await_ready(children, read_end, stop, ready_timeout)
        if code is None:
            where = (f"router on {machine.router_listen}" if machine.router_listen
                     else f"router at {machine.endpoint}")
            print(f"uwbquad up ({machine.name}): {where}; running {', '.join(names) or 'nothing else'}; "
                  f"{_vehicles_text(cfg.fleet())} under {cfg.root}/")
            if machine.dashboard:
                print(f"dashboard: {served_url(machine.dashboard_host, machine.dashboard_port, token)}")
            joining = f"--mission-start {mission_start!r}" + (f" --epoch {epoch!r}" if epoch else "")
            print(f"the mission starts at bus time {mission_start!r} s: processes that join it need {joining}")
            print("Ctrl-C stops everything", flush=True)
            code = _Supervisor(children, commands, last_seen, fleet=bool(cfg.vehicles)).watch(stop)
        if not _terminate(children):
            code = 1
    print(f"uwbquad up: stopped (exit code {code})", flush=True)
    return code


def _stopped_code(stop: StopRequest) -> int:
    return 130 if stop.signum == signal.SIGINT else 0


def _exited(children: dict[str, subprocess.Popen[bytes]]) -> dict[str, int]:
    return {n: p.returncode for n, p in children.items() if p.poll() is not None}


def _await_ready(children: dict[str, subprocess.Popen[bytes]], read_end: int, stop: StopRequest,
                 timeout: float) -> int | None:
    """Wait for every child's "NAME URL" line on read_end. None once all run, else the exit code."""
    pending, buffer, eof = set(children), b"", False
    t0 = last_note = time.monotonic()
    while pending:
        if stop.event.is_set():
            return _stopped_code(stop)
        if eof:
            stop.event.wait(0.2)
        elif select.select([read_end], [], [], 0.2)[0]:
            chunk = os.read(read_end, 4096)
            eof = not chunk
            buffer += chunk
            *lines, rest = buffer.split(b"\n")
            buffer = rest
            for line in lines:
                pending.discard(line.decode().partition(" ")[0])
        dead = {n: c for n, c in _exited(children).items() if n in pending}
        if dead:
            log.error("uwbquad up: %s exited (code %s) before it was running; stopping the stack",
                      ", ".join(dead), ", ".join(str(c) for c in dead.values()))
            return 1
        if pending and time.monotonic() - last_note > timeout:
            last_note = time.monotonic()
            log.warning("uwbquad up: still starting after %.0f s: %s", last_note - t0, ", ".join(sorted(pending)))
    return None


class _Latest:
    """The newest payload of each (topic, vehicle), seen by `up`'s own router session on the vehicles'
    keys and in fleet bundles (kept as bytes: the zenoh callback only unpacks), for a restarted node to
    resume from."""

    def __init__(self, session: zenoh.Session, fleet: Sequence[Keys], topics: Sequence[Topic]) -> None:
        self.payloads: dict[tuple[Topic, str], bytes] = {}
        self._wanted = {keys.key(topic): (topic, keys.vehicle) for keys in fleet for topic in topics}
        bundles = {bundle_key(keys.root, topic.value) for keys in fleet for topic in topics}
        self._subs = [session.declare_subscriber(key, self._keep) for key in (*self._wanted, *sorted(bundles))]

    def _keep(self, sample: zenoh.Sample) -> None:
        try:
            messages = flatten(str(sample.key_expr), sample.payload.to_bytes())
        except MessageError:
            return  # a malformed bundle holds nothing to resume from
        for key, payload in messages:
            what = self._wanted.get(key)
            if what is not None:
                self.payloads[what] = payload

    def of(self, topic: Topic) -> dict[str, bytes]:
        """Vehicle id -> the newest payload of `topic` from it."""
        return {vehicle: payload for (t, vehicle), payload in list(self.payloads.items()) if t is topic}

    def close(self) -> None:
        for sub in self._subs:
            with contextlib.suppress(zenoh.ZError):
                sub.undeclare()


class _Supervisor:
    """Restarts a child that dies by itself, with backoff (module docstring); the rest fly on."""

    def __init__(self, children: dict[str, subprocess.Popen[bytes]], commands: dict[str, list[str]],
                 latest: _Latest | None, *, fleet: bool = False) -> None:
        self.children, self.commands, self.latest = children, commands, latest
        self.fleet = fleet  # resume as --resume VEHICLE:HEX, one per vehicle
        now = time.monotonic()
        self.started = dict.fromkeys(children, now)
        self.delay = dict.fromkeys(children, RESTART_DELAY)
        self.due: dict[str, float] = {}  # child -> monotonic time of its restart
        self.restarts = dict.fromkeys(children, 0)
        self.lived: dict[str, float] = {}  # child -> s it ran before its last death
        self.deaths = dict.fromkeys(children, 0)

    def watch(self, stop: StopRequest) -> int:
        while not stop.event.wait(0.05):
            now = time.monotonic()
            for name in _exited(self.children):
                if name not in self.due:
                    if now - self.started[name] >= STABLE_RUN:
                        self.delay[name] = RESTART_DELAY
                    self.due[name] = now + self.delay[name]
                    self.lived[name] = now - self.started[name]
                    self.deaths[name] += 1
                    self.delay[name] = min(2 * self.delay[name], MAX_RESTART_DELAY)
            # Ctrl-C reaches the children too: one may end a moment before this process hears of it, so
            # a death counts only if no stop has come by its restart time.
            for name, when in list(self.due.items()):
                if when <= now and not stop.event.is_set():
                    self._restart(name)
        return _stopped_code(stop)

    def _restart(self, name: str) -> None:
        del self.due[name]
        old = self.children[name]
        log.error("uwbquad up: %s exited by itself (code %s) after %.1f s; restarting it", name, old.returncode,
                  self.lived[name])
        cmd = list(self.commands[name])
        topic = RESUMES_FROM.get(NodeName(name))
        payloads = self.latest.of(topic) if self.latest is not None and topic is not None else {}
        if self.fleet:
            for vehicle, data in payloads.items():
                cmd += ["--resume", f"{vehicle}:{data.hex()}"]
        elif payloads:
            cmd += ["--resume", next(iter(payloads.values())).hex()]
        payload = bool(payloads)
        self.children[name] = subprocess.Popen(cmd, env=dict(os.environ, PYTHONUNBUFFERED="1"))
        self.started[name] = time.monotonic()
        self.restarts[name] += 1
        log.warning("uwbquad up: %s restarted (restart %d)%s", name, self.restarts[name],
                    f", resuming from the last {topic}" if payload else "")


def _terminate(children: dict[str, subprocess.Popen[bytes]]) -> bool:
    """SIGTERM every child still running, kill those that outlive STOP_GRACE. True if every child
    ended as a stopped node does (code 0, or by the stop signal)."""
    running = [n for n, p in children.items() if p.poll() is None]
    for name in running:
        children[name].send_signal(signal.SIGTERM)
    clean = True
    deadline = time.monotonic() + STOP_GRACE
    for name in running:
        p = children[name]
        try:
            p.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            log.warning("%s did not stop within %.0f s; killing it", name, STOP_GRACE)
            p.kill()
            p.wait()
    for name, p in children.items():
        if p.returncode not in _STOPPED_CODES:
            log.error("%s ended with code %s", name, p.returncode)
            clean = False
    return clean
