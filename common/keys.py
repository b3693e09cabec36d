"""Key expressions: the one place topic names are spelled.

Every key is `<root>/<vehicle>/<topic>`; the root is a parameter so each test gets its own namespace
and many vehicles share one zenoh network. Producers and consumers refer to topics by `Topic`, so
`grep Topic.FIX` finds every one of them.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from enum import StrEnum

from uwbquad.common.errors import ConfigError


class Topic(StrEnum):
    TRUTH = "truth"                 # plant -> uwb, dashboard
    IMU = "imu"                     # plant -> estimator
    RANGES = "uwb/ranges"           # uwb -> dashboard
    TDOA = "uwb/tdoa"               # uwb (TDoA mode) -> estimator, dashboard
    FIX = "uwb/fix"                 # uwb -> estimator, dashboard
    ANCHORS = "uwb/anchors"         # uwb -> dashboard
    ESTIMATE = "estimate"           # estimator -> controller, dashboard
    ANCHOR_HEALTH = "estimate/anchors"  # estimator (range_mcc) -> dashboard: per-anchor weight, bias, NLOS
    CMD = "cmd"                     # controller -> plant, estimator
    SETPOINT = "control/setpoint"   # dashboard/launcher -> controller
    ANCHOR_CMD = "control/anchor"   # dashboard -> uwb
    ESTIMATOR_CMD = "control/estimator"  # dashboard -> estimator
    LINK_CMD = "control/link"       # dashboard -> every service's bus
    HEALTH = "health"               # every service -> dashboard (suffixed by service name)
    ALIVE = "alive"                 # liveliness tokens (suffixed by service name)


_SEGMENT = re.compile(r"^[A-Za-z0-9_\-]+$")


def _check_segment(what: str, value: str) -> None:
    if not _SEGMENT.match(value):
        raise ConfigError(f"{what} must be letters, digits, '_' or '-', got {value!r}")


@dataclass(frozen=True)
class Keys:
    """Builds key expressions for one vehicle under one root."""

    root: str = "uwbquad"
    vehicle: str = "uav0"

    def __post_init__(self) -> None:
        for part in self.root.split("/"):
            _check_segment("key root segment", part)
        _check_segment("vehicle id", self.vehicle)

    @property
    def prefix(self) -> str:
        return f"{self.root}/{self.vehicle}"

    def key(self, topic: Topic, service: str | None = None) -> str:
        """The key of `topic`; HEALTH and ALIVE take the service name as a last segment."""
        if topic in (Topic.HEALTH, Topic.ALIVE):
            if service is None:
                raise ValueError(f"topic {topic.value!r} needs a service name")
            _check_segment("service name", service)
            return f"{self.prefix}/{topic.value}/{service}"
        return f"{self.prefix}/{topic.value}"

    def wildcard(self, topic: Topic) -> str:
        """Matches `topic` of every service (HEALTH, ALIVE)."""
        return f"{self.prefix}/{topic.value}/*"
