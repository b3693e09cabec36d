"""Controller service: LQR with integral action on each estimate; setpoint settable at run time."""

from __future__ import annotations

import logging
import math
from collections import deque

import numpy as np

from uwbquad.common.bus.base import Bus
from uwbquad.common.config import ControllerConfig, StackConfig
from uwbquad.common.constraints import LOCKED_WEIGHT
from uwbquad.common.errors import ConfigError
from uwbquad.common.keys import Topic
from uwbquad.common.messages import Command, Estimate, Setpoint
from uwbquad.common.model import VehicleParams, X, Y
from uwbquad.services.controller.core import LqrController

log = logging.getLogger(__name__)


class ControllerService:
    """Computes u from each estimate (eq. 17) and publishes it; the plant holds it until the next.
    A setpoint outside `room` (x_min, x_max, y_min, y_max m; StackConfig.room_box) or with
    |psi| > pi rad is refused and counted ("control/setpoint/outside_room", ".../bad_heading").
    Position failsafe, for an estimate flagged position_lost (no usable UWB information): level
    attitude and zero yaw rate (LqrController.hold), the integrator held. At the loss the integrator
    goes back to its value at the last estimate a usable measurement backed (accepted, with an MCC
    weight of at least LOCKED_WEIGHT), at least the estimator's position_timeout plus one period
    before (the KF accepts the failed fixes' zeros until that timeout) and at most the longer of
    position_timeout and weight_timeout (s) plus one period: the estimates after it were backed by
    no usable measurement (failed fixes, no anchors, measurements weighted out), and going back
    farther only brings back older error, e.g. an approach's (a loss 8 s into the flight, 40 seeds:
    0.097 m mean 3 s after the return going back the whole window, 0.088 m with this rule). After the
    loss it stays held until the estimate is back within
    cfg.recovery_error of the reference, for at most cfg.recovery_time: the return from a loss is no
    steady disturbance, and integrating it overshoots (range_mcc, all anchors lost 5 s, seeds 0-4:
    0.17 to 0.30 m off the setpoint 3 s after the return with it, 0.03 to 0.10 m without; docs/FIDELITY.md)."""

    def __init__(self, bus: Bus, cfg: ControllerConfig, vehicle: VehicleParams | None = None,
                 *, room: tuple[float, float, float, float] | None = None, position_timeout: float = 0.25,
                 weight_timeout: float = 1.0):
        self.bus = bus
        self.room = StackConfig().room_box if room is None else room
        self.core = LqrController.from_config(cfg, vehicle)
        self._holding = False  # the estimator's position failsafe holds the vehicle level
        self._recovering = False  # back from a loss, integrator held until near the reference
        self._recovery_error = cfg.recovery_error
        self._recovery_time = cfg.recovery_time
        self._back_at: float | None = None  # stamp of the first estimate after a loss, s
        # (stamp s, integral after it, a usable measurement backed it) of the last estimates, back past
        # the longer of the estimator's timeouts (s): at a loss, the estimates after the last backed one
        # were backed by none; those within position_timeout before it may have been (a KF's zeros).
        self._rollback_min = position_timeout + 1.0 / cfg.rate_hz
        self._rollback = max(position_timeout, weight_timeout) + 1.0 / cfg.rate_hz
        self._integrals: deque[tuple[float, np.ndarray, bool]] = deque()
        bus.subscribe(Topic.ESTIMATE, Estimate, self._on_estimate)
        bus.subscribe(Topic.SETPOINT, Setpoint, self._on_setpoint)
        self._report_state()

    def _report_state(self) -> None:
        r = self.core.reference
        hold = " HOLDING LEVEL (position lost)" if self._holding else ""
        self.bus.set_state(f"reference x={r[0]:.2f} y={r[1]:.2f} psi={r[2]:.2f}{hold}")

    def _on_setpoint(self, sp: Setpoint) -> None:
        x, y, psi = sp.reference
        x_min, x_max, y_min, y_max = self.room
        if not (x_min <= x <= x_max and y_min <= y <= y_max):
            self.bus.refuse(Topic.SETPOINT, "outside_room", f"setpoint ({x:g}, {y:g}) m outside the room "
                            f"x in [{x_min:g}, {x_max:g}] m, y in [{y_min:g}, {y_max:g}] m")
            return
        if abs(psi) > math.pi:
            self.bus.refuse(Topic.SETPOINT, "bad_heading", f"setpoint psi {psi:g} rad outside [-pi, pi]")
            return
        try:
            self.core.set_reference(np.asarray(sp.reference))
        except ConfigError as exc:
            self.bus.refuse(Topic.SETPOINT, "refused", str(exc))
            return
        log.info("setpoint now %s", sp.reference)
        self._report_state()

    def _roll_back(self, t: float) -> None:
        """At a loss declared at t (s): the integrator back to its value after the last backed estimate
        at least position_timeout plus one period before t, else after the oldest kept, at most
        max(position_timeout, weight_timeout) plus one period before (class docstring)."""
        kept = [(stamp, integral, backed) for stamp, integral, backed in self._integrals
                if stamp <= t - self._rollback_min]
        backed = [integral for _, integral, was_backed in kept if was_backed]
        if backed:
            self.core.restore_integral(backed[-1])
        elif kept and kept[0][0] <= t - self._rollback:
            self.core.restore_integral(kept[0][1])
        self._integrals.clear()

    def _on_estimate(self, est: Estimate) -> None:
        state = np.asarray(est.state)
        if est.position_lost != self._holding:
            self._holding = est.position_lost
            log.warning("position %s", "lost: holding level attitude and zero yaw rate" if self._holding
                        else "back: control resumes, integrator held until near the reference")
            self._report_state()
        if est.position_lost:
            if not self._recovering:
                self._roll_back(est.stamp)
            self._recovering, self._back_at = True, None
        elif self._recovering:
            self._back_at = est.stamp if self._back_at is None else self._back_at
            r = self.core.reference
            self._recovering = (math.hypot(state[X] - r[0], state[Y] - r[1]) > self._recovery_error
                                and est.stamp - self._back_at < self._recovery_time)
        out = self.core.hold() if est.position_lost else self.core.step(est.stamp, state,
                                                                         integrate=not self._recovering)
        self._integrals.append((est.stamp, out.integral, est.accepted and est.mcc_weight >= LOCKED_WEIGHT))
        while len(self._integrals) > 1 and self._integrals[1][0] <= est.stamp - self._rollback:
            self._integrals.popleft()
        self.bus.publish(Topic.CMD, Command(stamp=self.bus.now(), u=out.u.tolist(), saturated=bool(out.saturated),
                                            fix_stamp=est.fix_stamp))
