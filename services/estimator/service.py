"""Estimator service: fuses the UWB fix with the IMU attitude, predicting with the applied command."""

from __future__ import annotations

import logging

import numpy as np

from uwbquad.common.bus.base import Bus
from uwbquad.common.config import DEFAULT_U_MAX, EstimatorConfig
from uwbquad.common.keys import Topic
from uwbquad.common.messages import Command, Estimate, EstimatorCommand, ImuSample, UwbFix
from uwbquad.common.model import N_STATE, VehicleParams, saturate
from uwbquad.services.estimator.core import EstimatorCore

log = logging.getLogger(__name__)


class EstimatorService:
    """One predict+update per UWB fix (the paper runs at the UWB rate); publishes the estimate with
    its covariance and diagnostics. Switchable at run time between KF, MCC-KF and gated KF. When it
    starts and re-initialises is the core's start rule (EstimatorCore); the shell tells it which
    fixes failed (n_used == 0)."""

    def __init__(self, bus: Bus, cfg: EstimatorConfig, vehicle: VehicleParams | None = None,
                 *, u_max: tuple[float, float, float] = DEFAULT_U_MAX):
        self.bus = bus
        self.core = EstimatorCore(cfg, vehicle)
        self.attitude = np.zeros(3)
        self.u = np.zeros(3)  # the command the plant is applying (it holds the latest one)
        self.u_max = np.asarray(u_max, dtype=float)  # ... clipped as the plant clips it
        self._lost_reported = False
        bus.subscribe(Topic.IMU, ImuSample, self._on_imu)
        bus.subscribe(Topic.CMD, Command, self._on_cmd)
        bus.subscribe(Topic.FIX, UwbFix, self._on_fix)
        bus.subscribe(Topic.ESTIMATOR_CMD, EstimatorCommand, self._on_estimator_cmd)
        self._report_state()

    def _report_state(self) -> None:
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
        self.attitude = np.asarray(imu.attitude)

    def _on_cmd(self, cmd: Command) -> None:
        self.u = saturate(np.asarray(cmd.u), self.u_max)
        if (self.u != cmd.u).any():
            self.bus.refuse(Topic.CMD, "clipped", f"u {cmd.u} beyond u_max {self.u_max.tolist()} (boot {cmd.boot})")

    def _on_estimator_cmd(self, cmd: EstimatorCommand) -> None:
        self.core.set_kind(cmd.kind, cmd.sigma)
        if cmd.reset:
            self.core.reset()
        log.info("estimator now %s (sigma %g)%s", cmd.kind, cmd.sigma, ", reset" if cmd.reset else "")
        self._report_state()

    def _on_fix(self, fix: UwbFix) -> None:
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
            fix_stamp=fix.stamp, position_lost=out.position_lost))
