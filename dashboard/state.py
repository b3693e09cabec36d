"""What the dashboard knows, with no GUI in it: the latest message of each kind, the plot rows and
trails, the anchors as the UWB service reports them, the commands people asked for, what was sent
or refused, and which services are alive and what they dropped. `dashboard/app.py` draws it.

Times: every `now` here is bus time (s), the clock of the messages' stamps. People read mission
time, `now - mission_start` (s since the mission started). A widget a person just changed is held
for WIDGET_HOLD s of wall time (WIDGET_HOLD * time_scale bus s) before reported state overwrites it.

Threads: `request` (a person's command, from any thread) and `on_liveliness` may run outside the
bus thread and take a lock; everything else runs in the bus thread (callbacks, drain, the view's
timers). Positions are m in the world frame ENU, attitudes ZYX Euler angles in rad (see scene.py).
"""

from __future__ import annotations

import logging
import math
import queue
import threading
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, TypeVar

import msgspec
import numpy as np
import scipy.stats

from uwbquad.common.bus.base import Bus
from uwbquad.common.config import StackConfig
from uwbquad.common.errors import ConfigError
from uwbquad.common.keys import Topic
from uwbquad.common.messages import (
    AnchorHealthSet,
    AnchorLayout,
    Estimate,
    Message,
    RangeSet,
    ServiceHealth,
    Setpoint,
    TdoaSet,
    TruthState,
    UwbFix,
)
from uwbquad.common.model import N_MEAS, PHI, PSI, THETA, X, Y
from uwbquad.common.vocabulary import EstimatorKind, NodeName
from uwbquad.dashboard import commands
from uwbquad.dashboard.scene import (
    AnchorState,
    RoomBounds,
    SceneFrame,
    classify_anchors,
    ray_segments,
)

log = logging.getLogger(__name__)

TRAIL_POINTS = 60    # trail length, in scene frames (2.4 s of wall time at 25 Hz)
FIX_HISTORY = 40     # raw fixes shown (2 s at the 20 Hz UWB rate)
PLOT_WINDOW = 30.0   # s of mission time shown in the plots
PLOT_ROWS = 2000     # at most this many plot samples kept
WIDGET_HOLD = 2.0    # s (wall) a widget a person changed is not overwritten by reported state
HEALTH_SLACK = 1.0   # s (wall) beyond 3 health periods before a service without liveliness is "silent"
STATUS_LINES = 4     # command results shown under "Messages"
# Counters that are no rejected message: emulated link loss, and sequence bookkeeping (the message
# itself was delivered).
NOT_COUNTED_AS_REJECTED = ("link_loss", "seq_resync", "publisher_expired", "publisher_evicted")
MAX_NODES = 32       # services whose health and liveliness are kept; a stranger's beyond are not
MAX_PENDING = 256    # commands waiting for the bus thread; more are refused at once (a flood of clicks)
MAX_REASONS = 4      # "topic/reason" counters listed per service
SERVICE_ORDER = tuple(NodeName)
# Plot row columns: [t mission s, ref x, truth x, est x, ref y, truth y, est y, |error| m, L_k, nis].
PLOT_COLUMNS = ("t", "ref_x", "truth_x", "est_x", "ref_y", "truth_y", "est_y", "error", "L_k", "nis")

K = TypeVar("K")  # the key of a merged measurement: an anchor id or an anchor pair

Widget = str  # "estimator" or "anchor<id>": a widget whose shown value follows reported state


def anchor_widget(anchor_id: int) -> Widget:
    return f"anchor{anchor_id}"


# What a person asks for (read from the widgets in viser's threads, built into messages in the bus
# thread, so every check and publish happens there).

POSITION_LOST_MARK = "\N{LARGE RED CIRCLE}"  # markdown has no colour; the mark is red in every font


@dataclass(frozen=True)
class SetpointRequest:
    x: float    # m ENU
    y: float    # m ENU
    psi: float  # rad

    def describe(self) -> str:
        return f"setpoint x={self.x:g} m y={self.y:g} m psi={self.psi:g} rad"


@dataclass(frozen=True)
class EstimatorRequest:
    kind: str
    sigma: float
    what: Literal["switch", "sigma", "reset"]

    def describe(self) -> str:
        if self.what == "switch":
            label = EstimatorKind(self.kind).label if self.kind in set(EstimatorKind) else self.kind
            return f"estimator {label} (sigma {self.sigma:g})"
        return "estimator reset" if self.what == "reset" else f"estimator sigma {self.sigma:g}"


@dataclass(frozen=True)
class OcclusionRequest:
    """Occlude or clear one anchor; a partial AnchorCommand, so the anchor keeps its NLOS settings."""

    anchor_id: int
    occluded: bool

    def describe(self) -> str:
        return f"{'occlude' if self.occluded else 'clear'} anchor {self.anchor_id}"


@dataclass(frozen=True)
class NlosRequest:
    """The same NLOS settings for every anchor, each keeping its occlusion (partial AnchorCommands):
    bias m, spread m (std), extra dropout probability, heavy-tailed excess."""

    nlos_bias: float
    nlos_spread: float
    nlos_dropout: float
    heavy_tail: bool

    def describe(self) -> str:
        return (f"NLOS bias {self.nlos_bias:g} m, spread {self.nlos_spread:g} m, dropout {self.nlos_dropout:g}"
                f"{', heavy-tailed' if self.heavy_tail else ''}")


@dataclass(frozen=True)
class LinkRequest:
    delay: float   # s
    jitter: float  # s
    loss: float    # probability

    def describe(self) -> str:
        return f"link delay {self.delay:g} s jitter {self.jitter:g} s loss {self.loss:g}"


Request = SetpointRequest | EstimatorRequest | OcclusionRequest | NlosRequest | LinkRequest


@dataclass(frozen=True)
class Refusal:
    """A request that was not published: why, the page it came from (`origin`, told by the view) and
    the widget to show reported state again (None: nothing to undo)."""

    what: str
    reason: str
    origin: object | None
    restore: Widget | None


@dataclass(frozen=True)
class LayoutUpdate:
    """What a new AnchorLayout changes on the page: `room` is True when positions changed (rebuild
    the room); `occlusion` is each anchor's reported occlusion to show (anchors a person is changing
    left out); an anchor without a checkbox yet needs one."""

    room: bool
    occlusion: dict[int, bool]


@dataclass(frozen=True)
class ServiceRow:
    """One row of the services table. status: "alive"/"gone" from liveliness, else "alive (health)"
    while health arrives, else "silent"; rejected: dropped messages except emulated link loss."""

    name: str
    status: str
    health: ServiceHealth | None
    rejected: int
    top_drops: tuple[tuple[str, int], ...]


@dataclass(frozen=True)
class GateReport:
    """What the gated KF's chi-square gate did to the estimates seen. `threshold` is the gate on nis
    = nu^T S^-1 nu (chi2.ppf(gate_probability, N_MEAS)); the KF and the gated KF both report that nis.
    steps: KF or gated-KF estimates; above: those with nis > threshold; gated_out: gated-KF estimates
    whose fix was not used; largest_nis: over `steps` (None before the first)."""

    threshold: float
    gate_probability: float
    steps: int
    above: int
    gated_out: int
    largest_nis: float | None


def gate_threshold(gate_probability: float) -> float:
    """The gated KF's gate: chi2.ppf(gate_probability, N_MEAS) on the nis."""
    return float(scipy.stats.chi2.ppf(gate_probability, N_MEAS))


def rejected(dropped: dict[str, int]) -> int:
    return sum(n for k, n in dropped.items() if k.rsplit("/", 1)[-1] not in NOT_COUNTED_AS_REJECTED)


def _merged(old_keys: list[K], old: tuple[list[Any], ...], new_keys: list[K],
            new: tuple[list[Any], ...]) -> tuple[list[K], tuple[list[Any], ...]]:
    """The columns of `old` (one row per key) with the rows `new` names updated, new keys appended."""
    keys, cols = list(old_keys), tuple(list(c) for c in old)
    where = {k: n for n, k in enumerate(keys)}
    for n, k in enumerate(new_keys):
        at = where.get(k)
        if at is None:
            keys.append(k)
            for col, src in zip(cols, new, strict=True):
                col.append(src[n])
        else:
            for col, src in zip(cols, new, strict=True):
                col[at] = src[n]
    return keys, cols


_RANGE_ROWS = ("anchor_ids", "ranges", "valid", "nlos")  # RangeSet's per-range lists
_TDOA_ROWS = ("anchor_i", "anchor_j", "differences", "valid", "nlos")  # TdoaSet's per-pair lists
M = TypeVar("M", RangeSet, TdoaSet)


def _screened(m: M, anchors: Sequence[tuple[int, ...]], rows: tuple[str, ...], layout: dict[int, np.ndarray]
              ) -> tuple[M | None, int, int]:
    """m with only its rows (anchors[k]: the anchors row k names; `rows`: m's per-row lists) whose
    anchors are all in `layout`, each row's first occurrence only (None when none is left), and how
    many rows were left out as (unknown anchor, repeated). Kept rows are merged with later sets, so
    an unknown anchor's would grow them without bound and a repeated row's copy no set updates."""
    keep: list[int] = []
    seen: set[tuple[int, ...]] = set()
    unknown = 0
    for k, key in enumerate(anchors):
        if not all(a in layout for a in key):
            unknown += 1
        elif key not in seen:
            seen.add(key)
            keep.append(k)
    repeated = len(anchors) - unknown - len(keep)
    if not keep:
        return None, unknown, repeated
    if len(keep) < len(anchors):
        m = msgspec.structs.replace(m, **{f: [getattr(m, f)[k] for k in keep] for f in rows})
    return m, unknown, repeated


@dataclass
class _Queued:
    request: Request
    origin: object | None


@dataclass
class _Trails:
    truth: deque[np.ndarray] = field(default_factory=lambda: deque(maxlen=TRAIL_POINTS))
    estimate: deque[np.ndarray] = field(default_factory=lambda: deque(maxlen=TRAIL_POINTS))


class DashboardState:
    """The dashboard's model for the vehicle of `cfg`. mission_start: bus time (s) the mission
    started at; time_scale: bus s per wall s (sets the wall-time holds and freshness in bus time)."""

    def __init__(self, cfg: StackConfig, *, mission_start: float, time_scale: float = 1.0) -> None:
        if not math.isfinite(mission_start):
            raise ConfigError(f"dashboard mission_start must be a finite bus time in s, got {mission_start!r}")
        if not (math.isfinite(time_scale) and time_scale > 0):
            raise ConfigError(f"dashboard time_scale must be a positive number, got {time_scale!r}")
        self.cfg = cfg
        self.mission_start = float(mission_start)
        self.time_scale = float(time_scale)
        self.hold = WIDGET_HOLD * self.time_scale                                     # bus s
        self.fresh_for = 3.0 * cfg.bus.health_period + HEALTH_SLACK * self.time_scale  # bus s

        self.truth: TruthState | None = None
        self.estimate: Estimate | None = None
        self.ranges: RangeSet | None = None
        self.tdoa: TdoaSet | None = None  # TDoA mode's pairs, each pair's latest (on_tdoa)
        self._tdoa_newer = False  # the latest UWB measurement was a TdoaSet (see `measured`)
        self.layout: AnchorLayout | None = None
        self.anchor_health: AnchorHealthSet | None = None  # the range estimator's, latest
        self.reference: tuple[float, float, float] = (
            float(cfg.controller.reference[0]), float(cfg.controller.reference[1]), float(cfg.controller.reference[2]))
        self.fixes: deque[tuple[list[float], bool]] = deque(maxlen=FIX_HISTORY)
        self.health: dict[str, ServiceHealth] = {}
        self._health_at: dict[str, float] = {}  # bus time each service's health last arrived
        self._rows: deque[tuple[float, ...]] = deque(maxlen=PLOT_ROWS)
        self.rows_changed = False
        self._trails = _Trails()

        self.anchor_positions: dict[int, np.ndarray] = {
            a.id: np.asarray(a.position, dtype=float) for a in cfg.uwb.anchors}
        self.anchor_occluded: dict[int, bool] = {a.id: a.id in cfg.uwb.occluded for a in cfg.uwb.anchors}
        self.bounds: RoomBounds = self._room(np.array(list(self.anchor_positions.values())))
        self.layout_changed = False
        self._room_changed = False

        self._lock = threading.Lock()  # guards what other threads touch: holds and liveliness
        self._requests: queue.Queue[_Queued] = queue.Queue(maxsize=MAX_PENDING)
        self._overflow = 0  # requests refused because MAX_PENDING were waiting (under _lock)
        self._held: dict[Widget, float] = {}  # widget -> bus time until which reports do not overwrite it
        self.alive: dict[str, bool] = {}
        self._status: deque[str] = deque(maxlen=STATUS_LINES)
        self.status_changed = True
        self.sent = 0
        self.refused = 0

        self._gate = GateReport(gate_threshold(cfg.estimator.gate_probability), cfg.estimator.gate_probability,
                                0, 0, 0, None)

    def mission_time(self, t: float) -> float:
        """Seconds since the mission started at bus time `t` (s)."""
        return t - self.mission_start

    def attach(self, bus: Bus) -> None:
        """Subscribe to everything the dashboard shows and watch the nodes' liveliness (callbacks run
        in the bus thread)."""
        bus.subscribe(Topic.TRUTH, TruthState, self.on_truth)
        bus.subscribe(Topic.ESTIMATE, Estimate, self.on_estimate)
        bus.subscribe(Topic.FIX, UwbFix, self.on_fix)

        def count(topic: Topic, n: int, boot: int, left_out: tuple[int, int]) -> None:
            for reason, what, k in (("unknown_anchor", "name an anchor the layout does not have", left_out[0]),
                                    ("repeated", "repeat one before them in the set", left_out[1])):
                if k:
                    bus.refuse(topic, reason, f"{k} of {n} entries {what} (boot {boot})", n=k)

        def on_ranges(m: RangeSet) -> None:
            count(Topic.RANGES, len(m.anchor_ids), m.boot, self.on_ranges(m))

        def on_tdoa(m: TdoaSet) -> None:
            count(Topic.TDOA, len(m.anchor_i), m.boot, self.on_tdoa(m))

        bus.subscribe(Topic.RANGES, RangeSet, on_ranges)
        bus.subscribe(Topic.TDOA, TdoaSet, on_tdoa)
        bus.subscribe(Topic.ANCHORS, AnchorLayout, self.on_layout)
        bus.subscribe(Topic.ANCHOR_HEALTH, AnchorHealthSet, self.on_anchor_health)
        bus.subscribe(Topic.SETPOINT, Setpoint, self.on_setpoint)
        def on_health(m: ServiceHealth) -> None:
            if not self.on_health(m, bus.now()):
                bus.refuse(Topic.HEALTH, "too_many_nodes", f"health of {m.service!r}: {MAX_NODES} nodes known")

        bus.subscribe(Topic.HEALTH, ServiceHealth, on_health, service="*")
        bus.watch_liveliness(self.on_liveliness)

    # Bus callbacks.

    def on_truth(self, m: TruthState) -> None:
        self.truth = m

    def on_estimate(self, m: Estimate) -> None:
        self.estimate = m
        self._count_gate(m)
        t = self.truth
        if t is None:
            return
        s = m.state
        ex, ey = s[X] - t.position[0], s[Y] - t.position[1]
        r = self.reference
        self._rows.append((self.mission_time(m.stamp), r[0], t.position[0], s[X], r[1], t.position[1], s[Y],
                           math.hypot(ex, ey), m.mcc_weight, m.nis))
        self.rows_changed = True

    def _count_gate(self, m: Estimate) -> None:
        if m.estimator not in (EstimatorKind.KF, EstimatorKind.GATED_KF):
            return  # the MCC-KF's nis is nu^T R^-1 nu, not the gate's statistic
        g = self._gate
        largest = m.nis if g.largest_nis is None else max(g.largest_nis, m.nis)
        self._gate = GateReport(g.threshold, g.gate_probability, g.steps + 1, g.above + (m.nis > g.threshold),
                                g.gated_out + (m.estimator == EstimatorKind.GATED_KF and not m.accepted), largest)

    def on_fix(self, m: UwbFix) -> None:
        self.fixes.append((m.position, m.n_used == 0))

    def on_ranges(self, m: RangeSet) -> tuple[int, int]:
        """The latest range of each anchor: a set that names only some anchors (the "slot" schedule:
        one anchor per set) updates theirs and keeps the others' last ones, so the anchors and rays do
        not flicker to "no ranges yet" between slots. Ranges of an anchor not in the layout, or of one
        named twice, are left out (`_screened`); returns how many, for the caller to count."""
        kept, unknown, repeated = _screened(m, [(a,) for a in m.anchor_ids], _RANGE_ROWS, self.anchor_positions)
        left_out = (unknown, repeated)
        if kept is None:
            return left_out
        m = kept
        self._tdoa_newer = False
        prev = self.ranges
        if prev is None or set(m.anchor_ids) >= set(prev.anchor_ids):
            self.ranges = m
            return left_out
        ids, (ranges, valid, nlos) = _merged(prev.anchor_ids, (prev.ranges, prev.valid, prev.nlos),
                                             m.anchor_ids, (m.ranges, m.valid, m.nlos))
        self.ranges = RangeSet(stamp=m.stamp, anchor_ids=ids, ranges=ranges, valid=valid, nlos=nlos)
        return left_out

    def on_tdoa(self, m: TdoaSet) -> tuple[int, int]:
        """The latest difference of each anchor pair (i, j): the TDoA tag hears one anchor per slot,
        so a set names one pair; the others keep their last one (as on_ranges does for slots). Pairs
        naming an anchor not in the layout, or repeated, are left out (`_screened`); returns how many,
        for the caller to count."""
        pairs = list(zip(m.anchor_i, m.anchor_j, strict=True))
        kept, unknown, repeated = _screened(m, pairs, _TDOA_ROWS, self.anchor_positions)
        left_out = (unknown, repeated)
        if kept is None:
            return left_out
        if kept is not m:
            m = kept
            pairs = list(zip(m.anchor_i, m.anchor_j, strict=True))
        self._tdoa_newer = True
        prev = self.tdoa
        known = list(zip(prev.anchor_i, prev.anchor_j, strict=True)) if prev is not None else []
        if prev is None or set(pairs) >= set(known):
            self.tdoa = m
            return left_out
        pairs, (differences, valid, nlos) = _merged(known, (prev.differences, prev.valid, prev.nlos),
                                                    pairs, (m.differences, m.valid, m.nlos))
        self.tdoa = TdoaSet(stamp=m.stamp, anchor_i=[p[0] for p in pairs], anchor_j=[p[1] for p in pairs],
                            differences=differences, valid=valid, nlos=nlos)
        return left_out

    @property
    def measured(self) -> RangeSet | TdoaSet | None:
        """What the UWB service measured last: its ranges (two-way) or its TDoA pairs, whichever
        kind arrived last (the anchors and rays follow it)."""
        return self.tdoa if self._tdoa_newer else self.ranges

    def on_layout(self, m: AnchorLayout) -> None:
        """The UWB service's anchors are the truth: take their positions and occlusion. Other anchors,
        or the same in another order, and the TDoA pairs kept are the old layout's (the pairs follow
        its order): they are dropped, the new layout's fill in within a cycle."""
        self.layout = m
        p = np.asarray(m.positions, dtype=float).reshape(-1, 3)
        positions = {aid: p[i] for i, aid in enumerate(m.anchor_ids)}
        self.anchor_occluded = dict(zip(m.anchor_ids, m.occluded, strict=True))
        reordered = list(positions) != list(self.anchor_positions)
        if reordered:
            self.tdoa = None
        if reordered or any(
                not np.array_equal(positions[k], self.anchor_positions[k]) for k in positions):
            self.anchor_positions = positions
            self.bounds = self._room(p)
            self._room_changed = True
        self.layout_changed = True

    def on_anchor_health(self, m: AnchorHealthSet) -> None:
        self.anchor_health = m

    def anchor_health_labels(self) -> dict[int, str]:
        """Per anchor, the range estimator's view of it as shown beside the anchor: its last weight,
        its estimated bias +- std (m), and "NLOS (causes)" when flagged. Empty unless the estimate
        shown is the range estimator's (another kind's would be stale)."""
        h, est = self.anchor_health, self.estimate
        if h is None or est is None or est.estimator != EstimatorKind.RANGE_MCC:
            return {}
        out = {}
        for i, aid in enumerate(h.anchor_ids):
            text = f"w {h.weight[i]:.2f}, bias {h.bias[i]:+.2f} +- {h.bias_std[i]:.2f} m"
            if h.nlos[i]:
                text += f", NLOS ({h.causes[i]})" if h.causes[i] else ", NLOS"
            out[aid] = text
        return out

    def _room(self, positions: np.ndarray) -> RoomBounds:
        """The room the controller accepts setpoints in: cfg.room where given, else the anchors'
        bounding box plus cfg.room.margin (as StackConfig.room_box)."""
        return RoomBounds(*self.cfg.room.box_around(positions.reshape(-1, 3)))

    def on_setpoint(self, m: Setpoint) -> None:
        self.reference = (m.reference[0], m.reference[1], m.reference[2])

    def on_health(self, m: ServiceHealth, now: float) -> bool:
        """Keep m as its service's latest health; False (not kept) for a new service beyond MAX_NODES."""
        if m.service not in self.health and len(self.health) >= MAX_NODES:
            return False
        self.health[m.service] = m
        self._health_at[m.service] = now
        return True

    def on_liveliness(self, service: str, alive: bool) -> None:
        with self._lock:
            if service in self.alive or len(self.alive) < MAX_NODES:
                self.alive[service] = alive

    # Commands.

    def request(self, req: Request, *, origin: object | None = None, now: float | None = None) -> None:
        """Queue a person's command (any thread). A change of the estimator or of an occlusion holds
        its widget from bus time `now` (default: from the drain) so reports do not undo it meanwhile."""
        try:
            self._requests.put_nowait(_Queued(req, origin))
        except queue.Full:
            with self._lock:
                self._overflow += 1
            return
        if now is not None:
            self._hold_for(req, now)

    def _hold_for(self, req: Request, now: float) -> None:
        widget = self._widget_of(req)
        if widget is not None and not (isinstance(req, EstimatorRequest) and req.what != "switch"):
            with self._lock:
                self._held[widget] = max(self._held.get(widget, -math.inf), now + self.hold)

    @staticmethod
    def _widget_of(req: Request) -> Widget | None:
        if isinstance(req, EstimatorRequest):
            return "estimator"
        if isinstance(req, OcclusionRequest):
            return anchor_widget(req.anchor_id)
        return None

    def pending(self) -> bool:
        return not self._requests.empty() or self._overflow > 0

    def drain(self, bus: Bus) -> list[Refusal]:
        """Build, check and publish every queued request (bus thread), stamped bus.now(); a request
        that fails its check publishes nothing and comes back as a Refusal (also under the status)."""
        refusals: list[Refusal] = []
        with self._lock:
            overflow, self._overflow = self._overflow, 0
        if overflow:
            now = bus.now()
            self.refused += overflow
            self._say(now, f"**Refused:** {overflow} commands: more than {MAX_PENDING} were waiting")
            bus.refuse("dashboard", "queue_full", f"{overflow} commands refused: {MAX_PENDING} waiting",
                       n=overflow)
        while True:
            try:
                queued = self._requests.get_nowait()
            except queue.Empty:
                return refusals
            req = queued.request
            now = bus.now()
            if self._widget_of(req) is not None:
                self._hold_for(req, now)
            try:
                out = self._build(req)
            except ConfigError as exc:
                refusals.append(self._refuse(req, str(exc), queued.origin, now))
                bus.refuse("dashboard", "refused_command", f"{req.describe()}: {exc}")
                continue
            for topic, msg in out:
                msg.stamp = now
                bus.publish(topic, msg)
            self.sent += 1
            self._say(now, f"Sent: {req.describe()}")
            log.info("dashboard sent %s", req.describe())

    def _refuse(self, req: Request, reason: str, origin: object | None, now: float) -> Refusal:
        self.refused += 1
        self._say(now, f"**Refused:** {reason}")
        log.info("dashboard refused %s: %s", req.describe(), reason)
        restore = self._widget_of(req)
        if restore is not None:
            with self._lock:
                self._held.pop(restore, None)
        return Refusal(req.describe(), reason, origin, restore)

    def _build(self, req: Request) -> list[tuple[Topic, Message]]:
        """The messages for `req`; raises ConfigError for an impossible value (commands.py)."""
        if isinstance(req, SetpointRequest):
            return [(Topic.SETPOINT, commands.setpoint_command(req.x, req.y, req.psi, self.bounds))]
        if isinstance(req, EstimatorRequest):
            return [(Topic.ESTIMATOR_CMD, commands.estimator_command(req.kind, req.sigma, reset=req.what == "reset"))]
        if isinstance(req, LinkRequest):
            return [(Topic.LINK_CMD, commands.link_command(req.delay, req.jitter, req.loss))]
        if isinstance(req, OcclusionRequest):
            return [(Topic.ANCHOR_CMD, commands.anchor_command(req.anchor_id, occluded=req.occluded))]
        # NlosRequest: every anchor known now; the occlusion is left out, so each keeps its own.
        return [(Topic.ANCHOR_CMD, commands.anchor_command(aid, nlos_bias=req.nlos_bias, nlos_spread=req.nlos_spread,
                                                           nlos_dropout=req.nlos_dropout, heavy_tail=req.heavy_tail))
                for aid in sorted(self.anchor_occluded)]

    def anchor_nlos(self, anchor_id: int) -> tuple[float, float, float] | None:
        """(bias m, spread m, dropout) the UWB service last reported for the anchor, if it did."""
        layout = self.layout
        if layout is None or anchor_id not in layout.anchor_ids:
            return None
        i = layout.anchor_ids.index(anchor_id)
        return layout.nlos_bias[i], layout.nlos_spread[i], layout.nlos_dropout[i]

    def _say(self, now: float, text: str) -> None:
        self._status.appendleft(f"t {self.mission_time(now):.1f} s · {text}")
        self.status_changed = True

    def status_text(self) -> str:
        """The latest command results, newest first (markdown); clears status_changed."""
        self.status_changed = False
        return "\n\n".join(self._status) if self._status else "no command sent yet"

    # What the view shows.

    def held(self, widget: Widget, now: float) -> bool:
        with self._lock:
            return self._held.get(widget, -math.inf) >= now

    def take_layout_update(self, now: float) -> LayoutUpdate | None:
        """What the latest AnchorLayout changes on the page, once (None if nothing new)."""
        if not self.layout_changed:
            return None
        self.layout_changed = False
        room, self._room_changed = self._room_changed, False
        shown = {aid: occ for aid, occ in self.anchor_occluded.items() if not self.held(anchor_widget(aid), now)}
        return LayoutUpdate(room, shown)

    def estimator_to_show(self, now: float) -> str | None:
        """The dropdown label of the estimator the service reports, unless a person is changing it."""
        est = self.estimate
        if est is None or self.held("estimator", now) or est.estimator not in set(EstimatorKind):
            return None
        return EstimatorKind(est.estimator).label

    def anchor_states(self) -> dict[int, AnchorState]:
        ids = list(self.anchor_positions)
        return classify_anchors(ids, [self.anchor_occluded.get(a, False) for a in ids], self.measured)

    def scene_frame(self) -> SceneFrame:
        """The scene now; each call adds the current poses to the trails (one point per frame)."""
        truth = self.truth
        est = self.estimate
        z = truth.position[2] if truth is not None else self.cfg.plant.initial_position[2]
        tp = ta = ep = ea = None
        trails = self._trails
        if truth is not None:
            tp = np.asarray(truth.position)
            ta = np.asarray(truth.attitude)
            if not trails.truth or not np.array_equal(trails.truth[-1], tp):
                trails.truth.append(tp)
        if est is not None:
            s = est.state
            # The estimator holds no altitude (z is not a state): the ghost flies at the true height.
            ep = np.array([s[X], s[Y], z])
            ea = np.array([s[PHI], s[THETA], s[PSI]])
            if not trails.estimate or not np.array_equal(trails.estimate[-1], ep):
                trails.estimate.append(ep)
        rays = None
        measured = self.measured
        if measured is not None and tp is not None:
            rays = ray_segments(self.anchor_positions, measured, tp)
        fixes = np.array([f[0] for f in self.fixes], dtype=float).reshape(-1, 3)
        zero = np.array([f[1] for f in self.fixes], dtype=bool)
        return SceneFrame(tp, ta, ep, ea, fixes, zero, np.array(trails.truth).reshape(-1, 3),
                          np.array(trails.estimate).reshape(-1, 3), self.anchor_states(), rays, self.reference, z)

    def plot_rows(self) -> np.ndarray:
        """(n, 10) rows of PLOT_COLUMNS over the last PLOT_WINDOW s of mission time; clears rows_changed."""
        self.rows_changed = False
        rows = np.array(self._rows, dtype=float).reshape(-1, len(PLOT_COLUMNS))
        if rows.shape[0] == 0:
            return rows
        return rows[rows[:, 0] >= rows[-1, 0] - PLOT_WINDOW]

    def service_rows(self, now: float) -> list[ServiceRow]:
        """Every service seen (liveliness or health), the graph's own first, in build order."""
        with self._lock:
            alive = dict(self.alive)
        seen = set(alive) | set(self.health)
        names = [n for n in SERVICE_ORDER if n in seen] + sorted(seen - set(SERVICE_ORDER))
        rows = []
        for name in names:
            if name in alive:
                status = "alive" if alive[name] else "gone"
            else:
                fresh = now - self._health_at.get(name, -math.inf) < self.fresh_for
                status = "alive (health)" if fresh else "silent"
            h = self.health.get(name)
            dropped = h.dropped if h is not None else {}
            top = tuple(sorted(dropped.items(), key=lambda kv: -kv[1])[:MAX_REASONS])
            rows.append(ServiceRow(name, status, h, rejected(dropped), top))
        return rows

    def gate_report(self) -> GateReport:
        return self._gate

    def status_lines(self, now: float) -> list[str]:
        """The header: mission time, estimator, setpoint, anchors, the latest filter step (markdown)."""
        est = self.estimate
        r = self.reference
        states = self.anchor_states()
        # Occlusion as the UWB service holds it (steady); dropouts of the latest round (flickering).
        occluded = [str(a) for a, occ in self.anchor_occluded.items() if occ]
        dropped = [str(a) for a, s in states.items() if s is AnchorState.DROPPED]
        lines = [f"**mission time** {self.mission_time(now):.1f} s · **estimator** {est.estimator if est else '-'}"
                 f" · **setpoint** ({r[0]:.2f}, {r[1]:.2f}) m, {r[2]:.2f} rad",
                 f"**anchors occluded** {', '.join(occluded) or 'none'}"
                 f" · **dropped out now** {', '.join(dropped) or 'none'}"]
        if est is not None:
            lines.append(f"**L_k** {est.mcc_weight:.3f} · **nis** {est.nis:.2f} · "
                         f"{'accepted' if est.accepted else 'gated out'}")
        alarm = self.position_alarm()
        if alarm is not None:
            lines.insert(0, alarm)
        return lines

    def position_alarm(self) -> str | None:
        """The red line shown while the estimator reports the position lost (its failsafe), else None."""
        est = self.estimate
        if est is None or not est.position_lost:
            return None
        return (f"{POSITION_LOST_MARK} **POSITION LOST**: no usable UWB information; the controller holds "
                "level attitude and zero yaw rate until validated fixes return")


# A fleet (several vehicles under one root): one DashboardState per vehicle, one of them selected for
# the plots and the per-vehicle controls; the room's and the network's commands go to every vehicle.

# Commands that act on the room (the anchors every tag ranges to) or the network, not on one vehicle.
ROOM_REQUESTS = (OcclusionRequest, NlosRequest, LinkRequest)
GOLDEN = 0.618033988749895  # hue step between consecutive vehicles: neighbours get far-apart hues


def vehicle_colour(index: int) -> tuple[int, int, int]:
    """The colour (RGB 0-255) of vehicle `index` of a fleet: hues a golden-ratio turn apart, at one
    saturation and value, so every vehicle's differs from its neighbours' in fleet order."""
    h = (index * GOLDEN) % 1.0
    i = int(h * 6.0)
    f = h * 6.0 - i
    v, s = 0.85, 0.75
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    r, g, b = [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i % 6]
    return (round(255 * r), round(255 * g), round(255 * b))


@dataclass(frozen=True)
class FleetFrame:
    """Every vehicle of the fleet in one scene update (m ENU), in fleet order: `positions` (n, 3) the
    true positions (NaN before the first truth), `colours` (n, 3) uint8, `trails` (m, 2, 3) the
    segments of every truth trail with `trail_colours` (m, 2, 3), `setpoints` (n, 3) x, y, psi,
    `selected` the index of the vehicle the plots and controls follow."""

    vehicles: tuple[str, ...]
    positions: np.ndarray
    colours: np.ndarray
    trails: np.ndarray
    trail_colours: np.ndarray
    setpoints: np.ndarray
    selected: int


class FleetState:
    """The dashboard's model of a fleet: a DashboardState per vehicle config (StackConfig.fleet()
    order), one selected. `request` sends what acts on the room or the network (occlusion, NLOS,
    links) to every vehicle and the rest (setpoint, estimator) to the selected one."""

    def __init__(self, cfgs: list[StackConfig], *, mission_start: float, time_scale: float = 1.0) -> None:
        if not cfgs:
            raise ConfigError("a fleet dashboard needs at least one vehicle")
        self.states: dict[str, DashboardState] = {
            c.vehicle: DashboardState(c, mission_start=mission_start, time_scale=time_scale) for c in cfgs}
        if len(self.states) != len(cfgs):
            raise ConfigError(f"fleet vehicles must have distinct ids, got {[c.vehicle for c in cfgs]}")
        self.vehicles = tuple(self.states)
        self.colours = np.array([vehicle_colour(k) for k in range(len(cfgs))], dtype=np.uint8)
        self._selected = 0
        self._trails: list[deque[np.ndarray]] = [deque(maxlen=TRAIL_POINTS) for _ in cfgs]

    @property
    def selected(self) -> str:
        return self.vehicles[self._selected]

    @property
    def selected_index(self) -> int:
        return self._selected

    @property
    def state(self) -> DashboardState:
        """The selected vehicle's model."""
        return self.states[self.selected]

    def select(self, vehicle: str) -> DashboardState:
        """Select `vehicle` for the plots and controls; ConfigError for one not in the fleet."""
        if vehicle not in self.states:
            raise ConfigError(f"vehicle {vehicle!r} is not in the fleet ({', '.join(self.vehicles)})")
        self._selected = self.vehicles.index(vehicle)
        return self.state

    def attach(self, buses: list[Bus]) -> None:
        """Each vehicle's state on its own bus (fleet order); callbacks run in the buses' thread."""
        if len(buses) != len(self.vehicles):
            raise ConfigError(f"a fleet of {len(self.vehicles)} vehicles needs as many buses, got {len(buses)}")
        for state, bus in zip(self.states.values(), buses, strict=True):
            state.attach(bus)

    def targets(self, req: Request) -> list[str]:
        """The vehicles `req` goes to: every one for the room and the network, else the selected."""
        return list(self.vehicles) if isinstance(req, ROOM_REQUESTS) else [self.selected]

    def request(self, req: Request, *, origin: object | None = None, now: float | None = None) -> None:
        """Queue `req` (any thread) in the state of every vehicle it goes to (`targets`)."""
        for vehicle in self.targets(req):
            self.states[vehicle].request(req, origin=origin, now=now)

    def pending(self) -> bool:
        return any(s.pending() for s in self.states.values())

    def drain(self, buses: list[Bus]) -> list[Refusal]:
        """Publish every vehicle's queued requests on its bus (bus thread); the refusals, each told
        once however many vehicles refused it alike."""
        seen: set[tuple[str, str]] = set()
        out = []
        for state, bus in zip(self.states.values(), buses, strict=True):
            for r in state.drain(bus):
                if (r.what, r.reason) not in seen:
                    seen.add((r.what, r.reason))
                    out.append(r)
        return out

    def fleet_frame(self) -> FleetFrame:
        """Every vehicle's pose, trail and setpoint now; each call adds the current positions to the
        trails (one point per frame, as DashboardState.scene_frame)."""
        n = len(self.vehicles)
        positions = np.full((n, 3), np.nan)
        setpoints = np.zeros((n, 3))
        segments: list[np.ndarray] = []
        colours: list[np.ndarray] = []
        for k, state in enumerate(self.states.values()):
            setpoints[k] = state.reference
            truth = state.truth
            if truth is None:
                continue
            p = np.asarray(truth.position, dtype=float)
            positions[k] = p
            trail = self._trails[k]
            if not trail or not np.array_equal(trail[-1], p):
                trail.append(p)
            if len(trail) >= 2:
                pts = np.array(trail)
                segs = np.stack([pts[:-1], pts[1:]], axis=1)
                segments.append(segs)
                colours.append(np.broadcast_to(self.colours[k], segs.shape).astype(np.uint8))
        trails = np.concatenate(segments) if segments else np.zeros((0, 2, 3))
        trail_colours = np.concatenate(colours) if colours else np.zeros((0, 2, 3), dtype=np.uint8)
        return FleetFrame(self.vehicles, positions, self.colours, trails, trail_colours, setpoints, self._selected)
