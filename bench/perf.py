"""`uwbquad bench perf`: per-step costs and latencies, each compared with its reference in the same run.

- one MCC-KF, KF and gated-KF predict+update against filterpy's KalmanFilter predict+update, on the same
  10-state, 5-measurement data;
- one multilateration with 6 anchors;
- chain latency over zenoh, services as separate processes through a router: from a UWB fix's stamp to the
  command computed from it arriving at a subscriber beside the plant, next to one raw zenoh hop
  (200-byte messages, publisher and subscriber in separate processes through the same kind of router);
- deterministic-mode speed: simulated seconds per wall second for a 60 s flight of the full graph.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import subprocess
import sys
import threading
import time
import timeit
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from uwbquad.common.config import EstimatorConfig, StackConfig, UwbConfig
from uwbquad.common.vocabulary import EstimatorKind

GOAL_MCC_VS_FILTERPY = 0.3
GOAL_MULTILATERATION_US = 50.0
GOAL_CHAIN_VS_HOP_P99 = 5.0
GOAL_SIM_SPEED = 100.0


def _per_call_us(fn: Callable[[], object], number: int, repeat: int) -> float:
    """Median over `repeat` batches of the mean time of one call, in microseconds."""
    times = timeit.repeat(fn, number=number, repeat=repeat)
    return statistics.median(times) / number * 1e6


def _estimator_data(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """n (u, y) pairs around the paper's hover, with 5% zero fixes."""
    u = rng.normal(0.0, 0.05, size=(n, 3))
    y = np.column_stack([rng.normal(0, 0.01, n), rng.normal(0, 0.01, n), rng.normal(0, 0.01, n),
                         rng.normal(2.0, 0.05, n), rng.normal(4.0, 0.05, n)])
    y[rng.random(n) < 0.05, 3:] = 0.0
    return u, y


def bench_estimators(number: int, repeat: int) -> dict[str, float]:
    from filterpy.kalman import KalmanFilter as FilterpyKF

    from uwbquad.common.model import measurement_matrix
    from uwbquad.services.estimator.core import EstimatorCore
    from uwbquad.services.estimator.filters import (
        GatedKalmanFilter,
        KalmanFilter,
        LinearModel,
        MccKalmanFilter,
    )

    cfg = EstimatorConfig(kind=EstimatorKind.MCC_KF)  # the paper's filters (the stack default is range_mcc)
    core = EstimatorCore(cfg)
    model: LinearModel = core.model
    u, y = _estimator_data(number, np.random.default_rng(0))
    x0 = np.array(cfg.initial_state)
    P0 = cfg.p0 * np.eye(10)
    out: dict[str, float] = {}

    def ours(filt: KalmanFilter) -> Callable[[], None]:
        belief = [x0.copy(), P0.copy()]
        counter = [0]

        def step() -> None:
            k = counter[0] % number
            belief[0], belief[1], _ = filt.step(belief[0], belief[1], u[k], y[k])
            counter[0] = k + 1
        return step

    # The compiled kernel is retired: every filter is the numpy one (mcc_kf_numpy_* repeat mcc_kf_*).
    mcc, kf = MccKalmanFilter(model, cfg.sigma), KalmanFilter(model)
    gated = GatedKalmanFilter(model, cfg.gate_probability)
    mcc_numpy = MccKalmanFilter(model, cfg.sigma)
    out["compiled_kernel"] = 0.0
    out["mcc_kf_step_us"] = _per_call_us(ours(mcc), number, repeat)
    out["kf_step_us"] = _per_call_us(ours(kf), number, repeat)
    out["gated_kf_step_us"] = _per_call_us(ours(gated), number, repeat)
    out["mcc_kf_numpy_step_us"] = _per_call_us(ours(mcc_numpy), number, repeat)

    fp = FilterpyKF(dim_x=10, dim_z=5, dim_u=3)
    fp.F, fp.B, fp.H = np.array(model.Phi), np.array(model.Gamma), measurement_matrix()
    fp.Q, fp.R = np.array(model.Q), np.array(model.R)
    fp.x, fp.P = x0.reshape(10, 1).copy(), P0.copy()
    counter = [0]

    def filterpy_step() -> None:
        k = counter[0] % number
        fp.predict(u=u[k].reshape(3, 1))
        fp.update(y[k].reshape(5, 1))
        counter[0] = k + 1

    out["filterpy_kf_step_us"] = _per_call_us(filterpy_step, number, repeat)
    out["mcc_kf_vs_filterpy"] = out["mcc_kf_step_us"] / out["filterpy_kf_step_us"]
    out["kf_vs_filterpy"] = out["kf_step_us"] / out["filterpy_kf_step_us"]
    out["mcc_kf_numpy_vs_filterpy"] = out["mcc_kf_numpy_step_us"] / out["filterpy_kf_step_us"]
    return out


def bench_multilateration(number: int, repeat: int) -> dict[str, float]:
    from uwbquad.services.uwb.multilateration import Multilaterator

    anchors = np.array([a.position for a in UwbConfig().anchors])
    rng = np.random.default_rng(1)
    tag = np.array([2.0, 4.0, 1.0])
    ranges = np.linalg.norm(anchors - tag, axis=1)[None, :] + rng.normal(0, 0.05, size=(number, len(anchors)))
    valid = np.ones(len(anchors), dtype=bool)
    solver = Multilaterator(anchors, "3d")
    counter = [0]

    def solve() -> None:
        k = counter[0] % number
        solver.solve(ranges[k], valid)
        counter[0] = k + 1

    return {"multilateration_us": _per_call_us(solve, number, repeat), "anchors": float(len(anchors))}


def bench_sim_speed(seconds: float = 60.0) -> dict[str, float]:
    from uwbquad.flight.sim import simulate

    simulate(StackConfig(), 1.0)  # imports and first-call costs out of the measurement
    t0 = time.perf_counter()
    simulate(StackConfig(), seconds)
    wall = time.perf_counter() - t0
    return {"sim_seconds": seconds, "sim_wall_s": wall, "sim_speed": seconds / wall}


def _percentiles(samples: list[float]) -> dict[str, float]:
    a = np.array(samples) * 1e6
    return {"median_us": float(np.median(a)), "p99_us": float(np.percentile(a, 99)), "n": float(len(a))}


_HOP_PUBLISHER = """
import sys, time, struct, zenoh
from uwbquad.common.bus.zenoh_config import make_config
conf = make_config(mode="client", connect=[sys.argv[1]], wait_for_router=True)
with zenoh.open(conf) as s:
    pub = s.declare_publisher(sys.argv[2], congestion_control=zenoh.CongestionControl.BLOCK)
    time.sleep(1.0)
    for i in range(int(sys.argv[3])):
        pub.put(struct.pack("<d", time.time()) + bytes(192))
        time.sleep(0.01)
"""


def bench_raw_hop(endpoint: str, key: str, count: int) -> dict[str, float]:
    """One zenoh hop between two processes through the router at `endpoint`."""
    import struct

    import zenoh

    from uwbquad.common.bus.zenoh_config import make_config

    latencies: list[float] = []
    done = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        latencies.append(time.time() - struct.unpack("<d", bytes(sample.payload.to_bytes())[:8])[0])
        if len(latencies) >= count:
            done.set()

    with zenoh.open(make_config(mode="client", connect=[endpoint])) as session:
        sub = session.declare_subscriber(key, on_sample)
        proc = subprocess.Popen([sys.executable, "-c", _HOP_PUBLISHER, endpoint, key, str(count)])
        done.wait(timeout=count * 0.01 + 30)
        proc.wait(timeout=30)
        sub.undeclare()
    return _percentiles(latencies)


def bench_chain(seconds: float) -> dict[str, Any]:
    """Services as processes through a router; fix stamp -> command arrival, at time scale 1."""
    from uwbquad.common.bus.zenoh_bus import ZenohBus
    from uwbquad.common.bus.zenoh_config import make_config
    from uwbquad.common.keys import Keys, Topic
    from uwbquad.common.messages import Command
    from uwbquad.flight.inprocess import free_tcp_port
    from uwbquad.services.graph import SERVICE_NAMES

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    root = f"bench/{int(time.time())}"
    cfg_path = Path(f"/tmp/uwbquad-bench-{int(time.time())}.json")
    cfg_path.write_text(json.dumps({"root": root}))
    epoch = time.time()
    base = [sys.executable, "-m", "uwbquad.app.cli", "--log-level", "WARNING"]
    router = subprocess.Popen([*base, "router", "--listen", endpoint])
    procs = [subprocess.Popen([*base, "run", name, "--connect", endpoint, "--config", str(cfg_path),
                               "--epoch", repr(epoch)]) for name in SERVICE_NAMES]
    latencies: list[float] = []
    try:
        conf = make_config(mode="client", connect=[endpoint], wait_for_router=True)
        with ZenohBus("bench", Keys(root, "uav0"), conf=conf, epoch=epoch) as bus:
            def on_cmd(cmd: Command) -> None:
                if cmd.fix_stamp >= 0 and bus.now() > 5.0:  # after start-up transients
                    latencies.append(bus.now() - cmd.fix_stamp)
            bus.subscribe(Topic.CMD, Command, on_cmd)
            stop = threading.Event()
            threading.Timer(seconds + 5.0, stop.set).start()
            bus.spin(stop)
        hop = bench_raw_hop(endpoint, f"{root}/rawhop", 1000)
    finally:
        for p in (*procs, router):
            p.terminate()
        for p in (*procs, router):
            p.wait(timeout=10)
        cfg_path.unlink(missing_ok=True)
    chain = _percentiles(latencies)
    return {"chain": chain, "raw_hop": hop,
            "chain_p99_vs_hop_p99": chain["p99_us"] / hop["p99_us"] if hop["p99_us"] > 0 else math.nan}


def main(ns: argparse.Namespace) -> int:
    quick = bool(getattr(ns, "quick", False))
    number, repeat = (300, 5) if quick else (2000, 9)
    results: dict[str, Any] = {}
    print("estimator steps (10 states, 5 measurements), median of batch means:", flush=True)
    est = bench_estimators(number, repeat)
    results["estimators"] = est
    print(f"  MCC-KF {est['mcc_kf_step_us']:.1f} us   KF {est['kf_step_us']:.1f} us   "
          f"gated KF {est['gated_kf_step_us']:.1f} us   filterpy KF {est['filterpy_kf_step_us']:.1f} us")
    print(f"  MCC-KF / filterpy = {est['mcc_kf_vs_filterpy']:.2f} (goal <= {GOAL_MCC_VS_FILTERPY})   "
          f"KF / filterpy = {est['kf_vs_filterpy']:.2f}   "
          f"({'compiled kernel' if est['compiled_kernel'] else 'numpy path: kernel not built'})")
    print(f"  MCC-KF numpy path {est['mcc_kf_numpy_step_us']:.1f} us = "
          f"{est['mcc_kf_numpy_vs_filterpy']:.2f} x filterpy", flush=True)
    ml = bench_multilateration(number, repeat)
    results["multilateration"] = ml
    print(f"multilateration, {int(ml['anchors'])} anchors, 3D: {ml['multilateration_us']:.1f} us "
          f"(goal < {GOAL_MULTILATERATION_US:.0f} us)", flush=True)
    sim = bench_sim_speed()
    results["deterministic"] = sim
    print(f"deterministic 60 s flight: {sim['sim_wall_s']:.2f} s wall = {sim['sim_speed']:.0f} simulated s per s "
          f"(goal >= {GOAL_SIM_SPEED:.0f})", flush=True)
    chain = bench_chain(10.0 if quick else 30.0)
    results["zenoh"] = chain
    c, h = chain["chain"], chain["raw_hop"]
    print(f"chain fix -> estimate -> cmd over zenoh processes: median {c['median_us']:.0f} us, "
          f"p99 {c['p99_us']:.0f} us (n={int(c['n'])})")
    print(f"raw zenoh hop through the router: median {h['median_us']:.0f} us, p99 {h['p99_us']:.0f} us "
          f"(n={int(h['n'])})")
    print(f"chain p99 / hop p99 = {chain['chain_p99_vs_hop_p99']:.1f} (goal <= {GOAL_CHAIN_VS_HOP_P99:.0f})")
    if getattr(ns, "json", None):
        Path(ns.json).parent.mkdir(parents=True, exist_ok=True)
        Path(ns.json).write_text(json.dumps(results, indent=2, sort_keys=True))
        print(f"wrote {ns.json}")
    return 0
