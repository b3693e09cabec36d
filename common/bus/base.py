"""The bus interface every service talks to: publish, subscribe, timers, now().

Two transports implement it: `common.bus.zenoh_bus.ZenohBus` (real zenoh sessions, paced to the wall
clock, optionally scaled) and `common.bus.sim_bus.SimBus` (an in-process discrete-event loop in
simulated time). Both run the same receive path (`Bus._receive`): decode, validate, check stamp and
sequence, count drops per topic and reason, apply the link's delay/jitter/loss, then call the
subscriber's callback in the service's own thread of control. A callback never sees a bad message.
"""

from __future__ import annotations

import logging
from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any, TypeVar

from common.messages import Message

M = TypeVar("M", bound=Message)
Callback = Callable[[Any], None]
TimerCallback = Callable[[float], None]

log = logging.getLogger(__name__)


class Bus(ABC):
    """One service's view of the bus. `service` names it (plant, uwb, estimator, controller,
    dashboard, or a test's own name); link settings are keyed by (service, topic)."""

    service: str

    @abstractmethod
    def now(self) -> float:
        """Bus time in s (simulated time, or scaled wall time)."""

    @abstractmethod
    def publish(self, topic: Any, msg: Message, *, service: str | None = None) -> None:
        """Publish `msg` on `topic` (a common.keys.Topic); sets msg.seq and msg.boot."""

    @abstractmethod
    def subscribe(self, topic: Any, msg_type: type[M], callback: Callable[[M], None],
                  *, service: str | None = None) -> None:
        """Deliver valid `msg_type` messages on `topic` to `callback` (in the service's thread),
        through the link (self.service, topic). With service given for HEALTH/ALIVE topics, that
        service's key; "*" subscribes to all services."""

    @abstractmethod
    def every(self, period: float, callback: TimerCallback, *, start: float | None = None) -> None:
        """Call callback(now) every `period` s of bus time, first at `start` (default: now + period)."""

    @abstractmethod
    def drop_counts(self) -> dict[str, int]:
        """Dropped messages so far, keyed "topic/reason"."""
