"""Plant service: truth dynamics and the IMU emulator on the bus."""

from __future__ import annotations

import logging

import numpy as np

from uwbquad.common.bus.base import Bus
from uwbquad.common.config import DEFAULT_U_MAX, PlantConfig
from uwbquad.common.keys import Topic
from uwbquad.common.messages import Command, ImuSample, TruthState
from uwbquad.common.model import saturate
from uwbquad.services.plant.core import PlantCore

log = logging.getLogger(__name__)



class PlantService:
    """Publishes truth and IMU at cfg.rate_hz, the core holding the latest command; the core's
    failsafe (PlantCore) levels off after cfg.cmd_timeout without a command. The truth starts at rest
    at the mission start (built later, e.g. restarted: at the last whole period of mission time) and
    ticks at whole periods of mission time. A command beyond `u_max` (the controller's saturation,
    [rad, rad, rad/s]) is clipped to it and counted ("cmd/clipped"): only the controller may command,
    and it never exceeds its own limit."""

    def __init__(self, bus: Bus, cfg: PlantConfig, rng: np.random.Generator, imu_rng: np.random.Generator,
                 *, u_max: tuple[float, float, float] = DEFAULT_U_MAX):
        self.bus = bus
        self.cfg = cfg
        self.u_max = np.asarray(u_max, dtype=float)
        period = 1.0 / cfg.rate_hz
        first = bus.mission_tick(period)
        self.core = PlantCore(cfg, rng, imu_rng=imu_rng, t0=first - period)
        bus.subscribe(Topic.CMD, Command, self._on_cmd)
        bus.every(period, self._tick, start=first)

    def resume(self, truth: TruthState) -> None:
        """Start from `truth` (the last one a previous instance published) instead of the initial rest;
        call before the first tick. `uwbquad up` hands a restarted plant its last truth this way."""
        self.core.resume(np.asarray(truth.position), np.asarray(truth.velocity), np.asarray(truth.attitude),
                         np.asarray(truth.rates))
        log.warning("resuming from the truth of t = %.2f s at (%.2f, %.2f) m", truth.stamp, *truth.position[:2])

    def _on_cmd(self, cmd: Command) -> None:
        u = saturate(np.asarray(cmd.u), self.u_max)
        if (u != cmd.u).any():
            self.bus.refuse(Topic.CMD, "clipped", f"u {cmd.u} beyond u_max {self.u_max.tolist()} (boot {cmd.boot})")
        self.core.command(self.bus.now(), u)

    def _tick(self, t: float) -> None:
        self.core.advance(t)
        position, velocity, attitude, rates = self.core.truth_lists()
        imu_attitude, imu_rates = self.core.imu_lists()
        self.bus.publish(Topic.TRUTH, TruthState(stamp=t, position=position, velocity=velocity, attitude=attitude,
                                                 rates=rates))
        self.bus.publish(Topic.IMU, ImuSample(stamp=t, attitude=imu_attitude, rates=imu_rates))
