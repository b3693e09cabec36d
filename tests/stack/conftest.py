"""Fixtures for stack tests: configurations in their own key namespace, a probe on the bus, waiting with deadlines."""

from __future__ import annotations

import contextlib
import threading
import uuid
from collections.abc import Iterator
from dataclasses import replace
from typing import Any

from uwbquad.common.bus.base import Bus
from uwbquad.common.bus.zenoh_bus import ZenohBus
from uwbquad.common.bus.zenoh_config import make_config
from uwbquad.common.config import StackConfig
from uwbquad.common.keys import Keys, Topic
from uwbquad.common.messages import Estimate, ServiceHealth, TruthState


def unique_config(**changes: Any) -> StackConfig:
    """The default stack under a key root no other test uses."""
    return replace(StackConfig(), root=f"test/{uuid.uuid4().hex[:12]}", **changes)


class Probe:
    """Records the latest truth, estimate and every service's health; runs in its bus's thread."""

    def __init__(self, bus: Bus) -> None:
        self.lock = threading.Lock()
        self.truth: TruthState | None = None
        self.estimate: Estimate | None = None
        self.health: dict[str, ServiceHealth] = {}
        self.truth_count = 0
        bus.subscribe(Topic.TRUTH, TruthState, self._on_truth)
        bus.subscribe(Topic.ESTIMATE, Estimate, self._on_estimate)
        bus.subscribe(Topic.HEALTH, ServiceHealth, self._on_health, service="*")

    def _on_truth(self, m: TruthState) -> None:
        with self.lock:
            self.truth = m
            self.truth_count += 1

    def _on_estimate(self, m: Estimate) -> None:
        with self.lock:
            self.estimate = m

    def _on_health(self, m: ServiceHealth) -> None:
        with self.lock:
            self.health[m.service] = m


@contextlib.contextmanager
def probe_on(endpoint: str, cfg: StackConfig, time_scale: float, epoch: float) -> Iterator[Probe]:
    """A Probe on its own client session to the router at `endpoint`, spinning in a thread."""
    conf = make_config(mode="client", connect=[endpoint], wait_for_router=True)
    with ZenohBus("probe", Keys(cfg.root, cfg.vehicle), conf=conf, time_scale=time_scale, epoch=epoch) as bus:
        probe = Probe(bus)
        stop = threading.Event()
        spinner = threading.Thread(target=bus.spin, args=(stop,), daemon=True)
        spinner.start()
        try:
            yield probe
        finally:
            stop.set()
            bus.stop()
            spinner.join(5)


def horizontal_error(probe: Probe, reference: tuple[float, float]) -> float:
    t = probe.truth
    if t is None:
        return float("inf")
    return float(((t.position[0] - reference[0]) ** 2 + (t.position[1] - reference[1]) ** 2) ** 0.5)
