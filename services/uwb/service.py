"""UWB service: virtual anchors ranging to the true tag, multilateration, Pozyx behaviours."""

from __future__ import annotations

import logging
import math

import numpy as np

from uwbquad.common.bus.base import Bus
from uwbquad.common.config import UwbConfig
from uwbquad.common.errors import ConfigError
from uwbquad.common.keys import Topic
from uwbquad.common.messages import AnchorCommand, AnchorLayout, RangeSet, TdoaSet, TruthState, UwbFix
from uwbquad.common.vocabulary import RangingSchedule, UwbMode
from uwbquad.services.uwb.core import UwbCore, UwbOutput
from uwbquad.services.uwb.tdoa import TdoaCore, TdoaOutput

log = logging.getLogger(__name__)

LAYOUT_PERIOD = 1.0  # s between AnchorLayout publications
# s without a truth message (25 of the plant's 100 Hz periods) before the emulator stops ranging: the
# plant is gone, e.g. restarting, and fixes of a frozen tag would pin the estimate.
TRUTH_TIMEOUT = 0.25


class UwbService:
    """Publishes ranges and the fix from the latest true position; applies AnchorCommands. Schedule
    "all": every anchor's range in one RangeSet at cfg.rate_hz, with the fix. Schedule "slot": one
    anchor's range per RangeSet every cfg.slot_period s, in turn, each with its own stamp, and the fix
    of each completed cycle.
    Ticks at whole periods of mission time, and the occlusion schedule counts mission time, so a
    service restarted mid-mission keeps the mission's schedule.
    A fleet's tags share the radio channel (two-way ranging serves one tag at a time): tag `tag` of
    `tags` ranges `tag / tags` of a period (a round of "all", a slot of "slot") after the period's
    start, so each period is cut into `tags` equal tag slots in fleet order (TDMA); tag 0 keeps the
    one-tag timing. In TDoA mode (uwb.mode "tdoa") the anchors transmit and every tag listens to the
    same transmissions: no tag slots, a TdoaSet per anchor slot and the fix per cycle."""

    def __init__(self, bus: Bus, cfg: UwbConfig, rng: np.random.Generator, *, tag: int = 0, tags: int = 1,
                 anchor_rng: np.random.Generator | None = None):
        if not 0 <= tag < tags:
            raise ConfigError(f"UWB tag {tag} is not among the {tags} tags sharing the anchors")
        self.bus = bus
        self.core = TdoaCore(cfg, rng, anchor_rng) if cfg.mode == UwbMode.TDOA else UwbCore(cfg, rng)
        self.tag: np.ndarray | None = None
        self._tag_at = -math.inf  # bus time the last truth arrived, s
        bus.subscribe(Topic.TRUTH, TruthState, self._on_truth)
        bus.subscribe(Topic.ANCHOR_CMD, AnchorCommand, self._on_anchor_cmd)
        if isinstance(self.core, TdoaCore):
            # TDoA: one anchor transmits per slot (services/uwb/tdoa.py); a TdoaSet per slot, the fix per cycle.
            bus.every(cfg.slot_period, self._tick_tdoa, start=bus.mission_tick(cfg.slot_period))
        elif cfg.schedule == RangingSchedule.SLOT:
            # One anchor per slot, each range with its own stamp; the fix once per cycle of the anchors.
            slot = cfg.slot_period
            bus.every(slot, self._tick_slot, start=bus.mission_tick(slot) + slot * tag / tags)
        else:
            period = 1.0 / cfg.rate_hz
            bus.every(period, self._tick, start=bus.mission_tick(period) + period * tag / tags)
        bus.every(LAYOUT_PERIOD, self._publish_layout, start=bus.now())

    def _on_truth(self, truth: TruthState) -> None:
        self.tag = np.asarray(truth.position)
        self._tag_at = self.bus.now()

    def _on_anchor_cmd(self, cmd: AnchorCommand) -> None:
        # A partial update: a field the command leaves None keeps the anchor's setting (set_anchor).
        try:
            self.core.set_anchor(cmd.anchor_id, occluded=cmd.occluded, nlos_bias=cmd.nlos_bias,
                                 nlos_spread=cmd.nlos_spread, nlos_dropout=cmd.nlos_dropout,
                                 heavy_tail=cmd.heavy_tail)
        except ConfigError as exc:
            log.warning("refused anchor command: %s", exc)
            return
        self._publish_layout(self.bus.now())

    def _tick(self, t: float) -> None:
        if self.tag is None:
            return  # no truth yet: nothing to range to
        if t - self._tag_at > TRUTH_TIMEOUT:
            return  # the plant is gone (restarting): ranging a frozen tag would tell the estimator it stopped
        self._publish(t, self.core.step(self.bus.mission_time(t), self.tag))

    def _tick_slot(self, t: float) -> None:
        if self.tag is None:
            return
        if t - self._tag_at > TRUTH_TIMEOUT:
            return  # as in _tick
        self._publish(t, self.core.step_slot(self.bus.mission_time(t), self.tag))

    def _tick_tdoa(self, t: float) -> None:
        if self.tag is None or t - self._tag_at > TRUTH_TIMEOUT:
            return  # as in _tick
        assert isinstance(self.core, TdoaCore)
        out: TdoaOutput = self.core.step_tdoa(self.bus.mission_time(t), self.tag)
        self.bus.publish(Topic.TDOA, TdoaSet(
            stamp=t, anchor_i=list(out.anchor_i), anchor_j=list(out.anchor_j),
            differences=[float(d) for d in out.differences], valid=[bool(v) for v in out.valid],
            nlos=[bool(v) for v in out.nlos]))
        if out.fix is not None:
            self.bus.publish(Topic.FIX, UwbFix(
                stamp=t, position=[float(v) for v in out.fix], n_used=int(out.n_used),
                residual_rms=float(out.residual_rms), filtered=bool(out.filtered)))

    def _publish(self, t: float, out: UwbOutput) -> None:
        self.bus.publish(Topic.RANGES, RangeSet(
            stamp=t, anchor_ids=list(out.anchor_ids), ranges=[float(r) for r in out.ranges],
            valid=[bool(v) for v in out.valid], nlos=[bool(v) for v in out.nlos]))
        if out.fix is not None:
            self.bus.publish(Topic.FIX, UwbFix(
                stamp=t, position=[float(v) for v in out.fix], n_used=int(out.n_used),
                residual_rms=float(out.residual_rms), filtered=bool(out.filtered)))

    def _publish_layout(self, t: float) -> None:
        s = self.core.anchor_states()
        self.bus.publish(Topic.ANCHORS, AnchorLayout(
            stamp=t, anchor_ids=[int(i) for i in s.ids], positions=[float(v) for v in np.ravel(s.positions)],
            occluded=[bool(v) for v in s.occluded], nlos_bias=[float(v) for v in s.nlos_bias],
            nlos_spread=[float(v) for v in s.nlos_spread], nlos_dropout=[float(v) for v in s.nlos_dropout],
            heavy_tail=[bool(v) for v in s.heavy_tail]))
