"""The `uwbquad` command line."""

from __future__ import annotations

import argparse
import logging
import sys
from dataclasses import replace
from pathlib import Path

from uwbquad.common.config import StackConfig, load_config
from uwbquad.common.errors import UwbquadError
from uwbquad.common.vocabulary import EstimatorKind, NodeName, ServiceName

SERVICE_NAMES = tuple(str(s) for s in ServiceName)
SERVICE_CHOICES = tuple(str(n) for n in NodeName)


def _config(path: str | None) -> StackConfig:
    return load_config(path) if path else StackConfig()


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="stack configuration (.json or .toml); defaults reproduce the paper")


def _add_realtime_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--time-scale", type=float, default=1.0,
                   help="bus time runs this many times faster than the wall clock (default 1)")


def _cmd_up(ns: argparse.Namespace) -> int:
    from uwbquad.app.launcher import up
    from uwbquad.app.manifest import MachineManifest, load_manifest

    if ns.machine:
        machine = load_manifest(ns.machine)
        config = ns.config or machine.config or None
    else:
        machine = MachineManifest(
            name="this machine", services=SERVICE_NAMES, router_listen=ns.listen, dashboard=not ns.no_dashboard,
            dashboard_host=ns.dashboard_host, dashboard_port=ns.dashboard_port, time_scale=ns.time_scale)
        config = ns.config
    cfg = _config(config)
    return up(cfg, Path(config).resolve() if config else None, machine)


def _cmd_run(ns: argparse.Namespace) -> int:
    from uwbquad.app.launcher import run_service
    from uwbquad.common.bus.zenoh_config import config_from_args

    run_service(ns.service, _config(ns.config), config_from_args(ns), time_scale=ns.time_scale, epoch=ns.epoch,
                dashboard_bind=(ns.host, ns.port))
    return 0


def _cmd_router(ns: argparse.Namespace) -> int:
    from uwbquad.app.launcher import run_router
    from uwbquad.common.bus.zenoh_config import config_from_args

    if not ns.listen:
        ns.listen = ["tcp/0.0.0.0:7447"]
    ns.mode = "router"
    run_router(config_from_args(ns))
    return 0


def _cmd_sim(ns: argparse.Namespace) -> int:
    import json

    from uwbquad.flight.sim import simulate, write_outputs

    cfg = _config(ns.config)
    if ns.seed is not None:
        cfg = replace(cfg, seed=ns.seed)
    if ns.estimator is not None:
        cfg = replace(cfg, estimator=replace(cfg.estimator, kind=ns.estimator))
    result = simulate(cfg, ns.seconds)
    out = Path(ns.out)
    write_outputs(result, out, cfg, ns.seconds)
    shown = {k: v for k, v in result.summary.items() if k != "dropped"}
    print(json.dumps(shown, indent=2, sort_keys=True))
    print(f"wrote {out / 'flight.csv'} and {out / 'summary.json'}")
    return 0


def _cmd_bench(ns: argparse.Namespace) -> int:
    if ns.bench == "perf":
        from uwbquad.bench.perf import report, run_perf

        print(report(run_perf(ns.quick, Path(ns.json) if ns.json else None)))
        return 0
    from uwbquad.bench.montecarlo import Transport, default_jobs

    jobs = ns.jobs if ns.jobs is not None else default_jobs()
    out = Path(ns.out)
    config = load_config(ns.config) if ns.config else None
    if ns.bench == "paper":
        from uwbquad.bench import paper

        transport = Transport(ns.transport)
        seeds = ns.seeds if ns.seeds is not None else paper.default_seeds(transport)
        res = paper.run_paper(seeds, transport, ns.extra, out, jobs, seconds=ns.seconds, time_scale=ns.time_scale,
                              config=config)
        print(paper.report(res, out))
        return 0
    from uwbquad.bench import sigma

    sweep = sigma.run_sigma(ns.seeds, out, jobs, sigmas=sigma.parse_grid(ns.sigmas, sigma.SIGMAS, "--sigmas"),
                            q_integrals=sigma.parse_grid(ns.q_integrals, sigma.Q_INTEGRALS, "--q-integrals"),
                            rounds=ns.rounds, seconds=ns.seconds, config=config)
    print(sigma.report(sweep, out))
    return 0


def build_parser() -> argparse.ArgumentParser:
    from uwbquad.common.bus.zenoh_config import add_zenoh_args

    parser = argparse.ArgumentParser(prog="uwbquad", description=__doc__)
    parser.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("up", help="the whole stack on this machine: router, services, dashboard")
    _add_config_args(p)
    _add_realtime_args(p)
    p.add_argument("--listen", default="tcp/127.0.0.1:7447", help="the embedded router's endpoint")
    p.add_argument("--no-dashboard", action="store_true")
    p.add_argument("--dashboard-host", default="127.0.0.1", help="interface the dashboard binds (default loopback)")
    p.add_argument("--dashboard-port", type=int, default=8080)
    p.add_argument("--machine", help="a launch manifest (deploy/machines/*.toml): run only what it lists")
    p.set_defaults(func=_cmd_up)

    p = sub.add_parser("run", help="one service on a zenoh network")
    p.add_argument("service", choices=SERVICE_CHOICES)
    _add_config_args(p)
    _add_realtime_args(p)
    p.add_argument("--epoch", type=float, default=None,
                   help="wall-clock time (s since 1970) at which bus time is 0; every process of a stack must "
                        "share it (uwbquad up passes its own start); default 0, i.e. Unix time, which needs "
                        "--time-scale 1")
    p.add_argument("--host", default="127.0.0.1", help="dashboard only: interface to bind")
    p.add_argument("--port", type=int, default=8080, help="dashboard only: HTTP port")
    add_zenoh_args(p, default_mode="client")
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser("dashboard", help="the web dashboard alone, against a running stack")
    _add_config_args(p)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8080)
    p.add_argument("--epoch", type=float, default=None, help="as for run")
    _add_realtime_args(p)
    add_zenoh_args(p, default_mode="client")
    p.set_defaults(func=lambda ns: _cmd_run(argparse.Namespace(**vars(ns), service="dashboard")))

    p = sub.add_parser("router", help="a zenoh router (in Python)")
    add_zenoh_args(p, default_mode="router")
    p.set_defaults(func=_cmd_router)

    p = sub.add_parser("sim", help="a headless closed-loop flight on the deterministic transport")
    _add_config_args(p)
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--estimator", choices=[str(k) for k in EstimatorKind], default=None)
    p.add_argument("--out", default="out/sim")
    p.set_defaults(func=_cmd_sim)

    p = sub.add_parser("bench", help="benchmarks: perf, paper, sigma")
    bench = p.add_subparsers(dest="bench", required=True)
    bp = bench.add_parser("perf", help="per-step costs and latencies, with ratios measured in one run")
    bp.add_argument("--json", help="also write the figures to this file")
    bp.add_argument("--quick", action="store_true", help="fewer repetitions")
    bp = bench.add_parser("paper", help="reproduce Table II and Figures 4-5")
    _add_config_args(bp)
    bp.add_argument("--seeds", type=int, default=None,
                    help="seeds 0..N-1 (default 30 on the deterministic transport, 4 on zenoh)")
    bp.add_argument("--transport", choices=("deterministic", "zenoh"), default="deterministic")
    bp.add_argument("--seconds", type=float, default=60.0)
    bp.add_argument("--time-scale", type=float, default=4.0, help="zenoh transport only")
    bp.add_argument("--jobs", type=int, default=None, help="worker processes (default: all cores)")
    bp.add_argument("--extra", action="store_true", help="also the extra rows (readings, delays, anti-windup)")
    bp.add_argument("--out", default="results/paper")
    bp = bench.add_parser("sigma", help="sweep the MCC kernel size and the integral weights on seeds disjoint "
                                        "from the evaluation (10000 and up)")
    _add_config_args(bp)
    bp.add_argument("--seeds", type=int, default=10)
    bp.add_argument("--sigmas", default=None, help="comma-separated sigma grid (default 0.5..1000, 12 points)")
    bp.add_argument("--q-integrals", default=None, help="comma-separated q_integral grid (default 1e-6..1e-1)")
    bp.add_argument("--rounds", type=int, default=2,
                    help="at most this many rounds of sigma then q_integral sweeps (stop when neither changes)")
    bp.add_argument("--seconds", type=float, default=60.0)
    bp.add_argument("--jobs", type=int, default=None)
    bp.add_argument("--out", default="results/sigma")
    p.set_defaults(func=_cmd_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    ns = parser.parse_args(argv)
    logging.basicConfig(level=ns.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return int(ns.func(ns))
    except UwbquadError as exc:
        print(f"uwbquad: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
