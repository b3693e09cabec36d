"""Plant service: truth dynamics and the IMU emulator on the bus."""

from __future__ import annotations

import logging

import numpy as np

from common.bus.base import Bus
from common.config import PlantConfig
from common.keys import Topic
from common.messages import Command, ImuSample, TruthState
from services.plant.core import PlantCore

log = logging.getLogger(__name__)


class PlantService:
    """Applies the latest command (zero-order hold) and publishes truth and IMU at cfg.rate_hz."""

    def __init__(self, bus: Bus, cfg: PlantConfig, rng: np.random.Generator, imu_rng: np.random.Generator):
        self.bus = bus
        self.core = PlantCore(cfg, rng, imu_rng=imu_rng, t0=bus.now())
        self.u = np.zeros(3)
        bus.subscribe(Topic.CMD, Command, self._on_cmd)
        bus.every(1.0 / cfg.rate_hz, self._tick)

    def _on_cmd(self, cmd: Command) -> None:
        self.u = np.asarray(cmd.u)

    def _tick(self, t: float) -> None:
        self.core.step(t, self.u)
        truth = self.core.truth()
        imu = self.core.imu()
        self.bus.publish(Topic.TRUTH, TruthState(
            stamp=t, position=truth.position.tolist(), velocity=truth.velocity.tolist(),
            attitude=truth.attitude.tolist(), rates=truth.rates.tolist()))
        self.bus.publish(Topic.IMU, ImuSample(stamp=t, attitude=imu.attitude.tolist(), rates=imu.rates.tolist()))
