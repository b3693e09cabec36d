"""The service graph of one vehicle: which services exist and how each is built on a bus.

Used by the deterministic simulation, the in-process zenoh stack, `uwbquad run` and `uwbquad up`, so
every way of running builds the services the same way from the same StackConfig.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from uwbquad.common.bus.base import Bus
from uwbquad.common.config import StackConfig
from uwbquad.common.errors import ConfigError
from uwbquad.common.vocabulary import ServiceName

SERVICE_NAMES: tuple[str, ...] = tuple(ServiceName)

# Independent random streams, one per noise source, derived from (seed, stream index) so a service
# gets the same stream whether it runs in-process, as a process, or on another machine.
_STREAMS = {"plant": 0, "imu": 1, "uwb": 2}


def stream(seed: int, name: str) -> np.random.Generator:
    """The random stream `name` ("plant", "imu", "uwb") of run `seed`."""
    return np.random.default_rng(np.random.SeedSequence([seed, _STREAMS[name]]))


def build_service(name: str, bus: Bus, cfg: StackConfig) -> Any:
    """Construct service `name` on `bus`; it subscribes and schedules its timers at once."""
    # Imported here: each process imports only the service it runs.
    if name == "plant":
        from uwbquad.services.plant.service import PlantService

        return PlantService(bus, cfg.plant, stream(cfg.seed, "plant"), stream(cfg.seed, "imu"),
                            u_max=cfg.controller.u_max)
    if name == "uwb":
        from uwbquad.services.uwb.service import UwbService

        return UwbService(bus, cfg.uwb, stream(cfg.seed, "uwb"))
    if name == "estimator":
        from uwbquad.services.estimator.service import EstimatorService

        return EstimatorService(bus, cfg.estimator, cfg.plant.vehicle, u_max=cfg.controller.u_max)
    if name == "controller":
        from uwbquad.services.controller.service import ControllerService

        return ControllerService(bus, cfg.controller, cfg.plant.vehicle, room=cfg.room_box,
                                 position_timeout=cfg.estimator.position_timeout)
    raise ConfigError(f"unknown service {name!r}; services are {SERVICE_NAMES}")
