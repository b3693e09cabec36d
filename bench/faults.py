"""`uwbquad bench faults`: fly each fault on real zenoh and measure it against the fault goals.

The stack runs as `uwbquad up` runs it (a router in `up`'s process, every node its own OS process
under `up`'s supervisor); this module starts `uwbquad up` as a subprocess (bench/ sits below app/)
and watches the vehicle from a client session of its own. The router restart needs a router outside
`up`, so it flies on a second stack: `uwbquad router` plus `uwbquad up --connect`.

Each fault gives:
- gap (s): how long the affected topic was silent at the bench's client. A kill: from the kill to the
  first message of the restarted node (a new boot); the router: the longest silence of `cmd` (the
  whole loop: truth -> fix -> estimate -> cmd crosses the router); a forged message: the longest
  silence of the forged topic at the bench's own receive path, the same as every service's (a
  forged sequence number that poisoned it would silence the topic for good); the anchor loss: from
  the anchors' return until the estimate is no longer position_lost.
- worst (m): the worst horizontal distance of the true position from the setpoint (x, y), from the
  fault until RECOVERY s after the topic resumed.
- the refusal counters that moved (ServiceHealth.dropped of each service, and the bench's own).
Goals (GAP_GOAL, DEVIATION_GOAL): the topic resumes within 2 s and the vehicle stays within 0.5 m.
All anchors lost for LOSS_S: the vehicle ends the loss within LOSS_GOAL of where it began plus the
drift of level flight (speed at the loss's start times LOSS_S), and is back within BACK_GOAL of the
setpoint BACK_AFTER s after the anchors return.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import logging
import math
import os
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
import uuid
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import IO, Any

import msgspec
import zenoh

from uwbquad.common.bus.bundle import MAX_BUNDLE_ENTRIES, bundle_key, pack
from uwbquad.common.bus.zenoh_bus import ZenohBus
from uwbquad.common.bus.zenoh_config import RECONNECT, make_config
from uwbquad.common.config import StackConfig
from uwbquad.common.constraints import BOOT
from uwbquad.common.errors import ConfigError
from uwbquad.common.keys import Keys, Topic
from uwbquad.common.messages import (
    SCHEMA_VERSION,
    AnchorCommand,
    Command,
    Estimate,
    Message,
    ServiceHealth,
    Setpoint,
    TruthState,
    UwbFix,
    encode,
)
from uwbquad.common.vocabulary import NodeName

log = logging.getLogger(__name__)

GAP_GOAL = 2.0          # s: the affected topic resumes within this
DEVIATION_GOAL = 0.5    # m: the vehicle stays this near the setpoint
LOSS_S = 5.0            # s every anchor is lost (the occlusion schedule, 20 s to 25 s)
LOSS_GOAL = 0.5         # m from where the loss began, beyond the drift of level flight
BACK_GOAL = 0.1         # m from the setpoint ...
BACK_AFTER = 3.0        # ... this long after the anchors return
RECOVERY = 5.0          # s the vehicle is watched after the topic resumed
HOVER_WITHIN = 0.15     # m: the vehicle is hovering (a fault is flown only from a hover)
START_TIMEOUT = 180.0   # s for the stack to start and the vehicle to reach its hover
SEQ_MAX = 2**64 - 1
FLOOD = 20_000          # messages with fresh boot ids
LAYOUT_ANCHORS = 100_000

KILLED: dict[str, tuple[NodeName, str]] = {  # fault -> (node, the topic it publishes)
    "kill-plant": (NodeName.PLANT, Topic.TRUTH.value),
    "kill-uwb": (NodeName.UWB, Topic.FIX.value),
    "kill-estimator": (NodeName.ESTIMATOR, Topic.ESTIMATE.value),
    "kill-controller": (NodeName.CONTROLLER, Topic.CMD.value),
    "kill-dashboard": (NodeName.DASHBOARD, "page"),  # what a person sees: the page answers again
}
FORGED = ("forged-seq-cmd", "forged-seq-truth", "forged-cmd", "forged-setpoint", "forged-layout", "forged-bundle",
          "boot-flood")
FAULTS: tuple[str, ...] = (*KILLED, "router-restart", "anchors-lost", *FORGED)


@dataclass
class FaultResult:
    """One fault flown: gap and worst as in the module docstring (None: never resumed), the goals
    each with its verdict, the refusal counters that moved ("service: topic/reason" -> count)."""

    fault: str
    topic: str
    gap: float | None
    worst: float
    goals: dict[str, bool]
    refusals: dict[str, int] = field(default_factory=dict)
    note: str = ""

    @property
    def passed(self) -> bool:
        return all(self.goals.values())


def parse_only(text: str | None) -> list[str]:
    """--only LIST: comma-separated fault names, each one of FAULTS (ConfigError naming the stranger)."""
    if not text:
        return list(FAULTS)
    names = [s.strip() for s in text.split(",") if s.strip()]
    unknown = [n for n in names if n not in FAULTS]
    if unknown or not names:
        raise ConfigError(f"--only: unknown fault {', '.join(unknown) or repr(text)}; faults are {', '.join(FAULTS)}")
    return [n for n in FAULTS if n in names]


class _Watch:
    """What the bench's client sees: arrival (monotonic s, boot) of each topic, the truth's track,
    the latest message of each topic and every service's latest health."""

    def __init__(self, bus: ZenohBus) -> None:
        self.lock = threading.Lock()
        self.arrivals: dict[str, list[tuple[float, int]]] = {}
        self.track: list[tuple[float, float, float, float, float]] = []  # t, x, y, vx, vy
        self.latest: dict[str, Message] = {}
        self.health: dict[str, ServiceHealth] = {}
        self.lost: list[tuple[float, bool]] = []  # estimate arrivals: (t, position_lost)
        for topic, kind in ((Topic.TRUTH, TruthState), (Topic.FIX, UwbFix), (Topic.ESTIMATE, Estimate),
                            (Topic.CMD, Command)):
            bus.subscribe(topic, kind, self._keeper(topic.value))
        bus.subscribe(Topic.HEALTH, ServiceHealth, self._on_health, service="*")

    def _keeper(self, name: str) -> Callable[[Any], None]:
        def keep(m: Message) -> None:
            now = time.monotonic()
            with self.lock:
                self.arrivals.setdefault(name, []).append((now, m.boot))
                self.latest[name] = m
                if isinstance(m, TruthState):
                    self.track.append((now, m.position[0], m.position[1], m.velocity[0], m.velocity[1]))
                elif isinstance(m, Estimate):
                    self.lost.append((now, m.position_lost))
        return keep

    def _on_health(self, m: ServiceHealth) -> None:
        now = time.monotonic()
        with self.lock:
            self.health[m.service] = m
            self.arrivals.setdefault(f"{Topic.HEALTH.value}/{m.service}", []).append((now, m.boot))

    def boot_of(self, topic: str) -> int | None:
        with self.lock:
            got = self.arrivals.get(topic)
            return got[-1][1] if got else None

    def first_new_boot(self, topic: str, since: float, old: int | None) -> float | None:
        with self.lock:
            return next((t for t, b in self.arrivals.get(topic, []) if t >= since and b != old), None)

    def longest_silence(self, topic: str, t0: float, t1: float) -> float:
        """The longest time without `topic` within [t0, t1] (t1 - t0 if none came)."""
        with self.lock:
            times = [t for t, _ in self.arrivals.get(topic, []) if t0 <= t <= t1]
        edges = [t0, *times, t1]
        return max(b - a for a, b in itertools.pairwise(edges))

    def error(self, reference: Sequence[float], t: float | None = None) -> float:
        """Horizontal distance (m) of the truth from reference, now or nearest before t."""
        with self.lock:
            rows = self.track if t is None else [r for r in self.track if r[0] <= t]
            if not rows:
                return math.inf
            row = rows[-1]
        return math.hypot(row[1] - reference[0], row[2] - reference[1])

    def row_at(self, t: float) -> tuple[float, float, float, float, float]:
        with self.lock:
            return min(self.track, key=lambda r: abs(r[0] - t))

    def worst(self, reference: Sequence[float], t0: float, t1: float) -> float:
        with self.lock:
            errs = [math.hypot(x - reference[0], y - reference[1]) for t, x, y, _, _ in self.track if t0 <= t <= t1]
        return max(errs, default=math.inf)

    def dropped(self) -> dict[str, int]:
        with self.lock:
            return {f"{s}: {k}": n for s, h in self.health.items() for k, n in h.dropped.items()}


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "uwbquad.app.cli", "--log-level", "WARNING", *args]


class _Lines:
    """A child's merged output, read in a thread (kept for a one-line error)."""

    def __init__(self, proc: subprocess.Popen[bytes]) -> None:
        self.lines: list[str] = []
        assert proc.stdout is not None
        threading.Thread(target=self._read, args=(proc.stdout,), daemon=True).start()

    def _read(self, stream: IO[bytes]) -> None:
        for raw in stream:
            self.lines.append(raw.decode(errors="replace").rstrip())

    def has(self, text: str) -> bool:
        return any(text in line for line in list(self.lines))

    def last_error(self) -> str:
        return next((ln for ln in reversed(self.lines) if ln.strip()), "no output")


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait(cond: Callable[[], bool], timeout: float, what: str, poll: float = 0.02) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise ConfigError(f"bench faults: gave up after {timeout:.0f} s waiting for {what}")
        time.sleep(poll)


class _Stack:
    """`uwbquad up` (and, with external_router, a `uwbquad router` it connects to) as subprocesses."""

    def __init__(self, config_file: Path, *, dashboard: bool, external_router: bool) -> None:
        self.endpoint = f"tcp/127.0.0.1:{_free_port()}"
        self.router_cmd = _cli("router", "--listen", self.endpoint)
        self.router: subprocess.Popen[bytes] | None = None
        if external_router:
            self.router = self._popen(self.router_cmd)
            placement = ["--connect", self.endpoint]
        else:
            placement = ["--listen", self.endpoint]
        self.dashboard_port = _free_port() if dashboard else None
        shown = ["--port", str(self.dashboard_port)] if self.dashboard_port else ["--no-dashboard"]
        self.up = self._popen(_cli("up", "--config", str(config_file), *placement, *shown))
        self.out = _Lines(self.up)

    @staticmethod
    def _popen(cmd: list[str]) -> subprocess.Popen[bytes]:
        return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                env=dict(os.environ, PYTHONUNBUFFERED="1"))

    def wait_running(self) -> None:
        _wait(lambda: self.out.has("Ctrl-C stops everything") or self.up.poll() is not None, START_TIMEOUT,
              "uwbquad up to start its nodes")
        if self.up.poll() is not None:
            raise ConfigError(f"bench faults: uwbquad up exited ({self.up.returncode}): {self.out.last_error()}")

    def child_pid(self, node: NodeName) -> int:
        """The pid of `up`'s child running `node` (its direct child whose command line runs it)."""
        for entry in os.scandir("/proc"):
            if not entry.name.isdigit():
                continue
            try:
                stat = Path(f"/proc/{entry.name}/stat").read_text()
                cmdline = Path(f"/proc/{entry.name}/cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                continue
            ppid = int(stat.rpartition(")")[2].split()[1])
            if ppid == self.up.pid and f" run {node} " in cmdline:
                return int(entry.name)
        raise ConfigError(f"bench faults: uwbquad up runs no {node}")

    def restart_router(self, delay: float) -> None:
        assert self.router is not None
        self.router.kill()
        self.router.wait()
        time.sleep(delay)  # the router unit's RestartSec
        self.router = self._popen(self.router_cmd)

    def close(self) -> None:
        for proc in (self.up, self.router):
            if proc is not None and proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in (self.up, self.router):
            if proc is None:
                continue
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


class _Bench:
    """One stack, its watch, and an attacker's raw session: flies faults one after another."""

    def __init__(self, stack: _Stack, cfg: StackConfig) -> None:
        self.stack, self.cfg = stack, cfg
        self.keys = Keys(cfg.root, cfg.vehicle)
        self.reference = cfg.controller.reference
        # The bench's client rejoins a restarted router as the stack's do (app/launcher.py).
        conf = make_config(mode="client", connect=[stack.endpoint], wait_for_router=True,
                           extra=[f"connect/retry:{RECONNECT}"])
        self.bus = ZenohBus.from_config("bench", cfg, conf=conf, links=False)
        self.watch = _Watch(self.bus)
        self._stop = threading.Event()
        self._spinner = threading.Thread(target=self.bus.spin, args=(self._stop,), daemon=True)
        self._spinner.start()
        self.raw = zenoh.open(make_config(mode="client", connect=[stack.endpoint], wait_for_router=True))

    def close(self) -> None:
        self._stop.set()
        self.bus.stop()
        self._spinner.join(5)
        self.bus.close()
        self.raw.close()

    def hovering(self) -> None:
        """Wait until the vehicle has held within HOVER_WITHIN of the setpoint for 1 s."""
        since: list[float] = []

        def steady() -> bool:
            now = time.monotonic()
            if self.watch.error(self.reference) >= HOVER_WITHIN:
                since.clear()
                return False
            since[:] = since or [now]
            return now - since[0] >= 1.0

        _wait(steady, START_TIMEOUT, f"the vehicle to hover within {HOVER_WITHIN} m of the setpoint")

    def put(self, topic: Topic, payload: bytes) -> None:
        self.raw.put(self.keys.key(topic), payload)

    def refusals(self, before: dict[str, int], before_own: dict[str, int]) -> dict[str, int]:
        """Counters that moved since `before`, after every service published its health again."""
        time.sleep(1.5 * self.cfg.bus.health_period)
        moved = {k: n - before.get(k, 0) for k, n in self.watch.dropped().items() if n != before.get(k, 0)}
        own = self.bus.drop_counts()
        moved.update({f"bench: {k}": n - before_own.get(k, 0) for k, n in own.items() if n != before_own.get(k, 0)})
        return moved

    def standard(self, fault: str, topic: str, t0: float, gap: float | None, before: dict[str, int],
                 before_own: dict[str, int], *, refused: bool = False, note: str = "") -> FaultResult:
        t_end = t0 + (gap if gap is not None else 0.0) + RECOVERY
        time.sleep(max(0.0, t_end - time.monotonic()))
        worst = self.watch.worst(self.reference, t0, t_end)
        moved = self.refusals(before, before_own)
        goals = {f"resumes within {GAP_GOAL:g} s": gap is not None and gap <= GAP_GOAL,
                 f"stays within {DEVIATION_GOAL:g} m": worst <= DEVIATION_GOAL}
        if refused:
            goals["refused and counted"] = bool(moved)
        return FaultResult(fault, topic, gap, worst, goals, moved, note)

    def kill(self, fault: str) -> FaultResult:
        node, topic = KILLED[fault]
        victim = self.stack.child_pid(node)
        old = self.watch.boot_of(topic)
        before, before_own = self.watch.dropped(), self.bus.drop_counts()
        os.kill(victim, signal.SIGKILL)
        t0 = time.monotonic()
        if node is NodeName.DASHBOARD:
            back = self._page_back(t0, victim)
        else:
            with contextlib.suppress(ConfigError):
                _wait(lambda: self.watch.first_new_boot(topic, t0, old) is not None, 30.0, f"{topic} again")
            back = self.watch.first_new_boot(topic, t0, old)
        return self.standard(fault, topic, t0, None if back is None else back - t0, before, before_own)

    def _page_back(self, t0: float, victim: int) -> float | None:
        """When the dashboard's page answered 200 again from a restarted dashboard (None: not in 30 s)."""
        url = f"http://127.0.0.1:{self.stack.dashboard_port}/"
        while time.monotonic() - t0 < 30.0:
            with contextlib.suppress(OSError, ConfigError), urllib.request.urlopen(url, timeout=0.5) as page:
                if page.status == 200 and self.stack.child_pid(NodeName.DASHBOARD) != victim:
                    return time.monotonic()
            time.sleep(0.02)
        return None

    def router_restart(self, fault: str) -> FaultResult:
        topic = Topic.CMD.value
        before, before_own = self.watch.dropped(), self.bus.drop_counts()
        t0 = time.monotonic()
        self.stack.restart_router(0.2)
        with contextlib.suppress(ConfigError):
            _wait(lambda: (self.watch.arrivals[topic][-1][0] > t0 + 0.25), 30.0, f"{topic} after the restart")
        resumed = self.watch.arrivals[topic][-1][0] > t0 + 0.25
        gap = self.watch.longest_silence(topic, t0, time.monotonic()) if resumed else None
        return self.standard(fault, topic, t0, gap, before, before_own, note="router killed, back after 0.2 s")

    def anchors_lost(self, fault: str) -> FaultResult:
        ids = [a.id for a in self.cfg.uwb.anchors]
        before, before_own = self.watch.dropped(), self.bus.drop_counts()
        t0 = time.monotonic()
        for i in ids:
            self.bus.publish(Topic.ANCHOR_CMD, AnchorCommand(stamp=self.bus.now(), anchor_id=i, occluded=True,
                                                             nlos_dropout=1.0))
        start = self.watch.row_at(t0)
        time.sleep(LOSS_S)
        t_return = time.monotonic()
        end = self.watch.row_at(t_return)
        for i in ids:
            self.bus.publish(Topic.ANCHOR_CMD, AnchorCommand(stamp=self.bus.now(), anchor_id=i, occluded=False,
                                                             nlos_dropout=self.cfg.uwb.nlos_dropout))
        time.sleep(BACK_AFTER)
        back = self.watch.error(self.reference, t_return + BACK_AFTER)
        with self.watch.lock:
            engaged = any(lost for t, lost in self.watch.lost if t0 <= t <= t_return)
            relock = next((t for t, lost in self.watch.lost if t >= t_return and not lost), None)
        drift = math.hypot(start[3], start[4]) * LOSS_S
        moved_m = math.hypot(end[1] - start[1], end[2] - start[2])
        worst = self.watch.worst(self.reference, t0, t_return + BACK_AFTER)
        gap = None if relock is None else relock - t_return
        goals = {"failsafe engaged": engaged,
                 f"ends within {LOSS_GOAL:g} m + drift": moved_m <= LOSS_GOAL + drift,
                 f"back within {BACK_GOAL:g} m after {BACK_AFTER:g} s": back <= BACK_GOAL,
                 f"re-acquires within {GAP_GOAL:g} s": gap is not None and gap <= GAP_GOAL}
        moved = self.refusals(before, before_own)
        return FaultResult(fault, f"{Topic.ESTIMATE.value} (lock)", gap, worst, goals, moved,
                           f"moved {moved_m:.2f} m in the loss (drift allowance {drift:.2f} m); "
                           f"{back:.3f} m off {BACK_AFTER:g} s after the return")

    def forged(self, fault: str) -> FaultResult:
        before, before_own = self.watch.dropped(), self.bus.drop_counts()
        now = self.bus.now()
        fresh = random.randrange(1, int(BOOT.lt or 2**31) - FLOOD)  # a boot id no node has
        note = ""
        if fault in ("forged-seq-cmd", "forged-seq-truth"):
            topic = Topic.CMD if fault == "forged-seq-cmd" else Topic.TRUTH
            with self.watch.lock:
                real = self.watch.latest[topic.value]
            t0 = time.monotonic()
            self.put(topic, encode(msgspec.structs.replace(real, seq=SEQ_MAX)))  # the victim's boot
            note = f"seq 2^64-1 with the publisher's boot {real.boot}"
        elif fault == "forged-cmd":
            topic = Topic.CMD
            t0 = time.monotonic()
            self.put(topic, encode(Command(stamp=now, boot=fresh, u=[1e9, 1e9, 1e9], saturated=False, fix_stamp=now)))
            note = "u = 1e9 from a stranger's boot"
        elif fault == "forged-setpoint":
            topic = Topic.CMD  # the controller's output shows whether it took the setpoint
            t0 = time.monotonic()
            self.put(Topic.SETPOINT, encode(Setpoint(stamp=now, boot=fresh, reference=[1e9, 1e9, 0.0])))
            note = "setpoint (1e9, 1e9) m"
        elif fault == "forged-layout":
            topic = Topic.HEALTH
            n = LAYOUT_ANCHORS
            body = {"t": "anchors", "v": SCHEMA_VERSION, "stamp": now, "seq": 0, "boot": fresh,
                    "anchor_ids": list(range(n)), "positions": [float(i % 7) for i in range(3 * n)],
                    "occluded": [False] * n, "nlos_bias": [0.6] * n, "nlos_spread": [0.3] * n,
                    "nlos_dropout": [0.3] * n, "heavy_tail": [False] * n}
            payload = msgspec.msgpack.encode(body)  # built by hand: past the layout's limit
            t0 = time.monotonic()
            self.put(Topic.ANCHORS, payload)
            note = f"{n} anchors, {len(payload) / 1e6:.1f} MB"
        elif fault == "forged-bundle":  # a fleet bundle (common/bus/bundle.py) on the commands' bundle key
            topic = Topic.CMD
            key = bundle_key(self.keys.root, Topic.CMD.value)
            command = encode(Command(stamp=now, boot=fresh, u=[1e9, 1e9, 1e9], saturated=False, fix_stamp=now))
            ghosts = [f"ghost{k}" for k in range(MAX_BUNDLE_ENTRIES - 1)]
            t0 = time.monotonic()
            self.raw.put(key, b"\xc1 not a bundle")
            self.raw.put(key, pack([self.keys.vehicle, *ghosts], [command] * MAX_BUNDLE_ENTRIES))
            note = (f"a garbage bundle, then u = 1e9 for {self.keys.vehicle} from a stranger's boot among "
                    f"{len(ghosts)} entries for vehicles nobody flies")
        else:  # boot-flood: setpoints at the setpoint flown, each from a fresh boot
            topic = Topic.CMD
            pid = self.stack.child_pid(NodeName.CONTROLLER)
            rss0 = _rss_mb(pid)
            payloads = [encode(Setpoint(stamp=now, boot=fresh + k, reference=list(self.reference)))
                        for k in range(FLOOD)]
            t0 = time.monotonic()
            pub = self.raw.declare_publisher(self.keys.key(Topic.SETPOINT),
                                             congestion_control=zenoh.CongestionControl.BLOCK)
            for p in payloads:
                pub.put(p)
            pub.undeclare()
            sent = time.monotonic()
            time.sleep(2.0)
            note = f"{FLOOD} setpoints put in {sent - t0:.2f} s; controller RSS {rss0:.0f} -> {_rss_mb(pid):.0f} MB"
        name = topic.value if topic is not Topic.HEALTH else f"{Topic.HEALTH.value}/{NodeName.DASHBOARD}"
        time.sleep(RECOVERY)
        gap = self.watch.longest_silence(name, t0, time.monotonic())
        return self.standard(fault, name, t0, gap, before, before_own, refused=True, note=note)


def _rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return math.nan


def _config_file(folder: Path) -> tuple[StackConfig, Path]:
    """The default stack in a key root of its own, without the default occlusion (the deviation
    measured is each fault's alone)."""
    cfg = StackConfig()
    cfg = replace(cfg, root=f"bench/{uuid.uuid4().hex[:12]}", uwb=replace(cfg.uwb, occlusion_schedule=()))
    path = folder / "stack.json"
    path.write_text(json.dumps({"root": cfg.root, "uwb": {"occlusion_schedule": []}}))
    return cfg, path


@contextlib.contextmanager
def _flying(folder: Path, *, dashboard: bool, external_router: bool) -> Iterator[_Bench]:
    cfg, path = _config_file(folder)
    stack = _Stack(path, dashboard=dashboard, external_router=external_router)
    try:
        stack.wait_running()
        bench = _Bench(stack, cfg)
        try:
            bench.hovering()
            yield bench
        finally:
            bench.close()
    finally:
        stack.close()


def run_faults(only: Sequence[str] = FAULTS, json_path: Path | None = None,
               progress: Callable[[FaultResult], None] | None = None) -> list[FaultResult]:
    """Fly each fault of `only` (FAULTS order) and measure it; write the results to json_path."""
    results: list[FaultResult] = []

    def done(r: FaultResult) -> None:
        results.append(r)
        if progress is not None:
            progress(r)

    on_main = [f for f in only if f != "router-restart"]
    with tempfile.TemporaryDirectory(prefix="uwbquad-faults-") as tmp:
        if on_main:
            with _flying(Path(tmp), dashboard="kill-dashboard" in on_main or "forged-layout" in on_main,
                         external_router=False) as bench:
                for fault in on_main:
                    bench.hovering()
                    if fault in KILLED:
                        done(bench.kill(fault))
                    elif fault == "anchors-lost":
                        done(bench.anchors_lost(fault))
                    else:
                        done(bench.forged(fault))
        if "router-restart" in only:
            with _flying(Path(tmp), dashboard=False, external_router=True) as bench:
                done(bench.router_restart("router-restart"))
    results.sort(key=lambda r: FAULTS.index(r.fault))
    if json_path is not None:
        json_path.write_text(json.dumps([{**asdict(r), "passed": r.passed} for r in results], indent=2) + "\n")
    return results


def report(results: Sequence[FaultResult]) -> str:
    """The table: one row per fault, then the refusal counters and notes."""
    head = f"{'fault':<17} {'topic':<18} {'gap s':>6} {'worst m':>8}  verdict  goals missed"
    rows = [head, "-" * len(head)]
    for r in results:
        gap = "never" if r.gap is None else f"{r.gap:.2f}"
        missed = ", ".join(g for g, ok in r.goals.items() if not ok) or "-"
        rows.append(f"{r.fault:<17} {r.topic:<18} {gap:>6} {r.worst:>8.3f}  {'PASS' if r.passed else 'FAIL':<7}  "
                    f"{missed}")
    rows.append("")
    for r in results:
        counters = ", ".join(f"{k} +{n}" for k, n in sorted(r.refusals.items())) or "none"
        rows.append(f"{r.fault}: refusals {counters}" + (f"; {r.note}" if r.note else ""))
    passed = sum(r.passed for r in results)
    rows.append(f"\n{passed} of {len(results)} faults met their goals (resume within {GAP_GOAL:g} s, stay within "
                f"{DEVIATION_GOAL:g} m; all anchors lost: within {LOSS_GOAL:g} m + drift, back within "
                f"{BACK_GOAL:g} m {BACK_AFTER:g} s after)")
    return "\n".join(rows)
