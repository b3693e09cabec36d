"""The bus: one interface (Bus), a deterministic transport (SimLoop/SimBus) and a zenoh transport
(ZenohBus, imported from common.bus.zenoh_bus so that simulation-only code does not load zenoh)."""

from common.bus.base import Bus, BusCore, Subscription
from common.bus.links import Link, LinkSettings, LinkTable, link_rng
from common.bus.sim_bus import SimBus, SimLoop, key_matches

__all__ = [
    "Bus",
    "BusCore",
    "Link",
    "LinkSettings",
    "LinkTable",
    "SimBus",
    "SimLoop",
    "Subscription",
    "key_matches",
    "link_rng",
]
