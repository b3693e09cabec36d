"""The zenoh transport: real sessions, paced to the wall clock (optionally scaled).

Bus time is now() = (time.time() - epoch) * time_scale, s; the mission starts at bus time
`mission_start` (default: the bus time at which the bus is built; a stack passes every node the same
value). zenoh calls subscriber callbacks on its
own threads; they only put (receipt time, key, payload) on a queue, bounded in samples and bytes
(MAX_QUEUE, MAX_QUEUE_BYTES; a payload beyond its type's MAX_BYTES is not queued at all, and either
refusal is counted). The service's thread runs
`spin()`, which sleeps until the next sample or the next due event (timer tick or delayed delivery),
and does all decoding, callbacks and publishing, so service code is single-threaded. `publish` and
`stop` are also safe from other threads; use `call_soon` to run anything else in the service thread.

A fleet in one process (`share=`): the buses of one service for many vehicles share the first one's
session, receive queue, timer heap and thread of control; each is a view with its own Keys, sequence
numbers, boot id, links, counters and liveliness token. Queue items carry the view they are for, so one
spin() runs every vehicle's callbacks and timers, in the order they fall due.

Publishers use CongestionControl.BLOCK: all message loss is meant to come from the link emulation,
where it is drawn, counted and reproducible. DROP silently lost about half of a flood when we
measured it, BLOCK none; BLOCK only waits when zenoh's transmit queue is full, which our subscribers
(that only enqueue) never cause.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import math
import queue
import secrets
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any

import zenoh

from uwbquad.common.bus.base import CALL, BusCore, LivelinessCallback, Subscription, TimerCallback, check_time
from uwbquad.common.bus.zenoh_config import make_config
from uwbquad.common.config import BusConfig, LinkConfig, StackConfig
from uwbquad.common.errors import ConfigError
from uwbquad.common.keys import Keys, Topic
from uwbquad.common.messages import Message, ServiceHealth

log = logging.getLogger(__name__)

MAX_WAIT = 0.1     # s of wall time: spin re-checks its stop event at least this often
DRAIN_BATCH = 256  # samples handled between two looks at the timers
# The receive queue's bounds: beyond them zenoh's threads drop a sample at once and count it
# ("topic/queue_full"), so a flood costs at most this much memory and delay, not the service.
MAX_QUEUE = 4096              # samples waiting for the service thread
MAX_QUEUE_BYTES = 16 * 2**20  # their payload bytes
MAX_DELAYED = 65536           # deliveries held back by link delays (a flood on a delayed link)
LIVELINESS = "alive"

# Queue items: (bus, subscription, receipt bus time, key, payload) for samples; (bus, None, what, fn,
# args) for work to run in the service thread; None to wake spin.
_Item = tuple[Any, Any, Any, Any, Any] | None


class _Timer:
    __slots__ = ("callback", "first", "k", "period")

    def __init__(self, callback: TimerCallback, first: float, period: float) -> None:
        self.callback = callback
        self.first = first
        self.period = period
        self.k = 0


class ZenohBus(BusCore):
    """A service's bus on zenoh. Pass an open `session` (shared, left open by close()) or a `conf`
    to open one (default: make_config(), a peer without multicast). `time_scale` bus s per wall s,
    `epoch` the wall-clock time (s since 1970) of bus time 0, `mission_start` the bus time (s) the
    mission began (default: now, as this bus is built). `seed` seeds the link Generators (a stack
    passes its configuration's seed: `from_config`); the boot id is always fresh OS entropy, since it
    exists to tell restarts apart. `share`: another vehicle's bus of this process whose session, queue,
    timers and spin() this one joins (module docstring); its clock settings must be the same."""

    def __init__(self, service: str, keys: Keys, session: zenoh.Session | None = None,
                 conf: zenoh.Config | None = None, links: Iterable[LinkConfig] = (),
                 bus_cfg: BusConfig = BusConfig(),  # noqa: B008 (BusConfig is frozen)
                 time_scale: float = 1.0, epoch: float = 0.0, *, seed: int = 0,
                 mission_start: float | None = None, share: ZenohBus | None = None) -> None:
        if not (math.isfinite(time_scale) and time_scale > 0):
            raise ConfigError(f"time_scale must be a positive finite number, got {time_scale!r}")
        check_time("epoch", epoch)
        if mission_start is not None:
            check_time("mission_start", mission_start)
        if session is not None and conf is not None:
            raise ConfigError("ZenohBus takes a session or a conf, not both")
        if share is not None:
            if session is not None or conf is not None:
                raise ConfigError("a ZenohBus that shares another's takes no session or conf of its own")
            if (time_scale, epoch) != (share.time_scale, share.epoch):
                raise ConfigError("a ZenohBus shares another's thread only with the same time_scale and epoch")
            session = share.session
        super().__init__(service, keys, links=links, bus_cfg=bus_cfg, link_seed=seed,
                         boot=secrets.randbits(31))
        self._time_scale = float(time_scale)
        self.epoch: float = float(epoch)
        self._mission_start = self.now() if mission_start is None else float(mission_start)
        self._queue: queue.SimpleQueue[_Item] = queue.SimpleQueue() if share is None else share._queue
        # Samples and bytes on the queue, and refusals by zenoh's threads ("topic/reason" -> n), folded
        # into the drop counts by the service thread; all under _backlog_lock.
        self._backlog = 0
        self._backlog_bytes = 0
        self._refused: dict[str, int] = {}
        self._backlog_lock = threading.Lock()
        self._heap: list[tuple[float, int, Callable[..., None], tuple[Any, ...]]] = (
            [] if share is None else share._heap)
        self._counter: itertools.count[int] = itertools.count() if share is None else share._counter
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._closed = False
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._handles: list[Any] = []  # zenoh subscribers and liveliness subscribers
        self._liveliness: Any = None
        self._liveliness_callbacks: list[LivelinessCallback] = []
        self._alive: set[str] = set()
        self._owns_session = session is None and share is None
        self.session: zenoh.Session = session if session is not None else zenoh.open(conf if conf is not None
                                                                       else make_config())
        try:
            self._token = self.session.liveliness().declare_token(keys.key(Topic.ALIVE, service))
            self._start()
        except BaseException:
            self.close()
            raise

    @classmethod
    def from_config(cls, service: str, cfg: StackConfig, *, session: zenoh.Session | None = None,
                    conf: zenoh.Config | None = None, time_scale: float = 1.0, epoch: float = 0.0,
                    mission_start: float | None = None, links: bool = True) -> ZenohBus:
        """The bus of node `service` of stack `cfg`: its keys, bus settings, links (unless `links`
        is False, for a node that is not part of the emulated network such as a recorder) and the
        link Generators seeded from cfg.seed, as SimLoop(cfg.seed) seeds them."""
        return cls(service, Keys(cfg.root, cfg.vehicle), session=session, conf=conf,
                   links=cfg.links if links else (), bus_cfg=cfg.bus, time_scale=time_scale, epoch=epoch,
                   seed=cfg.seed, mission_start=mission_start)

    def view(self, service: str, cfg: StackConfig, *, seed: int, links: bool = True) -> ZenohBus:
        """A bus of node `service` for the vehicle of `cfg` (one of a fleet's, StackConfig.fleet())
        sharing this bus's session, queue, timers and thread; link Generators seeded from `seed`."""
        return ZenohBus(service, Keys(cfg.root, cfg.vehicle), links=cfg.links if links else (), bus_cfg=cfg.bus,
                        time_scale=self._time_scale, epoch=self.epoch, seed=seed,
                        mission_start=self._mission_start, share=self)

    # Clock and timers.

    @property
    def time_scale(self) -> float:
        return self._time_scale

    @property
    def mission_start(self) -> float:
        return self._mission_start

    def now(self) -> float:
        return (time.time() - self.epoch) * self._time_scale

    def every(self, period: float, callback: TimerCallback, *, start: float | None = None) -> None:
        if not (math.isfinite(period) and period > 0):
            raise ConfigError(f"timer period must be a positive finite number of s, got {period!r}")
        first = self.now() + period if start is None else start
        if not math.isfinite(first):
            raise ConfigError(f"timer start must be finite, got {first!r}")
        self._push(first, self._tick, _Timer(callback, first, period))

    def _push(self, t: float, fn: Callable[..., None], *args: Any) -> None:
        heapq.heappush(self._heap, (t, next(self._counter), fn, args))

    def _tick(self, timer: _Timer) -> None:
        if self._closed:
            return  # a closed view's timers leave the shared heap here
        now = self.now()
        self._run_timer(timer.callback, now)
        # Next tick on the first + k period grid; ticks missed while late are skipped, not bunched.
        timer.k += 1
        due = timer.first + timer.k * timer.period
        if due <= now:
            timer.k = math.floor((now - timer.first) / timer.period) + 1
            due = timer.first + timer.k * timer.period
        self._push(due, self._tick, timer)

    # Publishing and subscribing.

    def publish(self, topic: Topic | str, msg: Message, *, service: str | None = None) -> None:
        with self._lock:
            if self._closed:
                self._drop(str(topic), "bus_closed", "publish on a closed ZenohBus")
                return
            super().publish(topic, msg, service=service)

    def _send(self, key: str, payload: bytes) -> None:
        pub = self._publishers.get(key)
        if pub is None:
            pub = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            self._publishers[key] = pub
        pub.put(payload)

    def _declare(self, sub: Subscription) -> None:
        put = self._queue.put
        now = self.now

        lock = self._backlog_lock
        refused = self._refused
        name = sub.topic

        def on_sample(sample: zenoh.Sample) -> None:  # zenoh's thread: enqueue only
            size = len(sample.payload)
            with lock:
                if size > sub.max_bytes:
                    reason = f"{name}/oversize"
                elif self._backlog >= MAX_QUEUE or self._backlog_bytes + size > MAX_QUEUE_BYTES:
                    reason = f"{name}/queue_full"
                else:
                    self._backlog += 1
                    self._backlog_bytes += size
                    reason = ""
                if reason:
                    refused[reason] = refused.get(reason, 0) + 1
                    return
            put((self, sub, now(), str(sample.key_expr), sample.payload.to_bytes()))

        sub.handle = self.session.declare_subscriber(sub.key, on_sample)
        self._handles.append(sub.handle)

    def watch_liveliness(self, callback: LivelinessCallback | None = None) -> None:
        """Call callback(node name, alive) in the service thread whenever a node of this vehicle
        declares (True) or loses (False) its liveliness token; tokens that exist already are
        reported first. Without a callback, only keeps alive_services() up to date."""
        if callback is not None:
            self._liveliness_callbacks.append(callback)
        if self._liveliness is not None:
            return
        put = self._queue.put

        def on_token(sample: zenoh.Sample) -> None:  # zenoh's thread: enqueue only
            name = str(sample.key_expr).rsplit("/", 1)[-1]
            put((self, None, LIVELINESS, self._on_liveliness, (name, sample.kind == zenoh.SampleKind.PUT)))

        # A subscription with history rather than liveliness().get(): in zenoh 1.10 the query
        # sometimes returned before every reply had arrived (seen here through a router).
        self._liveliness = self.session.liveliness().declare_subscriber(
            self.keys.wildcard(Topic.ALIVE), on_token, history=True)
        self._handles.append(self._liveliness)

    def _on_liveliness(self, name: str, alive: bool) -> None:
        if alive:
            self._alive.add(name)
        else:
            self._alive.discard(name)
        for callback in self._liveliness_callbacks:
            self._call(LIVELINESS, callback, (name, alive))

    def alive_services(self) -> set[str]:
        """Services of this vehicle whose liveliness token exists, as spin() has seen so far (the
        first call starts watching; the view fills in once spin runs)."""
        self.watch_liveliness()
        return self._alive.copy()

    def call_soon(self, fn: Callable[[], None]) -> None:
        """Run fn() in the service thread (thread-safe): the next time spin() looks at its queue."""
        self._queue.put((self, None, CALL, fn, ()))

    # The service thread.

    def spin(self, stop: threading.Event | None = None, timeout: float | None = None) -> None:
        """Run timers, deliveries and callbacks in this thread until stop() or `stop` is set (or
        `timeout` s of wall time pass)."""
        q = self._queue
        heap = self._heap
        give_up = None if timeout is None else time.monotonic() + timeout
        while not self._stop.is_set() and not (stop is not None and stop.is_set()):
            self._run_due()
            wait = MAX_WAIT
            if heap:
                wait = min(wait, (heap[0][0] - self.now()) / self._time_scale)
            if give_up is not None:
                left = give_up - time.monotonic()
                if left <= 0:
                    return
                wait = min(wait, left)
            try:
                item = q.get(timeout=wait) if wait > 0 else q.get_nowait()
            except queue.Empty:
                continue
            if item is not None:
                item[0]._handle(item)
            for _ in range(DRAIN_BATCH):
                try:
                    item = q.get_nowait()
                except queue.Empty:
                    break
                if item is not None:
                    item[0]._handle(item)

    def _run_due(self) -> None:
        heap = self._heap
        while heap and heap[0][0] <= self.now():
            _, _, fn, args = heapq.heappop(heap)
            fn(*args)

    def _handle(self, item: _Item) -> None:
        if item is None or self._closed:
            return
        _, sub, t, key, payload = item
        if sub is None:
            self._call(t, key, payload)
            return
        with self._backlog_lock:
            self._backlog -= 1
            self._backlog_bytes -= len(payload)
        if self._refused:
            self._fold_refused()
        delay = self._arrive(sub)
        if delay is None:
            return
        if delay == 0.0:
            self._deliver(sub, key, payload)
        elif len(self._heap) >= MAX_DELAYED:
            self._drop(sub.topic, "queue_full", f"{key}: {MAX_DELAYED} deliveries already delayed")
        else:
            self._push(t + delay, self._deliver, sub, key, payload)

    def _fold_refused(self) -> None:
        """Count, in this thread, what zenoh's threads refused to queue."""
        with self._backlog_lock:
            refused = dict(self._refused)
            self._refused.clear()
        for name, n in refused.items():
            topic, reason = name.rsplit("/", 1)
            self.received += n
            self._drop(topic, reason, f"{n} samples not queued ({self._backlog} waiting)", n=n)

    def health(self) -> ServiceHealth:
        if self._refused:
            self._fold_refused()
        return super().health()

    def stop(self) -> None:
        """Make spin() return within about MAX_WAIT s; safe from any thread or a signal handler."""
        self._stop.set()
        self._queue.put(None)

    def close(self) -> None:
        """Undeclare everything and close the session if this bus opened it. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self.stop()
        for sub in self._subs:
            sub.active = False
        entities: list[Any] = [*self._handles, *self._publishers.values()]
        token = getattr(self, "_token", None)
        if token is not None:
            entities.append(token)
        for entity in entities:
            try:
                entity.undeclare()
            except zenoh.ZError as exc:  # already gone with a closed session: nothing left to free
                log.debug("%s: undeclare failed: %s", self.service, exc)
        self._handles.clear()
        self._publishers.clear()
        if self._owns_session and getattr(self, "session", None) is not None:
            self.session.close()
