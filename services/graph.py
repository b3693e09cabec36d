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
# "uwb_anchors" is the anchors' own (their TDoA clock errors): shared by the fleet, drawn for vehicle 0.
_STREAMS = {"plant": 0, "imu": 1, "uwb": 2, "uwb_anchors": 3}


def stream(seed: int, name: str, vehicle: int = 0) -> np.random.Generator:
    """The random stream `name` ("plant", "imu", "uwb", "uwb_anchors") of run `seed` for vehicle
    `vehicle` of a fleet (its index in StackConfig.fleet()). Vehicle 0 draws the one-vehicle stream, so
    it flies exactly as the same configuration flown alone; vehicle k > 0 gets the independent stream
    (seed, index, k). A stream of the anchors, which every vehicle sees, is asked for as vehicle 0."""
    entropy = [seed, _STREAMS[name]] if vehicle == 0 else [seed, _STREAMS[name], vehicle]
    return np.random.default_rng(np.random.SeedSequence(entropy))


def link_seed(seed: int, vehicle: int = 0) -> int:
    """The seed of vehicle `vehicle`'s link Generators (common.bus.links): `seed` for vehicle 0, as a
    one-vehicle stack seeds them; for vehicle k > 0 a number drawn from (seed, k), so fleets do not
    share their link noise."""
    if vehicle == 0:
        return seed
    return int(np.random.SeedSequence([seed, vehicle]).generate_state(1)[0])


def build_service(name: str, bus: Bus, cfg: StackConfig, *, vehicle: int = 0, fleet: int = 1) -> Any:
    """Construct service `name` on `bus`; it subscribes and schedules its timers at once. `cfg` is
    one vehicle's (StackConfig.fleet()); `vehicle` its index among the `fleet` vehicles of the bus,
    which picks its random streams (`stream`) and its two-way ranging slot (UwbService)."""
    if not 0 <= vehicle < fleet:
        raise ConfigError(f"vehicle index {vehicle} is not among the fleet's {fleet} vehicles")
    # Imported here: each process imports only the service it runs.
    if name == "plant":
        from uwbquad.services.plant.service import PlantService

        return PlantService(bus, cfg.plant, stream(cfg.seed, "plant", vehicle), stream(cfg.seed, "imu", vehicle),
                            u_max=cfg.controller.u_max)
    if name == "uwb":
        from uwbquad.services.uwb.service import UwbService

        return UwbService(bus, cfg.uwb, stream(cfg.seed, "uwb", vehicle), tag=vehicle, tags=fleet,
                          anchor_rng=stream(cfg.seed, "uwb_anchors"))
    if name == "estimator":
        from uwbquad.services.estimator.service import EstimatorService

        return EstimatorService(bus, cfg.estimator, cfg.plant.vehicle, u_max=cfg.controller.u_max)
    if name == "controller":
        from uwbquad.services.controller.service import ControllerService

        return ControllerService(bus, cfg.controller, cfg.plant.vehicle, room=cfg.room_box,
                                 position_timeout=cfg.estimator.position_timeout,
                                 weight_timeout=cfg.estimator.weight_timeout)
    raise ConfigError(f"unknown service {name!r}; services are {SERVICE_NAMES}")
