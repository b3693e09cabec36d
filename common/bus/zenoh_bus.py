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
spin() runs every vehicle's callbacks and timers, in the order they fall due. What a fleet's views
publish from spin()'s thread is put as one bundle per topic (common/bus/bundle.py) at the end of the
pass (one received sample, or the timers due), and every bus unpacks the bundles of the keys it
subscribes to: a fleet costs a put and a wake-up per topic and pass, not per vehicle and message.
After timers, a pass is held open while another timer falls due within BusConfig.bundle_window s:
the tags range in turn (services/uwb/service.py), so each uwb timer pass holds one tag's ranges, and
without the window the chain from ranges to commands stayed at one put per vehicle. The chain's
later hops are driven by what they receive, so a bundle in gives a bundle out, with no wait. A
key is published on one path only (bundled from the spin thread, or put at once from any other
thread), so its messages keep their order.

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

from uwbquad.common.bus.base import (
    CALL,
    BusCore,
    LivelinessCallback,
    Subscription,
    TimerCallback,
    check_time,
    key_matches,
)
from uwbquad.common.bus.bundle import MAX_BUNDLE_BYTES, batches, bundle_key, pack, unpack
from uwbquad.common.bus.zenoh_config import make_config
from uwbquad.common.config import BusConfig, LinkConfig, StackConfig
from uwbquad.common.errors import ConfigError, MessageError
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
BUNDLE = "bundle"  # the "topic" under which refused bundles are counted
MAX_ROUTES = 4096  # inner keys whose subscriptions a fleet remembers (forged topic names cannot grow it further)

# Queue items: (bus, subscription, receipt bus time, key, payload) for samples, the subscription being
# _BUNDLE_SUB for a bundle; (bus, None, what, fn, args) for work to run in the service thread; None to
# wake spin.
_Item = tuple[Any, Any, Any, Any, Any] | None
_BUNDLE_SUB = object()


class _Backlog:
    """Samples and payload bytes waiting on one receive queue, under `lock`."""

    __slots__ = ("bytes", "lock", "samples")

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.samples = 0
        self.bytes = 0


class _Fleet:
    """What the buses of one process's fleet share for bundling (module docstring): its members by
    vehicle prefix, the thread running spin(), the outbox (bus, key, payload) with the bus time `due`
    it must be put by, and the routes from an inner key of a bundle to the members' subscriptions."""

    __slots__ = ("batching", "bundle_keys", "due", "members", "outbox", "owner", "routes", "spinner")

    def __init__(self, owner: ZenohBus) -> None:
        self.owner = owner
        self.members: dict[str, list[ZenohBus]] = {}
        self.spinner: int | None = None
        self.outbox: list[tuple[ZenohBus, str, bytes]] = []
        self.due = 0.0
        self.bundle_keys: set[str] = set()  # bundle key expressions subscribed to
        self.routes: dict[str, list[tuple[ZenohBus, Subscription]]] = {}
        # Whether publishes from the spin thread are bundled: several vehicles, and bundling on.
        self.batching = False

    def join(self, bus: ZenohBus) -> None:
        self.members.setdefault(bus.keys.prefix, []).append(bus)
        self._changed()

    def leave(self, bus: ZenohBus) -> None:
        buses = self.members.get(bus.keys.prefix, [])
        if bus in buses:
            buses.remove(bus)
        self._changed()

    def _changed(self) -> None:
        self.routes.clear()
        self.batching = self.owner.bus_cfg.bundle and sum(map(len, self.members.values())) > 1

    def route(self, prefix: str, key: str) -> list[tuple[ZenohBus, Subscription]]:
        """The open subscriptions of this process's bus for vehicle `prefix` that match `key`."""
        route = self.routes.get(key)
        if route is None:
            route = [(bus, sub) for bus in self.members.get(prefix, ()) for sub in bus._subs
                     if key_matches(sub.key, key)]
            if len(self.routes) >= MAX_ROUTES:
                self.routes.clear()
            self.routes[key] = route
        return route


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
        # Samples and bytes on the queue (one count for a fleet's shared queue, so MAX_QUEUE and
        # MAX_QUEUE_BYTES bound the queue, not each view), and this bus's refusals by zenoh's threads
        # ("topic/reason" -> n), folded into its drop counts by the service thread; all under its lock.
        self._backlog: _Backlog = _Backlog() if share is None else share._backlog
        self._refused: dict[str, int] = {}
        self._heap: list[tuple[float, int, Callable[..., None], tuple[Any, ...]]] = (
            [] if share is None else share._heap)
        self._counter: itertools.count[int] = itertools.count() if share is None else share._counter
        self._fleet: _Fleet = _Fleet(self) if share is None else share._fleet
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
            self._fleet.join(self)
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
        fleet = self._fleet
        if fleet.batching and fleet.spinner == threading.get_ident():
            if not fleet.outbox:
                fleet.due = self.now() + fleet.owner.bus_cfg.bundle_window
            fleet.outbox.append((self, key, payload))  # put by fleet.due (_flush)
            return
        self._put(key, payload)

    def _put(self, key: str, payload: bytes) -> None:
        pub = self._publishers.get(key)
        if pub is None:
            pub = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            self._publishers[key] = pub
        pub.put(payload)

    def _declare(self, sub: Subscription) -> None:
        sub.handle = self.session.declare_subscriber(sub.key, self._enqueuer(sub, sub.topic, sub.max_bytes))
        self._handles.append(sub.handle)
        self._fleet.routes.clear()
        if self.bus_cfg.bundle:
            self._fleet.owner._declare_bundle(bundle_key(self.keys.root, sub.key[len(self.keys.prefix) + 1:]))

    def _declare_bundle(self, expr: str) -> None:
        """Hear the bundles on key expression `expr` (once per fleet); they are counted on this bus."""
        fleet = self._fleet
        if expr not in fleet.bundle_keys:
            fleet.bundle_keys.add(expr)
            self._handles.append(self.session.declare_subscriber(expr, self._enqueuer(_BUNDLE_SUB, BUNDLE,
                                                                                      MAX_BUNDLE_BYTES)))

    def _enqueuer(self, sub: Any, name: str, max_bytes: int) -> Callable[[zenoh.Sample], None]:
        """The zenoh callback of `sub`: queue each sample for spin(), unless it is over `max_bytes`
        or the queue is full (refusals counted under `name`)."""
        put = self._queue.put
        now = self.now
        backlog = self._backlog
        lock = backlog.lock
        refused = self._refused

        def on_sample(sample: zenoh.Sample) -> None:  # zenoh's thread: enqueue only
            size = len(sample.payload)
            with lock:
                if size > max_bytes:
                    reason = f"{name}/oversize"
                elif backlog.samples >= MAX_QUEUE or backlog.bytes + size > MAX_QUEUE_BYTES:
                    reason = f"{name}/queue_full"
                else:
                    backlog.samples += 1
                    backlog.bytes += size
                    reason = ""
                if reason:
                    refused[reason] = refused.get(reason, 0) + 1
                    return
            put((self, sub, now(), str(sample.key_expr), sample.payload.to_bytes()))

        return on_sample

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
        fleet = self._fleet
        fleet.spinner = threading.get_ident()
        try:
            self._spin(stop, timeout)
        finally:
            self._flush()
            fleet.spinner = None

    def _spin(self, stop: threading.Event | None, timeout: float | None) -> None:
        q = self._queue
        heap = self._heap
        flush = self._flush
        fleet = self._fleet
        give_up = None if timeout is None else time.monotonic() + timeout
        while not self._stop.is_set() and not (stop is not None and stop.is_set()):
            self._run_due()
            if fleet.outbox:
                flush(after_timers=True)
            wait = MAX_WAIT
            if heap:
                wait = min(wait, (heap[0][0] - self.now()) / self._time_scale)
            if fleet.outbox:
                wait = min(wait, (fleet.due - self.now()) / self._time_scale)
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
                if fleet.outbox:
                    flush()
            for _ in range(DRAIN_BATCH):
                try:
                    item = q.get_nowait()
                except queue.Empty:
                    break
                if item is not None:
                    item[0]._handle(item)
                    if fleet.outbox:
                        flush()

    def _flush(self, *, after_timers: bool = False) -> None:
        """Put what the fleet's buses published: each topic's payloads as bundles, in the order the
        topics were first published. After timers, held while another timer falls due before the
        window (fleet.due) closes (module docstring)."""
        fleet = self._fleet
        if not fleet.outbox:
            return
        if after_timers:
            heap = self._heap
            if self.now() < fleet.due and heap and heap[0][0] <= fleet.due:
                return
        outbox, fleet.outbox = fleet.outbox, []
        owner = fleet.owner
        if owner._closed:
            for bus, key, _ in outbox:
                bus._drop(key[len(bus.keys.prefix) + 1:], "bus_closed", "published as the fleet's session closed")
            return
        topics: dict[str, list[tuple[str, bytes]]] = {}
        for bus, key, payload in outbox:
            keys = bus.keys
            topics.setdefault(bundle_key(keys.root, key[len(keys.prefix) + 1:]), []).append(
                (keys.vehicle, payload))
        for key, entries in topics.items():
            for vehicles, payloads in batches(entries):
                owner._put(key, pack(vehicles, payloads))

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
        with self._backlog.lock:
            self._backlog.samples -= 1
            self._backlog.bytes -= len(payload)
        if self._refused:
            self._fold_refused()
        if sub is _BUNDLE_SUB:
            self._unbundle(t, key, payload)
        else:
            self._receive(sub, t, key, payload)

    def _unbundle(self, t: float, key: str, payload: bytes) -> None:
        """Hand each entry of a bundle to the fleet's subscriptions of its vehicle's key, as if it had
        been heard on that key at `t`; entries for vehicles not in this process are left alone."""
        try:
            entries = unpack(key, payload)
        except MessageError as exc:
            self._drop(BUNDLE, exc.reason, exc.detail)
            return
        route = self._fleet.route
        for prefix, inner_key, data in entries:
            for bus, sub in route(prefix, inner_key):
                if not bus._closed:
                    bus._receive(sub, t, inner_key, data)

    def _receive(self, sub: Subscription, t: float, key: str, payload: bytes) -> None:
        """A payload on `key` heard at bus time `t` reaches `sub`: through its link, then delivered."""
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
        with self._backlog.lock:
            refused = dict(self._refused)
            self._refused.clear()
        for name, n in refused.items():
            topic, reason = name.rsplit("/", 1)
            self.received += n
            self._drop(topic, reason, f"{n} samples not queued ({self._backlog.samples} waiting)", n=n)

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
        self._fleet.leave(self)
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
