"""Estimator service: fuses the UWB fix with the IMU attitude, predicting with the applied command;
or, as kind "range_mcc", each UWB range (or TDoA difference) at its own stamp
(services/estimator/range_core.py)."""

from __future__ import annotations

import logging
import math
from dataclasses import replace

import numpy as np

from uwbquad.common.bus.base import Bus
from uwbquad.common.config import DEFAULT_U_MAX, EstimatorConfig
from uwbquad.common.errors import ConfigError
from uwbquad.common.keys import Topic
from uwbquad.common.messages import (
    AnchorHealthSet,
    AnchorLayout,
    Command,
    Estimate,
    EstimatorCommand,
    ImuSample,
    RangeSet,
    TdoaSet,
    UwbFix,
)
from uwbquad.common.model import N_MEAS, N_STATE, VehicleParams, saturate
from uwbquad.common.vocabulary import EstimatorKind
from uwbquad.services.estimator.core import EstimatorCore
from uwbquad.services.estimator.range_core import RangeEstimatorCore, RangeStep

log = logging.getLogger(__name__)

# Period indices are taken with this slack (fraction of a period) so stamps k h computed in floating
# point fall in period k.
_PERIOD_SLACK = 1e-6


def period_index(t: float, rate_hz: float) -> int:
    """The estimator period (1/rate_hz s) that stamp t (s) falls in: range_mcc publishes an Estimate
    after the first range set of each period (EstimatorService), which a replay reads its start from."""
    return math.floor(t * rate_hz + _PERIOD_SLACK)


class EstimatorService:
    """One predict+update per UWB fix (the paper runs at the UWB rate); publishes the estimate with
    its covariance and diagnostics. Switchable at run time between KF, MCC-KF, gated KF and the range
    estimator. When it starts and re-initialises is the core's start rule (EstimatorCore); the shell
    tells it which fixes failed (n_used == 0).

    Kind "range_mcc": every RangeSet is fused at its stamp (RangeEstimatorCore), and the AnchorHealthSet
    published after it; an Estimate is published after the first set of each estimator period
    (1/rate_hz), stamped with that set's stamp, so the controller (one discrete step per estimate)
    runs at its rate whatever the ranging schedule. Switching between the fix kinds and range_mcc
    restarts the core that takes over at its next validated fix."""

    def __init__(self, bus: Bus, cfg: EstimatorConfig, vehicle: VehicleParams | None = None,
                 *, u_max: tuple[float, float, float] = DEFAULT_U_MAX):
        self.bus = bus
        # The fix core never runs range_mcc; it holds the MCC-KF meanwhile (a switch back names its kind).
        fix_kind = EstimatorKind.MCC_KF if cfg.kind == EstimatorKind.RANGE_MCC else cfg.kind
        self.core = EstimatorCore(replace(cfg, kind=fix_kind), vehicle)
        self.range_core = RangeEstimatorCore(cfg)
        self.kind = EstimatorKind(cfg.kind)
        self.attitude = np.zeros(3)
        self.rates = np.zeros(3)
        self.u = np.zeros(3)  # the command the plant is applying (it holds the latest one)
        self.u_max = np.asarray(u_max, dtype=float)  # ... clipped as the plant clips it
        self._lost_reported = False
        self._period_index: int | None = None  # of the last range_mcc Estimate
        self._g = (vehicle or VehicleParams()).g
        # Stamps of the latest IMU sample and command consumed, published with each estimate so that a
        # replay can give the inputs in the order this instance took them (flight/replay.py).
        self._imu_stamp = -1.0
        self._cmd_stamp = -1.0
        bus.subscribe(Topic.IMU, ImuSample, self._on_imu)
        bus.subscribe(Topic.CMD, Command, self._on_cmd)
        bus.subscribe(Topic.FIX, UwbFix, self._on_fix)
        bus.subscribe(Topic.RANGES, RangeSet, self._on_ranges)
        bus.subscribe(Topic.TDOA, TdoaSet, self._on_tdoa)
        bus.subscribe(Topic.ANCHORS, AnchorLayout, self._on_layout)
        bus.subscribe(Topic.ESTIMATOR_CMD, EstimatorCommand, self._on_estimator_cmd)
        self._report_state()

    @property
    def relocks(self) -> int:
        """Re-initialisations at a validated fix after a lock-out (fix kinds) or while lost (range_mcc)."""
        return self.core.relocks + self.range_core.relocks

    def _report_state(self) -> None:
        if self.kind == EstimatorKind.RANGE_MCC:
            lost = " POSITION LOST" if self.range_core.position_lost else ""
            self.bus.set_state(f"{self.kind} efficiency={self.range_core.params.kernel_efficiency:g}{lost}")
        else:
            lost = " POSITION LOST" if self.core.position_lost else ""
            self.bus.set_state(f"{self.core.kind} sigma={self.core.sigma:g}{lost}")

    def resume(self, est: Estimate) -> None:
        """Continue from `est`, the last estimate a previous instance published (`uwbquad up` hands a
        restarted estimator its last one), instead of waiting for two agreeing fixes; an estimate
        with the position lost is not resumed from."""
        if est.position_lost:
            log.warning("the last estimate had the position lost: starting afresh")
            return
        self.core.resume(est.stamp, np.asarray(est.state), np.asarray(est.covariance).reshape(N_STATE, N_STATE))
        self.attitude = np.asarray(est.state)[[0, 2, 4]]
        log.warning("resuming from the estimate of t = %.2f s at (%.2f, %.2f) m", est.stamp, est.state[6], est.state[8])

    def _on_imu(self, imu: ImuSample) -> None:
        self._imu_stamp = imu.stamp
        self.attitude = np.asarray(imu.attitude)
        self.rates = np.asarray(imu.rates)
        if self.kind == EstimatorKind.RANGE_MCC:
            self.range_core.on_imu(imu.stamp, self.attitude, self._g)

    def _on_cmd(self, cmd: Command) -> None:
        self._cmd_stamp = cmd.stamp
        self.u = saturate(np.asarray(cmd.u), self.u_max)
        if (self.u != cmd.u).any():
            self.bus.refuse(Topic.CMD, "clipped", f"u {cmd.u} beyond u_max {self.u_max.tolist()} (boot {cmd.boot})")

    def _on_estimator_cmd(self, cmd: EstimatorCommand) -> None:
        was_range = self.kind == EstimatorKind.RANGE_MCC
        if cmd.kind == EstimatorKind.RANGE_MCC:
            if not was_range or cmd.reset:
                self.range_core.reset()
                self._period_index = None
        else:
            self.core.set_kind(cmd.kind, cmd.sigma)
            if was_range or cmd.reset:
                self.core.reset()
        self.kind = EstimatorKind(cmd.kind)
        log.info("estimator now %s (sigma %g)%s", cmd.kind, cmd.sigma, ", reset" if cmd.reset else "")
        self._report_state()

    def _on_layout(self, layout: AnchorLayout) -> None:
        try:
            self.range_core.set_layout(layout.anchor_ids, np.reshape(layout.positions, (-1, 3)))
        except ConfigError as exc:
            log.warning("refused anchor layout: %s", exc)

    def _on_fix(self, fix: UwbFix) -> None:
        if self.kind == EstimatorKind.RANGE_MCC:
            if self.range_core.on_fix(fix.stamp, fix.position, fix.n_used) and self._period_index is None:
                self._period_index = self._period(fix.stamp)  # the estimates keep the period grid
            return
        # y = [phi, theta, psi, x, y]: attitude from the IMU, horizontal position from the fix.
        y = np.array([self.attitude[0], self.attitude[1], self.attitude[2], fix.position[0], fix.position[1]])
        out = self.core.step(fix.stamp, self.u, y, failed=fix.n_used == 0)
        if out is None:  # waiting for a validated fix to start
            return
        if out.position_lost != self._lost_reported:  # the failsafe engaged or released: health says so
            self._lost_reported = out.position_lost
            self._report_state()
        d = out.diagnostics
        self.bus.publish(Topic.ESTIMATE, Estimate(
            stamp=fix.stamp, estimator=out.kind, state=out.state.tolist(),
            covariance=out.covariance.ravel().tolist(), innovation=d.innovation.tolist(), nis=float(d.nis),
            mcc_weight=float(d.mcc_weight), trace_p=float(d.trace_p), accepted=bool(d.accepted),
            fix_stamp=fix.stamp, position_lost=out.position_lost, imu_stamp=self._imu_stamp,
            cmd_stamp=self._cmd_stamp))

    def _on_ranges(self, ranges: RangeSet) -> None:
        if self.kind != EstimatorKind.RANGE_MCC:
            return
        try:
            step = self.range_core.on_ranges(ranges.stamp, ranges.anchor_ids, ranges.ranges, ranges.valid)
        except ConfigError as exc:
            log.warning("refused ranges: %s", exc)
            return
        self._after_step(step)

    def _on_tdoa(self, tdoa: TdoaSet) -> None:
        # uwb.mode "tdoa": each difference fused at its stamp, as a RangeSet's ranges.
        if self.kind != EstimatorKind.RANGE_MCC:
            return
        try:
            step = self.range_core.on_tdoa(tdoa.stamp, tdoa.anchor_i, tdoa.anchor_j, tdoa.differences, tdoa.valid)
        except ConfigError as exc:
            log.warning("refused TDoA measurements: %s", exc)
            return
        self._after_step(step)

    def _after_step(self, step: RangeStep) -> None:
        if not step.running:
            return
        self._publish_health(step.t)
        index = self._period(step.t)
        if self._period_index is not None and index <= self._period_index:
            return
        self._period_index = index
        self._publish_range_estimate(step)

    def _period(self, t: float) -> int:
        return period_index(t, self.core.cfg.rate_hz)

    def _publish_range_estimate(self, step: RangeStep) -> None:
        # Predicted to the latest IMU sample: what the controller needs now when the ranges come late.
        now = self.range_core.input_time
        ahead = now if now is not None and now > step.t else step.t
        state, cov = self.range_core.estimate(self.attitude, self.rates, ahead_to=ahead)
        weights = [u.weight for u in step.updates]
        lost = self.range_core.position_lost
        if lost != self._lost_reported:  # the failsafe engaged or released: health says so
            self._lost_reported = lost
            self._report_state()
        self.bus.publish(Topic.ESTIMATE, Estimate(
            stamp=ahead, estimator=str(EstimatorKind.RANGE_MCC), state=state.tolist(),
            covariance=cov.ravel().tolist(), innovation=[0.0] * N_MEAS,
            nis=float(sum(u.whitened**2 for u in step.updates)),
            mcc_weight=float(np.mean(weights)) if weights else 1.0, trace_p=float(np.trace(cov)),
            accepted=any(u.accepted for u in step.updates), fix_stamp=step.t, imu_stamp=self._imu_stamp,
            cmd_stamp=self._cmd_stamp, position_lost=lost))

    def _publish_health(self, t: float) -> None:
        health = self.range_core.health()
        self.bus.publish(Topic.ANCHOR_HEALTH, AnchorHealthSet(
            stamp=t, estimator=str(EstimatorKind.RANGE_MCC), anchor_ids=[h.anchor_id for h in health],
            weight=[1.0 if math.isnan(h.weight) else float(h.weight) for h in health],
            mean_weight=[1.0 if math.isnan(h.mean_weight) else float(h.mean_weight) for h in health],
            bias=[float(h.bias) for h in health], bias_std=[float(h.bias_std) for h in health],
            nlos=[bool(h.nlos) for h in health], causes=[",".join(str(c) for c in h.nlos_causes) for h in health],
            updates=[int(h.n_updates) for h in health], imu_stamp=self._imu_stamp))
