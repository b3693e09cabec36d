"""The `uwbquad` command line: the whole stack (up), one node (run, dashboard), a zenoh router,
a headless flight (sim) and the benchmarks.

Every mistake is one line on stderr and exit code 2. `up` exits 130 after Ctrl-C, 0 after SIGTERM or
SIGHUP and 1 when a node crashed; `run`, `dashboard` and `router` exit 0 when a signal stops them.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import re
import signal
import sys
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import replace
from importlib.metadata import PackageNotFoundError, version
from itertools import pairwise
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

from uwbquad.app.stopping import StopRequest
from uwbquad.common.config import StackConfig, load_config
from uwbquad.common.constraints import SIM_WORKERS
from uwbquad.common.errors import ConfigError, UwbquadError
from uwbquad.common.vocabulary import EstimatorKind, NodeName, ServiceName

if TYPE_CHECKING:
    from uwbquad.bench.executors import Executor

LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")
DEFAULT_ROUTER = "tcp/127.0.0.1:7447"   # what `up` hosts and what `run` reaches without --connect
DEFAULT_DASHBOARD_PORT = 8080
RECORDER_JOIN_TIMEOUT = 60.0  # s `up --record` waits for its recorder to join before starting the services
EAGER_RETRY = 0.02  # s between two tries of `up --record`'s recorder to reach the router up is opening
_RUST_LOCATION = re.compile(r"\s+at \S+[.]rs:\d+[.]?")


class _Formatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows "(default: X)" where there is a default worth reading (not None, False or [])."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "default" in text or action.default in (None, False, [], argparse.SUPPRESS):
            return text
        return super()._get_help_string(action) or text


class _Parser(argparse.ArgumentParser):
    """A usage mistake is one line on stderr and exit code 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _number(kind: str, accept: Callable[[float], bool], cast: Callable[[str], Any] = float) -> Callable[[str], Any]:
    def parse(text: str) -> Any:
        try:
            value = cast(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {kind}") from None
        if not accept(value):
            raise argparse.ArgumentTypeError(f"{text!r} is not {kind}")
        return value

    return parse


positive_seconds = _number("a positive, finite number of seconds", lambda v: math.isfinite(v) and v > 0)
positive_scale = _number("a positive, finite factor", lambda v: math.isfinite(v) and v > 0)
finite_float = _number("a finite number", math.isfinite)
positive_int = _number("a whole number of 1 or more", lambda v: v >= 1, int)
at_least_two = _number("a whole number of 2 or more", lambda v: v >= 2, int)
nonneg_int = _number("a whole number of 0 or more", lambda v: v >= 0, int)
tcp_port = _number("a TCP port (0 to 65535; 0: any free port)", lambda v: 0 <= v <= 65535, int)


def _version() -> str:
    try:
        return version("uwbquad")
    except PackageNotFoundError:  # run from a source tree that is not installed
        return "unknown (not installed)"


def _config(path: str | None) -> StackConfig:
    return load_config(path) if path else StackConfig()


def _unwritable(folder: Path) -> str | None:
    """Why files cannot be written in `folder` (created if missing), or None if they can."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            pass
    except FileExistsError:
        return f"{str(folder)!r} is a file, not a folder"
    except OSError as exc:
        return exc.strerror or str(exc)
    return None


def writable_dir(path: str | Path, flag: str) -> Path:
    """Create folder `path` now and prove a file can be written there, before any work that would be
    lost; ConfigError naming `flag` otherwise."""
    p = Path(path)
    if p.is_file():
        raise ConfigError(f"{flag} {str(p)!r} is a file, not a folder")
    reason = _unwritable(p)
    if reason is not None:
        raise ConfigError(f"{flag} {str(p)!r} cannot be written: {reason}")
    return p


def writable_file(path: str | Path, flag: str) -> Path:
    """As writable_dir, for a file to be written (its folder is created now)."""
    p = Path(path)
    if p.is_dir() or str(path).endswith(("/", os.sep)):
        raise ConfigError(f"{flag} {str(path)!r} is a folder, not a file")
    reason = _unwritable(p.parent) or (None if not p.exists() or os.access(p, os.W_OK) else "permission denied")
    if reason is not None:
        raise ConfigError(f"{flag} {str(p)!r} cannot be written: {reason}")
    return p


def _fleet(cfg: StackConfig, ns: argparse.Namespace) -> StackConfig:
    """cfg with --vehicles N laid out on the grid (common.config.grid_fleet), when given."""
    from uwbquad.common.config import grid_fleet

    vehicles = getattr(ns, "vehicles", None)
    return cfg if vehicles is None else grid_fleet(cfg, vehicles)


def _add_vehicles_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--vehicles", type=positive_int, default=None, metavar="N",
                   help="fly N vehicles uav0..uavN-1 on a grid in the room (common.config.grid_fleet); "
                        "default: the configuration's [[vehicles]], or its one vehicle")


def _cfg_sets(ns: argparse.Namespace, key: str) -> bool:
    return any(item.partition(":")[0].strip() == key for item in ns.cfg)


def _check_endpoints(ns: argparse.Namespace, *, listen_port_zero: bool = True) -> None:
    from uwbquad.app.endpoints import check_endpoint, host_port

    for endpoint in ns.connect:
        check_endpoint(endpoint, "--connect")
    for endpoint in ns.listen:
        check_endpoint(endpoint, "--listen", listen=True)
        hp = host_port(endpoint)
        if not listen_port_zero and hp is not None and hp[1] == 0:
            raise ConfigError(f"--listen {endpoint!r}: up needs a known port for its nodes to connect to")


def _cmd_up(ns: argparse.Namespace) -> int:
    if ns.mode not in (None, "router"):
        raise ConfigError(f"--mode {ns.mode}: up hosts a zenoh router; its nodes are clients of it")
    _check_endpoints(ns, listen_port_zero=False)
    stop = StopRequest().install()  # before the heavy imports, so a signal while starting is honoured
    from uwbquad.app.endpoints import endpoints_of
    from uwbquad.app.launcher import up
    from uwbquad.app.manifest import MachineManifest, load_manifest
    from uwbquad.common.bus.zenoh_config import config_from_args

    if ns.machine:
        machine = load_manifest(ns.machine)
        config = ns.config or machine.config or None
    else:
        machine = MachineManifest(
            name="this machine", services=tuple(ServiceName), router_listen="" if ns.connect else DEFAULT_ROUTER,
            connect=ns.connect[0] if ns.connect else "",
            dashboard=not ns.no_dashboard, dashboard_host=ns.host, dashboard_port=ns.port, time_scale=ns.time_scale)
        config = ns.config
    router_conf = None
    if ns.listen or machine.router_listen:
        # The zenoh options configure the router up hosts; a --zenoh-config file's endpoints stand.
        listens = ns.listen or ([] if ns.zenoh_config else [machine.router_listen])
        router_conf = config_from_args(argparse.Namespace(**{**vars(ns), "mode": "router", "connect": [],
                                                              "listen": listens}))
        served = endpoints_of(router_conf, "listen/endpoints") or listens or [DEFAULT_ROUTER]
        machine = replace(machine, router_listen=served[0])
    elif ns.zenoh_config or ns.cfg:
        raise ConfigError("--zenoh-config and --cfg configure the router that up hosts, and with --connect "
                          "(or this manifest) it hosts none")
    if ns.connect:
        machine = replace(machine, connect=ns.connect[0])
    cfg = _fleet(_config(config), ns)
    recorder, recorder_joined = _record_child(ns, config, machine.endpoint) if ns.record else (None, None)
    try:
        return up(cfg, Path(config).resolve() if config else None, machine, router_conf,
                  connect=ns.connect, mission_start=ns.mission_start, stop=stop,
                  allow_remote=ns.allow_remote, token=_dashboard_token(ns) if machine.dashboard else None,
                  vehicles=ns.vehicles, before_nodes=recorder_joined)
    finally:
        if recorder is not None:
            _stop_child(recorder)


def _stop_child(child: Any) -> None:
    import subprocess

    if child.poll() is None:
        child.send_signal(signal.SIGINT)  # the recorder closes its file cleanly on SIGINT
    try:
        child.wait(timeout=30.0)
    except subprocess.TimeoutExpired:
        child.kill()
        child.wait()


def _zenoh_conf(ns: argparse.Namespace) -> Any:
    """The zenoh config of a node (`run`, `dashboard`): a client given no endpoint reaches the router
    on this machine, and says so."""
    import json

    from uwbquad.app.endpoints import endpoints_of
    from uwbquad.common.bus.zenoh_config import config_from_args

    conf = config_from_args(ns)
    if json.loads(conf.get_json("mode")) == "client" and not endpoints_of(conf, "connect/endpoints"):
        conf.insert_json5("connect/endpoints", json.dumps([DEFAULT_ROUTER]))
        logging.getLogger(__name__).info("no --connect given: connecting to the router on this machine, %s",
                                         DEFAULT_ROUTER)
    return conf


def _cmd_run(ns: argparse.Namespace) -> int:
    _check_endpoints(ns)
    if ns.epoch is None and ns.time_scale != 1.0:
        raise ConfigError("--epoch is required with --time-scale other than 1, so that every process shares "
                          "one bus clock")
    stop = StopRequest().install()  # before the heavy imports, so a signal while starting is honoured
    from uwbquad.app.launcher import run_service

    cfg = _fleet(_config(ns.config), ns)
    conf = _zenoh_conf(ns)
    return run_service(ns.service, cfg, conf, time_scale=ns.time_scale, epoch=ns.epoch,
                       mission_start=ns.mission_start, stop=stop,
                       dashboard_bind=(ns.host, ns.port), ready_fd=ns.ready_fd, parent_pid=ns.parent,
                       retry=not _cfg_sets(ns, "connect/timeout_ms"), resume=_resumes(ns.resume),
                       allow_remote=ns.allow_remote,
                       token=_dashboard_token(ns) if ns.service == str(NodeName.DASHBOARD) else None)


def _cmd_router(ns: argparse.Namespace) -> int:
    if ns.mode not in (None, "router"):
        raise ConfigError(f"--mode {ns.mode}: `uwbquad router` runs a zenoh router only; run a {ns.mode} "
                          f"with `uwbquad run NODE --mode {ns.mode}`")
    _check_endpoints(ns)
    stop = StopRequest().install()
    from uwbquad.app.launcher import run_router
    from uwbquad.common.bus.zenoh_config import config_from_args

    if not ns.listen and ns.zenoh_config is None:
        ns.listen = ["tcp/0.0.0.0:7447"]
    ns.mode = "router"
    return run_router(config_from_args(ns), stop=stop)


def _cmd_sim(ns: argparse.Namespace) -> int:
    import json

    from uwbquad.flight.sim import simulate, write_outputs

    cfg = _fleet(_config(ns.config), ns)
    out = writable_dir(ns.out, "--out")
    if ns.seed is not None:
        cfg = replace(cfg, seed=ns.seed)
    if ns.estimator is not None:
        cfg = replace(cfg, estimator=replace(cfg.estimator, kind=ns.estimator))
    record = writable_file(ns.record, "--record") if ns.record else None
    SIM_WORKERS.check("--workers", ns.workers)
    if ns.workers > 1 and record is not None:
        raise ConfigError(f"--record writes one loop's messages: a fleet recording needs --workers 1, got {ns.workers}")
    if cfg.vehicles:
        return _sim_fleet(cfg, ns.seconds, out, record, ns.workers)
    if ns.workers != 1:
        raise ConfigError(f"--workers {ns.workers}: one vehicle flies in one process; --workers cuts a fleet "
                          "(--vehicles N or [[vehicles]]) between processes")
    result = simulate(cfg, ns.seconds, record=record)
    write_outputs(result, out, cfg, ns.seconds)
    shown = {k: v for k, v in result.summary.items() if k != "dropped"}
    print(json.dumps(shown, indent=2, sort_keys=True))
    print(f"wrote {out / 'flight.csv'} and {out / 'summary.json'}" + (f" and {record}" if record else ""))
    return 0


def _sim_fleet(cfg: StackConfig, seconds: float, out: Path, record: Path | None, workers: int) -> int:
    """`sim` of a fleet: OUT/<vehicle>/flight.csv and summary.json per vehicle, a line each printed;
    with --record, every vehicle's messages in one fleet recording; --workers K, the fleet cut over K
    processes (the same flights)."""
    from uwbquad.flight.sim import simulate_fleet, write_outputs

    results = simulate_fleet(cfg, seconds, record=record, workers=workers)
    print(f"{'vehicle':<8} {'setpoint x, y (m)':<18} {'final error (m)':>15} {'rmse est-true (m)':>17}")
    for vcfg in cfg.fleet():
        res = results[vcfg.vehicle]
        write_outputs(res, out / vcfg.vehicle, vcfg, seconds)
        ref = vcfg.controller.reference
        print(f"{vcfg.vehicle:<8} {f'{ref[0]:.2f}, {ref[1]:.2f}':<18} {res.summary['final_position_error']:>15.3f} "
              f"{res.summary['rmse_est_vs_true']:>17.3f}")
    print(f"wrote {out}/<vehicle>/flight.csv and summary.json for {len(results)} vehicles"
          + (f" and {record}" if record else ""))
    return 0


def _cmd_record(ns: argparse.Namespace) -> int:
    _check_endpoints(ns)
    if ns.epoch is None and ns.time_scale != 1.0:
        raise ConfigError("--epoch is required with --time-scale other than 1, so that the recording shares the "
                          "stack's bus clock")
    out = writable_file(ns.out, "--out")
    stop = StopRequest().install()
    from uwbquad.app.launcher import open_client
    from uwbquad.flight.mcap_io import record_session

    cfg = _recorded(_fleet(_config(ns.config), ns), ns.vehicle)
    conf = _zenoh_conf(ns)
    session = _open_eagerly(conf, stop.event) if ns.eager else open_client(conf, stop.event, "recorder")
    if session is None:
        return 0
    def joined() -> None:  # tell `up --record` the subscriber is declared: its services may start
        if ns.ready_fd is not None:
            os.write(ns.ready_fd, b"recorder\n")
            os.close(ns.ready_fd)

    with session:
        stats = record_session(session, cfg, out, stop.event, time_scale=ns.time_scale, epoch=ns.epoch or 0.0,
                               on_ready=joined)
    print(f"uwbquad record: wrote {out}: {sum(stats.raw.values())} messages on {len(stats.raw)} keys"
          + (f", {stats.undecodable} undecodable" if stats.undecodable else "")
          + (f"; {stats.dropped_messages} messages ({stats.dropped_bytes} bytes) left out, the writer being behind"
             if stats.dropped else ""), flush=True)
    return 0


def _recorded(cfg: StackConfig, vehicle: str | None) -> StackConfig:
    """What `record` records: cfg (all of a fleet's vehicles), or with --vehicle ID that one vehicle's
    configuration (StackConfig.fleet()), a one-vehicle recording."""
    if vehicle is None:
        return cfg
    if (vcfg := cfg.vehicle_config(vehicle)) is not None:
        return vcfg
    raise ConfigError(f"--vehicle {vehicle}: the configuration flies {', '.join(v.vehicle for v in cfg.fleet())}")


def _open_eagerly(conf: Any, stop: Any) -> Any:
    """A client session tried every EAGER_RETRY s until the router answers (None if stopped first): `up
    --record` starts the recorder before its router, and it must join before the services publish."""
    import zenoh

    conf.insert_json5("connect/timeout_ms", "0")
    while not stop.is_set():
        try:
            return zenoh.open(conf)
        except zenoh.ZError:
            stop.wait(EAGER_RETRY)
    return None


def _record_child(ns: argparse.Namespace, config: str | None, endpoint: str) -> tuple[Any, Callable[[], None]]:
    """`up --record FILE`: a `uwbquad record` process joined to `endpoint`, the router up hosts or reaches,
    and a function that waits until it has joined (up calls it once its router listens, before it starts
    the services: a recorder that joined late would miss what the estimator started from)."""
    import select
    import subprocess

    if ns.time_scale != 1.0:
        raise ConfigError("--record needs --time-scale 1 (the recorder keeps bus time by the wall clock)")
    out = writable_file(ns.record, "--record")
    cmd = [sys.executable, "-m", "uwbquad.app.cli", "--log-level", logging.getLevelName(logging.getLogger().level),
           "record", "--eager", "--out", str(out), "--connect", endpoint, *(["--config", config] if config else []),
           *(["--vehicles", str(ns.vehicles)] if ns.vehicles else [])]
    read_end, write_end = os.pipe()
    try:
        child = subprocess.Popen([*cmd, "--ready-fd", str(write_end)], pass_fds=(write_end,))
    finally:
        os.close(write_end)

    def wait_joined() -> None:
        try:
            if not select.select([read_end], [], [], RECORDER_JOIN_TIMEOUT)[0] or not os.read(read_end, 64):
                logging.getLogger(__name__).error(
                    "up --record: the recorder did not join within %.0f s; the recording may miss the start",
                    RECORDER_JOIN_TIMEOUT)
        finally:
            os.close(read_end)
    return child, wait_joined


def _cmd_replay(ns: argparse.Namespace) -> int:
    from uwbquad.flight.replay import replay, write_replay_outputs

    if ns.dashboard and ns.fast:
        raise ConfigError("--dashboard follows the replay at --time-scale X; --fast gives it nothing to watch")
    out = writable_dir(ns.out, "--out")
    cfg = _config(ns.config) if ns.config else None
    stop = StopRequest().install()
    observe = None
    if ns.dashboard:
        from uwbquad.flight.nodes import build_node

        def observe(bus: Any, cfg: StackConfig) -> None:
            node = build_node(NodeName.DASHBOARD, bus, cfg, host=ns.host, port=ns.port)
            node.__enter__()
            print(f"dashboard: http://{ns.host}:{ns.port}/", flush=True)

    result = replay(ns.file, estimator=ns.estimator, time_scale=None if ns.fast else ns.time_scale, cfg=cfg,
                    observe=observe, stop=stop.event, vehicle=ns.vehicle)
    if stop.event.is_set():
        print("uwbquad replay: stopped by a signal; what was replayed so far is scored below")
    written = write_replay_outputs(result, out)
    s = result.summary
    err = s.get("horizontal_error")
    line = f"uwbquad replay: {s['estimates']} estimates with {s['estimator']}" + (
        f" for {s['vehicle']}" if s.get("vehicle") else "")
    if err and err.get("n"):
        line += (f"; horizontal error against the recorded truth: RMSE {err['rmse_m']:.3f} m, median "
                 f"{err['median_m']:.3f} m, p95 {err['p95_m']:.3f} m over {err['n']} estimates")
    print(line)
    if s.get("no_estimate"):
        print(f"uwbquad replay: {s['no_estimate']}")
    fix = s.get("fix_error")
    if fix and fix.get("n"):
        print(f"uwbquad replay: the per-epoch least-squares fix against the same truth: RMSE {fix['rmse_m']:.3f} m, "
              f"median {fix['median_m']:.3f} m, p95 {fix['p95_m']:.3f} m over {fix['n']} fixes")
    skipped = sum(result.skipped.values())
    if skipped:
        first = f" (first: {s['first_skipped']})" if s.get("first_skipped") else ""
        print(f"uwbquad replay: skipped {skipped} invalid entries: "
              + ", ".join(f"{n} {why}" for why, n in sorted(result.skipped.items())) + first)
    if s.get("dropped_by_recorder"):
        print(f"uwbquad replay: the recorder left out {s['dropped_by_recorder']} messages (its writer was behind)")
    if s.get("cut"):
        print(f"uwbquad replay: the recording is cut short ({s['cut']}): replayed up to its last complete chunk")
    vs = s.get("vs_recorded")
    if vs and vs.get("max_abs_diff_m") is not None:
        print(f"uwbquad replay: against the recorded estimates: {vs['matched']} of {vs['recorded']} matched by "
              f"stamp, largest difference {vs['max_abs_diff_m']:.3g} m in x, y and {vs['max_abs_state_diff']:.3g} "
              "over the state and covariance")
    print("wrote " + ", ".join(str(p) for p in written))
    return (130 if stop.signum == signal.SIGINT else 0) if stop.event.is_set() else 0


def _cmd_convert(ns: argparse.Namespace) -> int:
    from uwbquad.flight.rangelog import convert_lias

    out = writable_dir(ns.out, "--out")
    for path in (ns.uwb, ns.mocap):
        if not Path(path).is_file():
            raise ConfigError(f"{path}: no such file")
    convert_lias(ns.uwb, ns.mocap, out, tag=ns.tag)
    print(f"wrote the range log {out} (anchors.csv, ranges.csv, truth.csv)")
    return 0


def _cmd_bench(ns: argparse.Namespace) -> int:
    if ns.bench == "faults":
        from uwbquad.bench import faults

        only = faults.parse_only(ns.only)  # before anything starts: a bad name loses nothing
        if ns.json:
            writable_file(ns.json, "--json")
        print(faults.report(faults.run_faults(only, Path(ns.json) if ns.json else None)))
        return 0
    if ns.bench == "perf":
        if ns.json:
            writable_file(ns.json, "--json")
        from uwbquad.bench.perf import report, run_perf

        print(report(run_perf(ns.quick, Path(ns.json) if ns.json else None)))
        return 0
    if ns.bench == "fleet":
        return _bench_fleet(ns)
    writable_dir(ns.out, "--out")  # before the flights, so that a bad path loses nothing
    from uwbquad.bench.executors import open_executor

    with open_executor(ns.executor, ns.scheduler, ns.jobs) as executor:
        return _bench_montecarlo(ns, executor)


def _bench_montecarlo(ns: argparse.Namespace, executor: Executor) -> int:
    """bench paper, sigma or nlos, their flights on `executor` (bench.executors)."""
    from uwbquad.bench.montecarlo import Transport

    jobs = executor.workers
    out = Path(ns.out)
    config = load_config(ns.config) if ns.config else None
    if ns.bench == "paper":
        from uwbquad.bench import paper

        transport = Transport(ns.transport)
        seeds = ns.seeds if ns.seeds is not None else paper.default_seeds(transport)
        res = paper.run_paper(seeds, transport, ns.extra, out, jobs, seconds=ns.seconds, time_scale=ns.time_scale,
                              config=config, executor=executor)
        print(paper.report(res, out))
        return 0
    if ns.bench == "nlos":
        from uwbquad.bench import nlos

        only = [s for s in (ns.only or "").split(",") if s]
        results = nlos.run_nlos(ns.seeds, out, jobs, seconds=ns.seconds, only=only, config=config, executor=executor)
        print(nlos.report(results, out))
        return 0
    from uwbquad.bench import sigma

    sweep = sigma.run_sigma(ns.seeds, out, jobs, sigmas=sigma.parse_grid(ns.sigmas, sigma.SIGMAS, "--sigmas"),
                            q_integrals=sigma.parse_grid(ns.q_integrals, sigma.Q_INTEGRALS, "--q-integrals"),
                            rounds=ns.rounds, seconds=ns.seconds, config=config, executor=executor)
    print(sigma.report(sweep, out))
    return 0


def _counts(text: str | None, default: tuple[int, ...], flag: str) -> tuple[int, ...]:
    if text is None:
        return default
    try:
        counts = tuple(int(v) for v in text.split(","))  # an empty entry ("1,,2", "1,") is no number
    except ValueError:
        raise ConfigError(f"{flag} must be comma-separated whole numbers, got {text!r}") from None
    if any(b <= a for a, b in pairwise(counts)):
        raise ConfigError(f"{flag} must list increasing vehicle counts, got {text!r}")
    return counts


def _bench_fleet(ns: argparse.Namespace) -> int:
    from uwbquad.bench import fleet

    if ns.json:
        writable_file(ns.json, "--json")
    steps = _counts(ns.steps, fleet.STEPS, "--steps")
    sim_steps = _counts(ns.sim_steps, fleet.SIM_STEPS, "--sim-steps")
    res = fleet.run_fleet(steps, sim_steps, window=ns.window, sim_seconds=ns.sim_seconds, profile=ns.profile,
                          zenoh=not ns.no_zenoh, cfg=_config(ns.config))
    print(fleet.report(res))
    if ns.json:
        fleet.write_json(res, Path(ns.json))
    return 0


def _add_executor_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--jobs", type=positive_int, default=None,
                   help="worker processes of the local pool, or of a Dask cluster started here (default: all cores)")
    p.add_argument("--executor", choices=("local", "dask"), default=None,
                   help="where the flights run: this machine's process pool (default) or a Dask cluster "
                        "(one started here, or the one --scheduler names; pip install 'uwbquad[cluster]')")
    p.add_argument("--scheduler", metavar="tcp://HOST:8786", default=None,
                   help="a running Dask scheduler whose workers fly the flights (implies --executor dask)")


def _add_config_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE",
                   help="stack configuration (.json or .toml; see README); without it, the paper's experiment")


def _add_time_scale_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--time-scale", type=positive_scale, default=1.0, metavar="X",
                   help="bus time runs X times faster than the wall clock")


def _add_mission_start_arg(p: argparse.ArgumentParser, default: str = "now") -> None:
    p.add_argument("--mission-start", type=finite_float, default=None, metavar="BUS_S",
                   help="bus time (s) at which the mission began, shared by every process of it (uwbquad up "
                        f"passes its own); default: {default}")


def _add_epoch_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--epoch", type=finite_float, default=None, metavar="UNIX_S",
                   help="wall-clock time (s since 1970) at which bus time is 0; every process of a stack must "
                        "share it (uwbquad up passes its own start); without it bus time is Unix time, which "
                        "needs --time-scale 1")


def _add_dashboard_bind_args(p: argparse.ArgumentParser, *, only: str = "") -> None:
    from uwbquad.dashboard.gate import TOKEN_ENV

    p.add_argument("--host", default="127.0.0.1", help=f"{only}interface the dashboard binds (0.0.0.0: all; "
                   "another than loopback needs --allow-remote)")
    p.add_argument("--allow-remote", action="store_true",
                   help=f"{only}let the dashboard bind a host other machines reach; it then serves behind "
                        "a token gate (see --token), over plain HTTP: the token crosses the network in clear, "
                        "so a trusted network only, otherwise an SSH tunnel to 127.0.0.1")
    p.add_argument("--port", type=tcp_port, default=DEFAULT_DASHBOARD_PORT,
                   help=f"{only}the dashboard's HTTP port (a port another server holds is refused)")
    p.add_argument("--token", default=None, metavar="TOKEN",
                   help=f"{only}serve the dashboard behind this token (default: ${TOKEN_ENV}; with --allow-remote "
                        "and none, one is generated and the address with it printed once)")


def _dashboard_token(ns: argparse.Namespace) -> str | None:
    """--token, else $UWBQUAD_DASHBOARD_TOKEN, else a new one if --allow-remote (checked: ConfigError)."""
    from uwbquad.dashboard.gate import TOKEN_ENV, check_token, new_token

    token = ns.token or os.environ.get(TOKEN_ENV) or (new_token() if ns.allow_remote else None)
    return None if token is None else check_token(token)


def _hex_bytes(text: str) -> bytes:
    try:
        return bytes.fromhex(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not hexadecimal bytes: {text[:20]!r}") from None


def _resume_arg(text: str) -> tuple[str, bytes]:
    """HEX (the one vehicle's payload) or VEHICLE:HEX (a fleet's vehicle's)."""
    vehicle, _, data = text.rpartition(":")
    return vehicle, _hex_bytes(data)


def _resumes(items: list[tuple[str, bytes]] | None) -> bytes | dict[str, bytes] | None:
    if not items:
        return None
    if len(items) == 1 and not items[0][0]:
        return items[0][1]
    if any(not vehicle for vehicle, _ in items):
        raise ConfigError("--resume: a fleet's payloads each name their vehicle (VEHICLE:HEX)")
    vehicles = [vehicle for vehicle, _ in items]
    repeated = sorted({v for v in vehicles if vehicles.count(v) > 1})
    if repeated:
        raise ConfigError(f"--resume names {', '.join(repeated)} more than once; give one payload per vehicle")
    return dict(items)


def _add_supervision_args(p: argparse.ArgumentParser) -> None:
    # How `up` watches its children; not for people.
    p.add_argument("--ready-fd", type=nonneg_int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--parent", type=positive_int, default=None, help=argparse.SUPPRESS)
    # A restarted node's last state: HEX, or VEHICLE:HEX once per vehicle of a fleet.
    p.add_argument("--resume", type=_resume_arg, action="append", default=None, help=argparse.SUPPRESS)


def build_parser() -> argparse.ArgumentParser:
    from uwbquad.common.bus.zenoh_config import add_zenoh_args

    # --log-level is taken before or after the subcommand.
    logs = _Parser(add_help=False)
    logs.add_argument("--log-level", choices=LOG_LEVELS, default=argparse.SUPPRESS,
                      help="least severe log messages shown (default INFO)")

    def command(under: Any, name: str, **kw: Any) -> argparse.ArgumentParser:
        kw.setdefault("formatter_class", _Formatter)
        return under.add_parser(name, parents=[logs], **kw)  # type: ignore[no-any-return]

    parser = _Parser(prog="uwbquad", description=__doc__, formatter_class=_Formatter)
    parser.add_argument("--version", action="version", version=f"uwbquad {_version()}")
    parser.add_argument("--log-level", choices=LOG_LEVELS, default="INFO", help="least severe log messages shown")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = command(sub, "up", help="the whole stack on this machine: router, services, dashboard",
                       description="A zenoh router in this process and every node as its own process; prints "
                                   "the dashboard's address once it serves. Ctrl-C stops everything (exit code "
                                   "130; 0 after SIGTERM or SIGHUP; 1 if a node crashed). The zenoh options "
                                   "configure the embedded router; --connect uses a router elsewhere instead.")
    _add_config_arg(p)
    _add_time_scale_arg(p)
    _add_mission_start_arg(p, default="3 s of wall time after up starts")
    p.add_argument("--no-dashboard", action="store_true", help="run the services only")
    _add_dashboard_bind_args(p)
    p.add_argument("--machine", metavar="FILE",
                   help="a launch manifest (deploy/machines/*.toml): run only what it lists")
    _add_vehicles_arg(p)
    p.add_argument("--record", metavar="FILE.mcap", default=None,
                   help="also record every message of the vehicle (every vehicle's, for a fleet) to this MCAP "
                        "file (uwbquad record)")
    add_zenoh_args(p, default_mode="router")
    p.set_defaults(func=_cmd_up)

    p = command(sub, "run", help="one node (a service or the dashboard) on a zenoh network",
                       description="One node as a zenoh client. Without --connect it reaches the router on "
                                   f"this machine ({DEFAULT_ROUTER}); it waits, saying so, until the router "
                                   "answers. SIGINT, SIGTERM or SIGHUP stop it (exit code 0).")
    p.add_argument("service", choices=[str(n) for n in NodeName], metavar="NODE",
                   help=f"one of {', '.join(NodeName)}")
    _add_config_arg(p)
    _add_time_scale_arg(p)
    _add_epoch_arg(p)
    _add_mission_start_arg(p)
    _add_dashboard_bind_args(p, only="dashboard only: ")
    _add_vehicles_arg(p)
    _add_supervision_args(p)
    add_zenoh_args(p, default_mode="client")
    p.set_defaults(func=_cmd_run)

    p = command(sub, "dashboard", help="the web dashboard alone, against a running stack",
                       description="Same as `uwbquad run dashboard`.")
    _add_config_arg(p)
    _add_time_scale_arg(p)
    _add_epoch_arg(p)
    _add_mission_start_arg(p)
    _add_dashboard_bind_args(p)
    _add_vehicles_arg(p)
    _add_supervision_args(p)
    add_zenoh_args(p, default_mode="client")
    p.set_defaults(func=lambda ns: _cmd_run(argparse.Namespace(**vars(ns), service=str(NodeName.DASHBOARD))))

    p = command(sub, "router", help="a zenoh router (in Python)",
                       description="A zenoh router in this process, listening on tcp/0.0.0.0:7447 unless "
                                   "--listen or --zenoh-config says otherwise. --mode takes router only.")
    add_zenoh_args(p, default_mode="router")
    p.set_defaults(func=_cmd_router)

    from uwbquad.flight.recorder import COLUMN_DOCS

    columns = "\n".join(f"  {name:<11} {unit:<8} {what}" for name, (unit, what) in COLUMN_DOCS.items())
    p = command(sub, "sim", help="a headless closed-loop flight on the deterministic transport",
                       formatter_class=_RawEpilogFormatter,
                       description="Flies the four services on the deterministic transport and writes "
                                   "OUT/flight.csv (one row per estimate) and OUT/summary.json (metrics and the "
                                   "configuration flown).",
                       epilog=f"flight.csv columns (SI units, world frame ENU):\n{columns}")
    _add_config_arg(p)
    p.add_argument("--seconds", type=positive_seconds, default=60.0, help="simulated flight time, s")
    p.add_argument("--seed", type=nonneg_int, default=None, help="noise seed (default: the configuration's)")
    p.add_argument("--estimator", choices=[str(k) for k in EstimatorKind], default=None,
                   help="estimator kind (default: the configuration's)")
    _add_vehicles_arg(p)
    p.add_argument("--out", default="out/sim", metavar="DIR", help="folder for flight.csv and summary.json")
    p.add_argument("--record", metavar="FILE.mcap", default=None,
                   help="also record every message of the flight (every vehicle's, for a fleet) to this MCAP file")
    p.add_argument("--workers", type=positive_int, default=1, metavar="K",
                   help="fly a fleet in K processes, each a contiguous share of the vehicles on its own loop: the "
                        "same flights, bit for bit (not with --record)")
    p.set_defaults(func=_cmd_sim)

    p = command(sub, "record", help="record a running stack's messages to an MCAP file",
                description="Joins the zenoh network as a client and writes every message on the vehicle's keys "
                            "(every vehicle's, for a fleet: --vehicles N or [[vehicles]]; --vehicle ID for one) "
                            "to an MCAP file: the wire payloads as they are, plus Foxglove channels (poses, frame "
                            "tree, anchors and rays) and JSON channels (ranges, fixes, health, commands) that "
                            "Foxglove opens with no set-up. Ctrl-C (or SIGTERM) closes the file cleanly.")
    p.add_argument("--out", default="recording.mcap", metavar="FILE.mcap", help="the MCAP file to write")
    p.add_argument("--eager", action="store_true", help=argparse.SUPPRESS)  # up --record: join at once
    p.add_argument("--ready-fd", type=nonneg_int, default=None, help=argparse.SUPPRESS)  # up --record: joined
    _add_config_arg(p)
    _add_vehicles_arg(p)
    p.add_argument("--vehicle", default=None, metavar="ID",
                   help="record only this vehicle of the fleet (default: every vehicle, a fleet's recording)")
    _add_time_scale_arg(p)
    _add_epoch_arg(p)
    add_zenoh_args(p, default_mode="client")
    p.set_defaults(func=_cmd_record)

    p = command(sub, "replay", help="re-run the estimator on a recording (MCAP or range log) and score it",
                description="Re-publishes a recording's UWB (and IMU and command) messages with their recorded "
                            "stamps on the deterministic transport, so the estimator service re-runs on the "
                            "recorded flight; FILE is an MCAP recording of uwbquad or a range-log folder "
                            "(docs/RECORDINGS.md). Writes OUT/estimates.csv and OUT/summary.json and, where the "
                            "recording has truth, the error's RMSE, median and p95 and OUT/error.png and "
                            "OUT/trajectory.png. A range log without --config is replayed with the range "
                            "estimator tuned for real, uncalibrated radios (docs/RECORDINGS.md).")
    p.add_argument("file", metavar="FILE", help="an MCAP recording, or a range-log folder")
    p.add_argument("--estimator", choices=[str(k) for k in EstimatorKind], default=None,
                   help="estimator kind (default: the recorded one; a range log: the configuration's)")
    _add_config_arg(p)
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--time-scale", type=positive_scale, default=1.0, metavar="X",
                      help="replay X times faster than it was recorded")
    pace.add_argument("--fast", action="store_true", help="as fast as the CPU allows")
    p.add_argument("--dashboard", action="store_true", help="serve the dashboard, following the replay")
    _add_dashboard_bind_args(p, only="with --dashboard: ")
    p.add_argument("--out", default="out/replay", metavar="DIR", help="folder for the estimates, summary and plots")
    p.add_argument("--vehicle", default=None, metavar="ID",
                   help="the vehicle of a fleet's recording to replay (required for one; docs/RECORDINGS.md)")
    p.set_defaults(func=_cmd_replay)

    p = command(sub, "convert", help="convert a recording into the range-log format (docs/RECORDINGS.md)")
    conv = p.add_subparsers(dest="format", required=True, metavar="FORMAT")
    cp = command(conv, "lias", help="the LIAS-CUHKSZ planar two-way-ranging recording")
    cp.add_argument("uwb", metavar="UWB_CSV", help="UWB_dynamic_exp_*.csv")
    cp.add_argument("mocap", metavar="MOCAP_CSV", help="motion_capture_dynamic_exp_*.csv")
    cp.add_argument("--tag", type=int, choices=(0, 1, 2), default=0, help="which of the trolley's 3 tags")
    cp.add_argument("--out", required=True, metavar="DIR", help="the range-log folder to write")
    p.set_defaults(func=_cmd_convert)

    p = command(sub, "bench", help="benchmarks: perf, fleet, paper, sigma, nlos, faults")
    bench = p.add_subparsers(dest="bench", required=True, metavar="BENCH")
    bp = command(bench, "perf", help="end-to-end speeds and latencies, with ratios measured in one run")
    bp.add_argument("--json", metavar="FILE", help="also write the figures to this file")
    bp.add_argument("--quick", action="store_true", help="fewer repetitions")
    bp = command(bench, "fleet", help="how many vehicles hold real time over zenoh, and the deterministic speed of N")
    _add_config_arg(bp)
    bp.add_argument("--steps", default=None, metavar="LIST",
                    help="comma-separated vehicle counts flown over zenoh until one does not hold "
                         "(default 1,2,5,10,20,50,100)")
    bp.add_argument("--sim-steps", default=None, metavar="LIST",
                    help="comma-separated vehicle counts timed on the deterministic transport (default 1,5,10,20,50)")
    bp.add_argument("--window", type=positive_seconds, default=10.0, help="s of wall time measured per zenoh step")
    bp.add_argument("--sim-seconds", type=positive_seconds, default=10.0,
                    help="simulated s of each deterministic flight")
    bp.add_argument("--profile", action="store_true", help="also profile the deterministic 50-vehicle flight")
    bp.add_argument("--no-zenoh", action="store_true", help="the deterministic part only")
    bp.add_argument("--json", metavar="FILE", help="also write the figures to this file")
    bp = command(bench, "paper", help="reproduce Table II and Figures 4-5")
    _add_config_arg(bp)
    bp.add_argument("--seeds", type=at_least_two, default=None,
                    help="seeds 0..N-1 (default 30 on the deterministic transport, 4 on zenoh)")
    bp.add_argument("--transport", choices=("deterministic", "zenoh"), default="deterministic",
                    help="how the services meet")
    bp.add_argument("--seconds", type=positive_seconds, default=60.0, help="simulated time of each flight, s")
    bp.add_argument("--time-scale", type=positive_scale, default=4.0, metavar="X",
                    help="zenoh transport only: bus time runs X times faster than the wall clock")
    _add_executor_args(bp)
    bp.add_argument("--extra", action="store_true", help="also the extra rows (readings, delays, anti-windup)")
    bp.add_argument("--out", default="results/paper", metavar="DIR", help="folder for results.json, table.md, figures")
    bp = command(bench, "sigma", help="sweep the MCC kernel size and the integral weights on seeds disjoint "
                                        "from the evaluation (10000 and up)")
    _add_config_arg(bp)
    bp.add_argument("--seeds", type=at_least_two, default=10, help="seeds per grid point")
    bp.add_argument("--sigmas", default=None, metavar="LIST",
                    help="comma-separated sigma grid (default 0.5..1000, 12 points)")
    bp.add_argument("--q-integrals", default=None, metavar="LIST",
                    help="comma-separated q_integral grid (default 1e-6..1e-1)")
    bp.add_argument("--rounds", type=positive_int, default=2,
                    help="at most this many rounds of sigma then q_integral sweeps (stop when neither changes)")
    bp.add_argument("--seconds", type=positive_seconds, default=60.0, help="simulated time of each flight, s")
    _add_executor_args(bp)
    bp.add_argument("--out", default="results/sigma", metavar="DIR", help="folder for the sweep's results")
    bp = command(bench, "nlos", help="robust estimation: NLOS, outage, delay and ranging-schedule scenarios, "
                                       "every estimator on the same noise")
    _add_config_arg(bp)
    bp.add_argument("--seeds", type=at_least_two, default=30, help="paired seeds 0..N-1")
    bp.add_argument("--seconds", type=positive_seconds, default=60.0, help="simulated time of each flight, s")
    bp.add_argument("--only", default=None, metavar="LIST", help="comma-separated scenarios (default: all)")
    _add_executor_args(bp)
    bp.add_argument("--out", default="results/nlos", metavar="DIR", help="folder for results.json, table.md, figures")
    bp = command(bench, "faults", help="fly each fault on real zenoh under uwbquad up (kill -9 of each node, a "
                                         "router restart, all anchors lost, forged messages) against the goals")
    from uwbquad.bench.faults import FAULTS

    bp.add_argument("--only", default=None, metavar="LIST",
                    help=f"comma-separated faults (default: all): {', '.join(FAULTS)}")
    bp.add_argument("--json", metavar="FILE", help="also write the results to this file")
    p.set_defaults(func=_cmd_bench)
    return parser


class _RawEpilogFormatter(_Formatter, argparse.RawDescriptionHelpFormatter):
    """Defaults shown, and the epilog's table kept as written."""


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    ns = parser.parse_args(argv)
    logging.basicConfig(level=ns.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if ns.log_level != "DEBUG":  # the web server's per-connection chatter is for debugging
        logging.getLogger("websockets").setLevel(logging.WARNING)
    prog = " ".join(["uwbquad", ns.command, *([ns.bench] if ns.command == "bench" else [])])
    try:
        return int(ns.func(ns))
    except UwbquadError as exc:
        # zenoh appends the Rust source location of its errors: not for the person reading this.
        message = _RUST_LOCATION.sub("", str(exc))
        print(f"{prog}: error: {message}", file=sys.stderr)
        return 2
    except OSError as exc:  # a file that cannot be read or written, a socket refused
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
