"""The bus: one interface (Bus), a deterministic transport (SimLoop/SimBus) and a zenoh transport
(ZenohBus), sharing one receive path (BusCore) and one link emulation (links)."""

from uwbquad.common.bus.base import Bus, BusCore, Subscription, key_matches
from uwbquad.common.bus.links import Link, LinkSettings, LinkTable, link_rng
from uwbquad.common.bus.sim_bus import SimBus, SimLoop
from uwbquad.common.bus.zenoh_bus import ZenohBus
from uwbquad.common.bus.zenoh_config import add_zenoh_args, config_from_args, make_config

__all__ = [
    "Bus",
    "BusCore",
    "Link",
    "LinkSettings",
    "LinkTable",
    "SimBus",
    "SimLoop",
    "Subscription",
    "ZenohBus",
    "add_zenoh_args",
    "config_from_args",
    "key_matches",
    "link_rng",
    "make_config",
]
