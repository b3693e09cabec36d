"""The deterministic transport: an in-process discrete-event loop in simulated time.

`SimLoop(seed)` holds the clock and one event heap; `loop.bus(service, keys)` gives each service its
`SimBus`. A publish encodes the message once; each matching subscription draws its link at once
(receipt = publish time) and gets a delivery event at now + delay, which decodes and validates the
bytes exactly as the zenoh transport does. Events at equal times run in the order they were
scheduled, so a zero-delay delivery runs after the event that published it, at the same time.
Everything random comes from Generators derived from the loop's seed: two loops with one seed run
bit for bit alike.

The loop's thread is whichever thread calls run_until/run_for: every callback runs there.
`call_soon` may be called from any thread; the loop runs the function at its current simulated time,
before its next event (or at the start of the next run_until, if it is idle). Liveliness: a bus is
alive from when it is built until it is closed, and watchers of the same Keys hear of it.
`mission_start` (default 0) and `time_scale` (default 1: simulated time has no wall clock of its
own, so a simulated second stands for a wall second to whatever paces itself by the bus, such as the
dashboard's timers) are the loop's, shared by its buses.
"""

from __future__ import annotations

import collections
import heapq
import itertools
import math
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

from uwbquad.common.bus.base import (
    CALL,
    BusCore,
    LivelinessCallback,
    Subscription,
    TimerCallback,
    check_time,
    key_matches,
)
from uwbquad.common.bus.links import stable_hash
from uwbquad.common.config import BusConfig, LinkConfig
from uwbquad.common.errors import ConfigError
from uwbquad.common.keys import Keys, Topic
from uwbquad.common.messages import Message

# A heap entry: (time s, FIFO counter, function, arguments).
_Event = tuple[float, int, Callable[..., None], tuple[Any, ...]]
LIVELINESS = "alive"  # the "topic" under which failing liveliness callbacks are counted


class _Timer:
    __slots__ = ("active", "callback", "first", "period")

    def __init__(self, callback: TimerCallback, first: float, period: float) -> None:
        self.callback = callback
        self.first = first
        self.period = period
        self.active = True


class SimLoop:
    """Simulated clock (s, from 0) and event heap shared by the SimBuses of one simulation.
    `seed` seeds everything random (boot ids, link Generators); `mission_start` is the bus time (s)
    the mission begins; `time_scale` is what the buses report as bus s per wall s."""

    def __init__(self, seed: int, *, mission_start: float = 0.0, time_scale: float = 1.0) -> None:
        if seed < 0:
            raise ConfigError(f"SimLoop seed must be >= 0, got {seed}")
        check_time("mission_start", mission_start)
        if not (math.isfinite(time_scale) and time_scale > 0):
            raise ConfigError(f"time_scale must be a positive finite number, got {time_scale!r}")
        self.seed = seed
        self.mission_start = float(mission_start)
        self.time_scale = float(time_scale)
        # call_soon from any thread: deque append/popleft are atomic, so no lock is needed.
        self._calls: collections.deque[tuple[SimBus, Callable[[], None]]] = collections.deque()
        self._watchers: list[tuple[SimBus, LivelinessCallback]] = []
        self._tokens: dict[tuple[Keys, str], int] = {}
        self._rng = np.random.default_rng(np.random.SeedSequence([seed, stable_hash("boot")]))
        self._now = 0.0
        self._heap: list[_Event] = []
        self._counter = itertools.count()
        self._subs: list[tuple[SimBus, Subscription]] = []
        self._routes: dict[str, list[tuple[SimBus, Subscription]]] = {}
        self._buses: list[SimBus] = []
        self._boots: set[int] = set()
        self._taps: list[Callable[[str, bytes, float], None]] = []

    @property
    def now(self) -> float:
        """Simulated time, s."""
        return self._now

    @property
    def buses(self) -> list[SimBus]:
        return list(self._buses)

    def bus(self, service: str, keys: Keys, links: Iterable[LinkConfig] = (),
            bus_cfg: BusConfig = BusConfig(),  # noqa: B008 (BusConfig is frozen)
            *, link_seed: int | None = None) -> SimBus:
        """A new bus for `service` on this loop; its link Generators seeded from `link_seed`
        (default: the loop's seed; a fleet gives each vehicle its own, services.graph.link_seed)."""
        boot = int(self._rng.integers(0, 2**31))
        while boot in self._boots:  # distinct publishers must not share a boot id
            boot = int(self._rng.integers(0, 2**31))
        self._boots.add(boot)
        bus = SimBus(self, service, keys, links=links, bus_cfg=bus_cfg, boot=boot, link_seed=link_seed)
        self._buses.append(bus)
        self._token(keys, str(service), +1)
        return bus

    def schedule(self, t: float, fn: Callable[..., None], *args: Any) -> None:
        """Run fn(*args) at simulated time t (>= now); after every event already due at t."""
        if not t >= self._now:
            raise ConfigError(f"cannot schedule an event at t = {t} s before now = {self._now} s")
        heapq.heappush(self._heap, (t, next(self._counter), fn, args))

    def run_until(self, t: float) -> None:
        """Run every event due at or before t (s), then leave the clock at t."""
        if not t >= self._now:
            raise ConfigError(f"run_until t = {t} s is before now = {self._now} s")
        heap = self._heap
        calls = self._calls
        pop = heapq.heappop
        while True:
            if calls:
                self._run_calls()
            if not (heap and heap[0][0] <= t):
                break
            when, _, fn, args = pop(heap)
            self._now = when
            fn(*args)
        self._now = t

    def run_for(self, dt: float) -> None:
        if not dt >= 0:
            raise ConfigError(f"run_for dt must be >= 0 s, got {dt}")
        self.run_until(self._now + dt)

    def skip_to(self, t: float) -> None:
        """Advance to t (s) over a span where nothing is due but timer ticks (health, a dashboard's
        scene), without running those ticks: what else is due before t (a delivery a link delays) runs
        first, then each timer's next tick becomes its first at or after t (a replay's long pause)."""
        if not t >= self._now:
            raise ConfigError(f"skip_to t = {t} s is before now = {self._now} s")
        heap = self._heap
        last = max((when for when, _, fn, _ in heap if when < t and not _is_tick(fn)), default=None)
        if last is not None:
            self.run_until(last)
        for i, (when, n, fn, args) in enumerate(heap):
            if when < t and _is_tick(fn):
                timer, _ = args
                k = max(math.ceil((t - timer.first) / timer.period), 0)
                heap[i] = (timer.first + k * timer.period, n, fn, (timer, k))
        heapq.heapify(heap)
        self.run_until(t)

    def pending(self) -> int:
        """Events in the heap (timers included)."""
        return len(self._heap)

    def inject(self, key_or_topic: str | Topic, payload: bytes, *, keys: Keys | None = None,
               service: str | None = None) -> None:
        """Put raw bytes on a key, as a foreign publisher would; every matching subscription
        receives them through its link and validation. A Topic is resolved with `keys` (default: the
        Keys shared by every bus of this loop), and `service` for HEALTH."""
        if isinstance(key_or_topic, Topic):
            if keys is None:
                roots = {b.keys for b in self._buses}
                if len(roots) != 1:
                    raise ConfigError(f"inject({key_or_topic!r}) needs keys=: the loop's buses use "
                                      f"{len(roots)} different Keys")
                keys = roots.pop()
            key = keys.key(key_or_topic, service)
        else:
            key = key_or_topic
        self._send(key, payload)

    def tap(self, callback: Callable[[str, bytes, float], None]) -> None:
        """Call callback(key, payload, now) for every payload put on the loop (published or injected),
        as it is put, before any delivery: a recorder's view of the wire. A tap schedules nothing and
        draws nothing, so the simulation runs exactly as without it."""
        self._taps.append(callback)

    # Routing, used by SimBus.

    def _route(self, key: str) -> list[tuple[SimBus, Subscription]]:
        route = self._routes.get(key)
        if route is None:
            route = [(bus, sub) for bus, sub in self._subs if key_matches(sub.key, key)]
            self._routes[key] = route
        return route

    def _add_sub(self, bus: SimBus, sub: Subscription) -> None:
        self._subs.append((bus, sub))
        self._routes.clear()

    def _remove_bus(self, bus: SimBus) -> None:
        self._subs = [(b, s) for b, s in self._subs if b is not bus]
        self._routes.clear()
        self._watchers = [(b, cb) for b, cb in self._watchers if b is not bus]
        self._token(bus.keys, str(bus.service), -1)

    def _post(self, bus: SimBus, fn: Callable[[], None]) -> None:
        self._calls.append((bus, fn))

    def _run_calls(self) -> None:
        calls = self._calls
        while calls:
            bus, fn = calls.popleft()
            if not bus._closed:
                bus._call(CALL, fn)

    # Liveliness: one token per open bus, counted per (keys, name) as zenoh keys them.

    def _token(self, keys: Keys, name: str, change: int) -> None:
        count = self._tokens.get((keys, name), 0) + change
        self._tokens[(keys, name)] = count
        if (count == 1 and change > 0) or count == 0:
            for bus, callback in self._watchers:
                if bus.keys == keys:
                    self._tell(bus, callback, name, count > 0)

    def _watch(self, bus: SimBus, callback: LivelinessCallback) -> None:
        self._watchers.append((bus, callback))
        for (keys, name), count in self._tokens.items():
            if count > 0 and keys == bus.keys:
                self._tell(bus, callback, name, True)

    def _tell(self, bus: SimBus, callback: LivelinessCallback, name: str, alive: bool) -> None:
        # Delivered as an event at the current time, as zenoh delivers it after the change.
        self.schedule(self._now, bus._on_liveliness, callback, name, alive)

    def _send(self, key: str, payload: bytes) -> None:
        now = self._now
        if self._taps:
            for tap in self._taps:
                tap(key, payload, now)
        heap = self._heap
        counter = self._counter
        due: list[tuple[SimBus, Subscription]] = []  # zero delay: delivered now, in route order
        for bus, sub in self._route(key):
            delay = bus._arrive(sub)
            if delay is None:
                continue
            if delay == 0.0:
                due.append((bus, sub))
            else:
                heapq.heappush(heap, (now + delay, next(counter), bus._deliver, (sub, key, payload)))
        # One event for all of them: separate events would have had consecutive counters at `now`,
        # so nothing could run between them; this order is the same, with fewer heap operations.
        if len(due) == 1:
            bus, sub = due[0]
            heapq.heappush(heap, (now, next(counter), bus._deliver, (sub, key, payload)))
        elif due:
            heapq.heappush(heap, (now, next(counter), _deliver_all, (due, key, payload)))


def _is_tick(fn: Callable[..., None]) -> bool:
    """A timer's tick event (SimBus._tick, args (timer, k): tick k due at timer.first + k timer.period)."""
    return getattr(fn, "__func__", None) is SimBus._tick


def _deliver_all(due: list[tuple[SimBus, Subscription]], key: str, payload: bytes) -> None:
    for bus, sub in due:
        bus._deliver(sub, key, payload)


class SimBus(BusCore):
    """A service's bus on a SimLoop; make it with `loop.bus(...)`."""

    def __init__(self, loop: SimLoop, service: str, keys: Keys, *, links: Iterable[LinkConfig],
                 bus_cfg: BusConfig, boot: int, link_seed: int | None = None) -> None:
        super().__init__(service, keys, links=links, bus_cfg=bus_cfg,
                         link_seed=loop.seed if link_seed is None else link_seed, boot=boot)
        self.loop = loop
        self._timers: list[_Timer] = []
        self._closed = False
        self._start()

    def now(self) -> float:
        return self.loop._now

    @property
    def time_scale(self) -> float:
        return self.loop.time_scale

    @property
    def mission_start(self) -> float:
        return self.loop.mission_start

    def call_soon(self, fn: Callable[[], None]) -> None:
        """Run fn() in the loop's thread at its current simulated time, before its next event
        (safe from any thread)."""
        self.loop._post(self, fn)

    def watch_liveliness(self, callback: LivelinessCallback) -> None:
        """callback(name, alive) for every bus of this loop with these Keys: open ones at once
        (as events at the current time), then each one built (True) or closed (False)."""
        self.loop._watch(self, callback)

    def _on_liveliness(self, callback: LivelinessCallback, name: str, alive: bool) -> None:
        if not self._closed:
            self._call(LIVELINESS, callback, (name, alive))

    def every(self, period: float, callback: TimerCallback, *, start: float | None = None) -> None:
        if not (math.isfinite(period) and period > 0):
            raise ConfigError(f"timer period must be a positive finite number of s, got {period!r}")
        first = self.loop._now + period if start is None else start
        if not first >= self.loop._now:
            raise ConfigError(f"timer start {first} s is before now = {self.loop._now} s")
        timer = _Timer(callback, first, period)
        self._timers.append(timer)
        self.loop.schedule(first, self._tick, timer, 0)

    def _tick(self, timer: _Timer, k: int) -> None:
        if not timer.active:
            return
        loop = self.loop
        self._run_timer(timer.callback, loop._now)
        # k-th tick at first + k period: no accumulated rounding (later than now: schedule()'s check holds).
        heapq.heappush(loop._heap, (timer.first + (k + 1) * timer.period, next(loop._counter), self._tick,
                                    (timer, k + 1)))

    def _send(self, key: str, payload: bytes) -> None:
        self.loop._send(key, payload)

    def _declare(self, sub: Subscription) -> None:
        self.loop._add_sub(self, sub)

    def publish(self, topic: Topic | str, msg: Message, *, service: str | None = None) -> None:
        if self._closed:
            self._drop(str(topic), "bus_closed", "publish on a closed SimBus")
            return
        super().publish(topic, msg, service=service)

    def close(self) -> None:
        """Stop this bus's timers and subscriptions (pending deliveries to it are discarded)."""
        if self._closed:
            return
        self._closed = True
        for timer in self._timers:
            timer.active = False
        for sub in self._subs:
            sub.active = False
        self.loop._remove_bus(self)
