"""The bus interface every service and the dashboard talk to: publish, subscribe, timers, the clock,
call_soon, liveliness, close.

Two transports implement it: `common.bus.zenoh_bus.ZenohBus` (real zenoh sessions, paced to the wall
clock, optionally scaled) and `common.bus.sim_bus.SimBus` (an in-process discrete-event loop in
simulated time). Both run the same receive path (`BusCore`): apply the link's loss and delay at
receipt, then at delivery decode, validate, check stamp and sequence, count drops per topic and
reason, and call the subscriber's callback in the service's own thread of control. A callback never
sees a bad message, and nothing a payload or a callback does raises out of the transport.

Time: now() is bus time (s), one clock shared by every node of a stack (simulated time, or scaled
wall time since an epoch). `mission_start` is the bus time at which the mission began; it is given to
every bus when it is built (SimLoop(..., mission_start=), ZenohBus(..., mission_start=), `uwbquad
run --mission-start`), never taken from when a service happened to start. Whatever is scheduled in
the scenario (the occlusion schedule, the plant's clock) counts mission time, mission_time(t) =
t - mission_start, so a node restarted mid-mission keeps the mission's schedule. Messages are
stamped in bus time.

Counters (published in ServiceHealth every `BusConfig.health_period` s):
- received: payloads that reached this bus's subscriptions (before link loss and validation);
- published: messages this bus published (its health messages included);
- dropped: "topic/reason" -> count, reason one of MessageError's reasons (garbage, wrong_type,
  wrong_version, missing_field, unknown_field, bad_type, bad_shape, non_finite, bad_value) or
  future_stamp, stale_stamp, duplicate_seq, out_of_order, callback_error, link_loss (emulated,
  not an error), unknown_topic (a LinkCommand naming no topic), bus_closed (publish after close);
  oversize (a payload beyond its type's Message.MAX_BYTES, refused unread), seq_jump (a seq beyond
  SEQ_WINDOW of its publisher's high-water mark), seq_resync (a second message confirmed such a jump:
  delivered, counted), publisher_expired / publisher_evicted (sequence state forgotten after
  bus.max_age of silence / to keep MAX_PUBLISHERS per subscription; the message is delivered),
  control_link (a LinkCommand on a control/* topic), queue_full (ZenohBus: its receive queue was
  full); and what services refuse or bound after delivery (Bus.refuse), e.g. cmd/clipped,
  control/setpoint/outside_room.
"""

from __future__ import annotations

import logging
import math
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable
from typing import Any, Self, TypeVar

from uwbquad.common.bus.links import LinkTable
from uwbquad.common.config import BusConfig, LinkConfig, is_control_topic
from uwbquad.common.errors import ConfigError, MessageError
from uwbquad.common.keys import Keys, Topic
from uwbquad.common.messages import LinkCommand, Message, ServiceHealth, decode, encode

M = TypeVar("M", bound=Message)
Callback = Callable[[Any], None]
TimerCallback = Callable[[float], None]
LivelinessCallback = Callable[[str, bool], None]

log = logging.getLogger(__name__)

LOG_INTERVAL = 5.0  # s of wall time between two log lines of one "topic/reason"
TIMER = "timer"     # the "topic" under which failing timer callbacks are counted
CALL = "call_soon"  # ... and failing call_soon functions
# Sequence tracking per subscription: a seq more than SEQ_WINDOW from its publisher's high-water mark
# is a jump (at 100 Hz, 41 s of messages: longer than any stamp survives bus.max_age); at most
# MAX_PUBLISHERS (key, boot) pairs are remembered (a topic has one publisher, plus its restarts; the
# dashboard's health/* subscription one per node).
SEQ_WINDOW = 4096
MAX_PUBLISHERS = 32


class Bus(ABC):
    """One node's view of the bus. `service` names it (plant, uwb, estimator, controller,
    dashboard, or a test's own name); link settings are keyed by (service, topic)."""

    service: str
    state: str = ""

    @abstractmethod
    def now(self) -> float:
        """Bus time in s (simulated time, or scaled wall time)."""

    @abstractmethod
    def publish(self, topic: Topic | str, msg: Message, *, service: str | None = None) -> None:
        """Publish `msg` on `topic` (a common.keys.Topic); sets msg.seq and msg.boot."""

    @abstractmethod
    def subscribe(self, topic: Topic | str, msg_type: type[M], callback: Callable[[M], None],
                  *, service: str | None = None) -> None:
        """Deliver valid `msg_type` messages on `topic` to `callback` (in the service's thread),
        through the link (self.service, topic). For HEALTH, `service` picks one service's key;
        None or "*" subscribes to all services. (ALIVE holds liveliness tokens, not messages.)"""

    @abstractmethod
    def every(self, period: float, callback: TimerCallback, *, start: float | None = None) -> None:
        """Call callback(now) every `period` s of bus time, first at `start` (default: now + period)."""

    @abstractmethod
    def drop_counts(self) -> dict[str, int]:
        """Dropped messages so far, keyed "topic/reason"."""

    @abstractmethod
    def refuse(self, topic: Topic | str, reason: str, detail: str, *, n: int = 1) -> None:
        """Count `n` (under "topic/reason", with the drops) and log, rate-limited, a message that a
        service refused or bounded after the bus delivered it (a command out of range, say)."""

    @abstractmethod
    def call_soon(self, fn: Callable[[], None]) -> None:
        """Run fn() in this bus's own thread soon; safe to call from any thread. Its exceptions are
        counted under "call_soon/callback_error", never raised."""

    @abstractmethod
    def watch_liveliness(self, callback: LivelinessCallback) -> None:
        """Call callback(node name, alive) in this bus's thread whenever a node of this vehicle
        (this bus included) appears (True) or goes (False); nodes present already are reported first."""

    @property
    @abstractmethod
    def time_scale(self) -> float:
        """Bus seconds per wall second: how fast this bus's clock runs against the wall clock (ZenohBus:
        its time_scale; SimBus: its loop's, 1 unless given, since simulated time has no wall clock)."""

    @property
    @abstractmethod
    def mission_start(self) -> float:
        """Bus time (s) at which the mission began: time zero of every schedule (occlusions) and of
        the plant's clock. Every node of one mission is given the same value."""

    def mission_time(self, t: float | None = None) -> float:
        """Mission time (s since mission_start) of bus time `t` (default: now())."""
        return (self.now() if t is None else t) - self.mission_start

    def mission_tick(self, period: float) -> float:
        """The first bus time after now() on the grid mission_start + k period, k >= 1: where a
        periodic service starts its timer so that its ticks fall at whole periods of mission time
        (before the mission starts: its first period; built late, e.g. restarted: the next one)."""
        if not (math.isfinite(period) and period > 0):
            raise ConfigError(f"timer period must be a positive finite number of s, got {period!r}")
        start = self.mission_start
        k = max(1, math.floor((self.now() - start) / period) + 1)
        return start + k * period

    @abstractmethod
    def close(self) -> None:
        """Stop timers and subscriptions and leave the network. Idempotent."""

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def set_state(self, state: str) -> None:
        """Free-form state string carried by this service's ServiceHealth ("mcc_kf sigma=3")."""
        self.state = state


class Publisher:
    """What a subscription remembers of one publisher (key, boot): its high-water mark `last` (the
    highest sequence number accepted), the bus time it was last heard from, and a sequence number
    beyond the window that a second message has yet to confirm (None: none pending)."""

    __slots__ = ("candidate", "heard", "last")

    def __init__(self, last: int, heard: float) -> None:
        self.last = last
        self.heard = heard
        self.candidate: int | None = None


class Subscription:
    """One subscription of one bus: its key expression, message type, callback and link, and the
    sequence state of each publisher (key, boot) heard from lately (at most MAX_PUBLISHERS)."""

    __slots__ = ("active", "callback", "handle", "key", "link", "max_bytes", "msg_type", "publishers",
                 "topic")

    def __init__(self, topic: Topic, key: str, msg_type: type[Message], callback: Callback,
                 link: Any) -> None:
        self.topic = topic.value
        self.key = key
        self.msg_type = msg_type
        self.max_bytes = msg_type.MAX_BYTES
        self.callback = callback
        self.link = link
        # Insertion order is recency order: an accepted message moves its publisher to the end.
        self.publishers: dict[tuple[str, int], Publisher] = {}
        self.active = True
        self.handle: Any = None  # the transport's own subscriber object

    @property
    def last_seq(self) -> dict[tuple[str, int], int]:
        """The high-water mark of each remembered publisher (key, boot)."""
        return {p: s.last for p, s in self.publishers.items()}


def key_matches(expr: str, key: str) -> bool:
    """Whether zenoh key expression `expr` ("*" one chunk, "**" any number) matches `key`. A chunk
    starting with "@" is verbatim, as in zenoh: only the same chunk matches it, no wildcard."""
    if "*" not in expr:
        return expr == key
    return _match(expr.split("/"), key.split("/"))


def _match(expr: list[str], key: list[str]) -> bool:
    if not expr:
        return not key
    head = expr[0]
    if head == "**":
        return any(_match(expr[1:], key[i:]) for i in range(len(key) + 1)
                   if not any(chunk.startswith("@") for chunk in key[:i]))
    if not key:
        return False
    return (head == key[0] or (head == "*" and not key[0].startswith("@"))) and _match(expr[1:], key[1:])


def check_time(name: str, value: float) -> None:
    """Refuse a clock setting (epoch, mission start; s) that is not a finite number."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(f"{name} must be a finite number of s, got {value!r}")


def _as_topic(topic: Topic | str) -> Topic:
    try:
        return Topic(topic)
    except ValueError:
        raise ConfigError(f"topic must be one of {[t.value for t in Topic]}, got {topic!r}") from None


class BusCore(Bus):
    """The transport-independent half of a bus: keys, sequence numbers, the receive path, drop
    accounting, link table, LinkCommand handling and health publication.

    A transport implements now(), every(), `_send(key, payload)` and `_declare(sub)`, and calls
    `_arrive(sub)` when a payload reaches a subscription (it returns the link delay or None when the
    link lost it) and `_deliver(sub, key, payload)` when it is due. It calls `_start()` once it can
    publish and subscribe.
    """

    def __init__(self, service: str, keys: Keys, *, links: Iterable[LinkConfig], bus_cfg: BusConfig,
                 link_seed: int, boot: int) -> None:
        keys.key(Topic.HEALTH, service)  # validates the service name as a key segment
        if not 0 <= boot < 2**31:
            raise ConfigError(f"boot id must be in [0, 2**31), got {boot}")
        self.service = service
        self.keys = keys
        self.bus_cfg = bus_cfg
        self.boot = boot
        self.links = LinkTable(service, link_seed, links)
        self.state = ""
        self.received = 0
        self.published = 0
        self.delivered = 0
        self._seq: dict[str, int] = {}
        self._pub_keys: dict[tuple[str, str | None], str] = {}
        self._drops: dict[str, int] = {}
        self._logged_at: dict[str, float] = {}
        self._subs: list[Subscription] = []
        self._max_future = bus_cfg.max_future
        self._max_age = bus_cfg.max_age

    def _start(self) -> None:
        self.subscribe(Topic.LINK_CMD, LinkCommand, self._on_link_cmd)
        self.every(self.bus_cfg.health_period, self._publish_health)

    # Transport hooks.

    @abstractmethod
    def _send(self, key: str, payload: bytes) -> None:
        """Put `payload` on `key`."""

    @abstractmethod
    def _declare(self, sub: Subscription) -> None:
        """Start delivering payloads on sub.key to this bus."""

    # Publishing.

    def publish_key(self, topic: Topic | str, service: str | None = None) -> str:
        """The key this bus publishes `topic` on (HEALTH: suffixed by `service`, default its own)."""
        cache_key = (topic, service)  # a Topic and its value hash alike
        key = self._pub_keys.get(cache_key)
        if key is None:
            t = _as_topic(topic)
            if t is Topic.ALIVE:
                raise ConfigError("ALIVE is a liveliness topic: it is declared by the bus, not published")
            key = self.keys.key(t, (service or self.service) if t is Topic.HEALTH else None)
            self._pub_keys[cache_key] = key
        return key

    def publish(self, topic: Topic | str, msg: Message, *, service: str | None = None) -> None:
        key = self._pub_keys.get((topic, service)) or self.publish_key(topic, service)  # cached: the hot path
        seq = self._seq.get(key, 0)
        self._seq[key] = seq + 1
        msg.seq = seq
        msg.boot = self.boot
        payload = encode(msg)
        self.published += 1
        self._send(key, payload)

    # Subscribing and the receive path.

    def subscribe(self, topic: Topic | str, msg_type: type[M], callback: Callable[[M], None],
                  *, service: str | None = None) -> None:
        t = _as_topic(topic)
        if t is Topic.ALIVE:
            raise ConfigError("ALIVE carries liveliness tokens, not messages: use watch_liveliness")
        if t is Topic.HEALTH:
            key = self.keys.wildcard(t) if service in (None, "*") else self.keys.key(t, service)
        else:
            key = self.keys.key(t)
        sub = Subscription(t, key, msg_type, callback, self.links.link(t.value))
        self._subs.append(sub)
        self._declare(sub)

    def _arrive(self, sub: Subscription) -> float | None:
        """Count a payload reaching `sub`; its link delay (s), or None if the link lost it."""
        self.received += 1
        link = sub.link
        if link.ideal:
            return 0.0
        delay: float | None = link.draw()
        if delay is None:
            self._drop(sub.topic, "link_loss", "emulated loss", level=logging.DEBUG)
        return delay

    def _deliver(self, sub: Subscription, key: str, payload: bytes) -> None:
        """Decode, validate and check `payload`, then call the callback. Never raises."""
        if not sub.active:
            return
        if len(payload) > sub.max_bytes:  # refused before decoding: a huge payload costs nothing
            self._drop(sub.topic, "oversize", f"{key}: {len(payload)} bytes, limit {sub.max_bytes}")
            return
        try:
            msg = decode(payload, sub.msg_type)
        except MessageError as exc:
            self._drop(sub.topic, exc.reason, f"{key}: {exc.detail}")
            return
        now = self.now()
        stamp = msg.stamp
        if stamp > now + self._max_future:
            self._drop(sub.topic, "future_stamp", f"{key}: stamp {stamp:.6f} s, now {now:.6f} s")
            return
        if stamp < now - self._max_age:
            self._drop(sub.topic, "stale_stamp", f"{key}: stamp {stamp:.6f} s, now {now:.6f} s")
            return
        if not self._sequence_ok(sub, key, msg, now):
            return
        self.delivered += 1
        try:
            sub.callback(msg)
        except Exception as exc:  # a failing service callback is counted and logged, never fatal
            self._drop(sub.topic, "callback_error", f"{key}: {type(exc).__name__}: {exc}", exc=exc)

    def _sequence_ok(self, sub: Subscription, key: str, msg: Message, now: float) -> bool:
        """Whether `msg` comes next from its publisher (key, boot); counts the drop if not.

        Within SEQ_WINDOW above the high-water mark a message is accepted and raises it. A jump
        further (up or down) is dropped ("seq_jump") and kept as a candidate: only a second message
        just above it (a publisher that really jumped, or the real publisher after a forged pair)
        moves the mark there ("seq_resync"), so one forged seq never blinds the subscription.
        A publisher not heard for bus.max_age s is forgotten (any message it sent before that is
        stale by its stamp anyway); at most MAX_PUBLISHERS are remembered, the least recently
        heard evicted first.
        """
        publisher = (key, msg.boot)
        table = sub.publishers
        seq = msg.seq
        state = table.get(publisher)
        if state is not None and now - state.heard > self._max_age:
            del table[publisher]
            self._drop(sub.topic, "publisher_expired", f"{key}: boot {msg.boot} silent since "
                       f"{state.heard:.3f} s", level=logging.DEBUG)
            state = None
        if state is None:
            self._remember(sub, publisher, Publisher(seq, now), now)
            return True
        last = state.last
        gap = seq - last
        if 0 < gap <= SEQ_WINDOW:
            state.candidate = None
        elif state.candidate is not None and 0 < seq - state.candidate <= SEQ_WINDOW:
            self._drop(sub.topic, "seq_resync", f"{key}: seq {last} -> {seq} confirmed (boot {msg.boot})")
            state.candidate = None
        elif -SEQ_WINDOW <= gap <= 0:
            reason = "duplicate_seq" if gap == 0 else "out_of_order"
            self._drop(sub.topic, reason, f"{key}: seq {seq} after {last} (boot {msg.boot})")
            return False
        else:
            state.candidate = seq
            self._drop(sub.topic, "seq_jump", f"{key}: seq {seq} after {last} (boot {msg.boot}), "
                       f"beyond the window of {SEQ_WINDOW}")
            return False
        state.last = seq
        state.heard = now
        del table[publisher]  # re-inserted last: the dict's order is recency
        table[publisher] = state
        return True

    def _remember(self, sub: Subscription, publisher: tuple[str, int], state: Publisher, now: float) -> None:
        table = sub.publishers
        while table:
            oldest = next(iter(table))
            old = table[oldest]
            if now - old.heard > self._max_age:
                del table[oldest]
                self._drop(sub.topic, "publisher_expired", f"{oldest[0]}: boot {oldest[1]} forgotten",
                           level=logging.DEBUG)
            elif len(table) >= MAX_PUBLISHERS:
                del table[oldest]
                self._drop(sub.topic, "publisher_evicted", f"{oldest[0]}: boot {oldest[1]} evicted by "
                           f"boot {publisher[1]} ({MAX_PUBLISHERS} publishers remembered)")
            else:
                break
        table[publisher] = state

    def refuse(self, topic: Topic | str, reason: str, detail: str, *, n: int = 1) -> None:
        self._drop(str(topic), reason, detail, n=n)

    def _call(self, what: str, fn: Callable[..., object], args: tuple[Any, ...] = ()) -> None:
        try:
            fn(*args)
        except Exception as exc:  # counted and logged like a subscription callback
            self._drop(what, "callback_error", f"{fn!r}: {type(exc).__name__}: {exc}", exc=exc)

    def _run_timer(self, callback: TimerCallback, now: float) -> None:
        try:
            callback(now)
        except Exception as exc:  # as for subscriptions: count, log, keep the service going
            self._drop(TIMER, "callback_error", f"{callback!r}: {type(exc).__name__}: {exc}", exc=exc)

    def _drop(self, topic: str, reason: str, detail: str, *, level: int = logging.WARNING,
              exc: BaseException | None = None, n: int = 1) -> None:
        """Count `n` drops under "topic/reason"; log at most once per LOG_INTERVAL s with the count."""
        name = f"{topic}/{reason}"
        count = self._drops.get(name, 0) + n
        self._drops[name] = count
        if not log.isEnabledFor(level):
            return
        wall = time.monotonic()
        last = self._logged_at.get(name)
        if last is not None and wall - last < LOG_INTERVAL:
            return
        self._logged_at[name] = wall
        log.log(level, "%s: dropped %s (%d so far): %s", self.service, name, count, detail,
                exc_info=(type(exc), exc, exc.__traceback__) if exc is not None else None)

    def drop_counts(self) -> dict[str, int]:
        return dict(self._drops)

    # Control and health.

    def _on_link_cmd(self, cmd: LinkCommand) -> None:
        try:
            applied = self.links.apply(cmd)
        except ConfigError as exc:
            reason = "control_link" if is_control_topic(cmd.topic) else "unknown_topic"
            self._drop(Topic.LINK_CMD.value, reason, str(exc))
            return
        if applied:
            log.info("%s: link %s set to delay %.4f s, jitter %.4f s, loss %.3f",
                     self.service, cmd.topic, cmd.delay, cmd.jitter, cmd.loss)

    def health(self) -> ServiceHealth:
        """This bus's counters now, as the message it publishes."""
        return ServiceHealth(stamp=self.now(), service=self.service, received=self.received,
                             published=self.published, dropped=dict(self._drops), state=self.state)

    def _publish_health(self, now: float) -> None:
        self.publish(Topic.HEALTH, self.health())
