"""Plant service: truth dynamics and the IMU emulator on the bus."""

from __future__ import annotations

import logging

import numpy as np

from uwbquad.common.bus.base import Bus
from uwbquad.common.config import PlantConfig
from uwbquad.common.keys import Topic
from uwbquad.common.messages import Command, ImuSample, TruthState
from uwbquad.services.plant.core import PlantCore

log = logging.getLogger(__name__)


_LEVEL = np.zeros(3)


class PlantService:
    """Applies the latest command (zero-order hold) and publishes truth and IMU at cfg.rate_hz.
    Like the autopilot's SDK failsafe, a command older than cfg.cmd_timeout is replaced by level
    attitude and zero yaw rate until commands resume."""

    def __init__(self, bus: Bus, cfg: PlantConfig, rng: np.random.Generator, imu_rng: np.random.Generator):
        self.bus = bus
        self.cfg = cfg
        self.core = PlantCore(cfg, rng, imu_rng=imu_rng, t0=bus.now())
        self.u = _LEVEL
        self.cmd_time = bus.now()
        self.failsafe = False
        bus.subscribe(Topic.CMD, Command, self._on_cmd)
        bus.every(1.0 / cfg.rate_hz, self._tick)

    def _on_cmd(self, cmd: Command) -> None:
        self.u = np.asarray(cmd.u)
        self.cmd_time = self.bus.now()
        if self.failsafe:
            log.info("commands resumed")
            self.failsafe = False

    def _tick(self, t: float) -> None:
        if not self.failsafe and t - self.cmd_time > self.cfg.cmd_timeout:
            log.warning("no command for %.1f s: levelling off", t - self.cmd_time)
            self.failsafe = True
        self.core.step(t, _LEVEL if self.failsafe else self.u)
        position, velocity, attitude, rates = self.core.truth_lists()
        imu_attitude, imu_rates = self.core.imu_lists()
        self.bus.publish(Topic.TRUTH, TruthState(stamp=t, position=position, velocity=velocity, attitude=attitude,
                                                 rates=rates))
        self.bus.publish(Topic.IMU, ImuSample(stamp=t, attitude=imu_attitude, rates=imu_rates))
