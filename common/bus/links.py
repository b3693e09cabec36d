"""Link emulation: delay, jitter and loss of one service's subscription to one topic.

Links that carry commands (control/*) are never emulated; delay and jitter are bounded
(common.constraints.LINK_DELAY, LINK_JITTER) so an emulated message still arrives within bus.max_age.

A link acts at receipt, in bus time: a message received at t is delivered at
t + max(0, delay + jitter * z), z ~ N(0, 1), unless a uniform draw u < loss drops it. Every non-ideal
link draws exactly two numbers per message (u, then z) whatever its settings, so two runs that
publish the same messages consume the same random stream even when a link is reconfigured.
"""

from __future__ import annotations

import zlib
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from uwbquad.common.config import LinkConfig, is_control_topic
from uwbquad.common.constraints import LINK_DELAY, LINK_JITTER, LINK_LOSS
from uwbquad.common.errors import ConfigError
from uwbquad.common.keys import Topic
from uwbquad.common.messages import LinkCommand

# Topic values a link may name (LinkConfig.topic and LinkCommand.topic are plain strings).
TOPIC_VALUES = frozenset(t.value for t in Topic)


def stable_hash(text: str) -> int:
    """A 32-bit hash of `text` that, unlike hash(), is the same in every process."""
    return zlib.crc32(text.encode())


def link_rng(seed: int, service: str, topic: str) -> np.random.Generator:
    """The Generator of link (service, topic): depends on these three values only, so adding or
    removing other services or links leaves its draws unchanged."""
    return np.random.default_rng(np.random.SeedSequence([seed, stable_hash(service), stable_hash(topic)]))


@dataclass(frozen=True, slots=True)
class LinkSettings:
    """delay s, jitter s (std), loss probability."""

    delay: float = 0.0
    jitter: float = 0.0
    loss: float = 0.0

    def __post_init__(self) -> None:
        LINK_DELAY.check("link delay", self.delay)
        LINK_JITTER.check("link jitter", self.jitter)
        LINK_LOSS.check("link loss", self.loss)

    @property
    def ideal(self) -> bool:
        return self.delay == 0.0 and self.jitter == 0.0 and self.loss == 0.0


class Link:
    """The emulated link of one (service, topic) pair."""

    __slots__ = ("_rng", "delay", "ideal", "jitter", "loss", "service", "topic")

    def __init__(self, service: str, topic: str, settings: LinkSettings, rng: np.random.Generator) -> None:
        self.service = service
        self.topic = topic
        self._rng = rng
        self.delay = 0.0
        self.jitter = 0.0
        self.loss = 0.0
        self.ideal = True
        self.set(settings)

    def set(self, settings: LinkSettings) -> None:
        self.delay = settings.delay
        self.jitter = settings.jitter
        self.loss = settings.loss
        self.ideal = settings.ideal

    @property
    def settings(self) -> LinkSettings:
        return LinkSettings(self.delay, self.jitter, self.loss)

    def draw(self) -> float | None:
        """Delay (s, bus time) of the next message, or None if the link loses it."""
        if self.ideal:
            return 0.0
        u = self._rng.random()
        z = self._rng.standard_normal()
        if u < self.loss:
            return None
        d = self.delay + self.jitter * z
        return d if d > 0.0 else 0.0


class LinkTable:
    """The links of one service, keyed by topic value ("uwb/fix"). A topic without an entry is ideal."""

    def __init__(self, service: str, seed: int, links: Iterable[LinkConfig] = ()) -> None:
        self.service = service
        self._seed = seed
        self._links: dict[str, Link] = {}
        for cfg in links:
            if cfg.service == service:
                self.set(cfg.topic, LinkSettings(cfg.delay, cfg.jitter, cfg.loss))

    def get(self, topic: str) -> Link | None:
        return self._links.get(topic)

    def link(self, topic: str) -> Link:
        """The link of `topic`, created ideal if it did not exist (subscriptions hold on to it, so
        a later change applies to them)."""
        link = self._links.get(topic)
        if link is None:
            if topic not in TOPIC_VALUES:
                raise ConfigError(f"link topic must be one of {sorted(TOPIC_VALUES)}, got {topic!r}")
            link = Link(self.service, topic, LinkSettings(), link_rng(self._seed, self.service, topic))
            self._links[topic] = link
        return link

    def set(self, topic: str, settings: LinkSettings) -> Link:
        """Set the link of `topic`; ConfigError for a control topic (control/*), whose links stay
        ideal: a lossy control/link would lose the very command that undoes it."""
        if is_control_topic(topic) and not settings.ideal:
            raise ConfigError(f"link topic {topic!r} carries commands (control/*): never emulated")
        link = self.link(topic)
        link.set(settings)
        return link

    def apply(self, cmd: LinkCommand) -> bool:
        """Apply `cmd` if it names this service; True if it did. Raises ConfigError for an unknown
        topic (decoding the LinkCommand has already checked delay, jitter and loss)."""
        if cmd.service != self.service:
            return False
        self.set(cmd.topic, LinkSettings(cmd.delay, cmd.jitter, cmd.loss))
        return True

    def settings(self) -> dict[str, LinkSettings]:
        return {topic: link.settings for topic, link in self._links.items()}
