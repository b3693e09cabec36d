"""Issue 9, reproductions 6 and 7 at full size (slow; no timed assertions): 300k valid fixes with
fresh boot ids, and one 100k-anchor layout, against the receive path. Prints what they cost
(`pytest -s -m slow tests/stack/test_trust_memory.py`); on the main before the fix the boots took
+56 MB and the layout +66 MB and 0.2 s in the dashboard's state alone."""

from __future__ import annotations

import time

import msgpack
import pytest

from uwbquad.common.bus.base import MAX_PUBLISHERS
from uwbquad.common.bus.sim_bus import SimLoop
from uwbquad.common.config import StackConfig
from uwbquad.common.keys import Keys, Topic
from uwbquad.common.messages import SCHEMA_VERSION, UwbFix
from uwbquad.dashboard.state import DashboardState

KEYS = Keys("test", "uav0")
pytestmark = pytest.mark.slow


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


def test_300k_fresh_boot_ids_leave_the_sequence_state_bounded() -> None:
    n = 300_000
    loop = SimLoop(0)
    bus = loop.bus("estimator", KEYS)
    got: list[int] = [0]
    bus.subscribe(Topic.FIX, UwbFix, lambda m: got.__setitem__(0, got[0] + 1))
    body = {"t": "fix", "v": SCHEMA_VERSION, "stamp": 0.0, "seq": 5, "position": [1.0, 2.0, 3.0],
            "n_used": 4, "residual_rms": 0.01, "filtered": False}
    base, t0 = rss_mb(), time.perf_counter()
    for boot in range(1, n + 1):
        body["boot"] = boot
        loop.inject(Topic.FIX, msgpack.packb(body, use_bin_type=True))
        if boot % 1000 == 0:
            loop.run_until(0.0)
    loop.run_until(0.0)
    grown = rss_mb() - base
    print(f"\n{n} fresh boots: {time.perf_counter() - t0:.1f} s, RSS +{grown:.1f} MB")
    sub = next(s for s in bus._subs if s.topic == Topic.FIX.value)
    assert got[0] == n and len(sub.publishers) == MAX_PUBLISHERS
    assert bus.drop_counts() == {"uwb/fix/publisher_evicted": n - MAX_PUBLISHERS}
    assert grown < 20.0


def test_a_100k_anchor_layout_costs_the_dashboard_nothing() -> None:
    n = 100_000
    body = {"t": "anchors", "v": SCHEMA_VERSION, "stamp": 0.0, "seq": 0, "boot": 1,
            "anchor_ids": list(range(n)), "positions": [float(i % 7) for i in range(3 * n)],
            "occluded": [False] * n, "nlos_bias": [0.6] * n, "nlos_spread": [0.3] * n,
            "nlos_dropout": [0.3] * n, "heavy_tail": [False] * n}
    payload = msgpack.packb(body, use_bin_type=True)
    loop = SimLoop(0)
    bus = loop.bus("dashboard", KEYS)
    state = DashboardState(StackConfig(), mission_start=0.0)
    state.attach(bus)
    base, t0 = rss_mb(), time.perf_counter()
    loop.inject(Topic.ANCHORS, payload)
    loop.run_until(0.0)
    state.take_layout_update(0.0)
    state.scene_frame()
    grown = rss_mb() - base
    print(f"\n{len(payload) / 1e6:.1f} MB layout: {time.perf_counter() - t0:.3f} s, RSS +{grown:.1f} MB")
    assert bus.drop_counts() == {"uwb/anchors/oversize": 1}
    assert len(state.anchor_positions) == len(StackConfig().uwb.anchors)
    assert grown < 20.0
