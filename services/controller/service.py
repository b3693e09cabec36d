"""Controller service: LQR with integral action on each estimate; setpoint settable at run time."""

from __future__ import annotations

import logging

import numpy as np

from uwbquad.common.bus.base import Bus
from uwbquad.common.config import ControllerConfig
from uwbquad.common.errors import ConfigError
from uwbquad.common.keys import Topic
from uwbquad.common.messages import Command, Estimate, Setpoint
from uwbquad.common.model import VehicleParams
from uwbquad.services.controller.core import LqrController

log = logging.getLogger(__name__)


class ControllerService:
    """Computes u from each estimate (eq. 17) and publishes it; the plant holds it until the next.
    An estimate flagged position_lost gets the safe command instead (LqrController.hold)."""

    def __init__(self, bus: Bus, cfg: ControllerConfig, vehicle: VehicleParams | None = None):
        self.bus = bus
        self.core = LqrController.from_config(cfg, vehicle)
        self._holding = False  # the estimator's position failsafe holds the vehicle level
        bus.subscribe(Topic.ESTIMATE, Estimate, self._on_estimate)
        bus.subscribe(Topic.SETPOINT, Setpoint, self._on_setpoint)
        self._report_state()

    def _report_state(self) -> None:
        r = self.core.reference
        hold = " HOLDING LEVEL (position lost)" if self._holding else ""
        self.bus.set_state(f"reference x={r[0]:.2f} y={r[1]:.2f} psi={r[2]:.2f}{hold}")

    def _on_setpoint(self, sp: Setpoint) -> None:
        try:
            self.core.set_reference(np.asarray(sp.reference))
        except ConfigError as exc:
            log.warning("refused setpoint: %s", exc)
            return
        log.info("setpoint now %s", sp.reference)
        self._report_state()

    def _on_estimate(self, est: Estimate) -> None:
        if est.position_lost != self._holding:
            self._holding = est.position_lost
            log.warning("position %s: %s", *(("lost", "holding level attitude and zero yaw rate") if self._holding
                                              else ("back", "control resumes")))
            self._report_state()
        out = self.core.hold() if est.position_lost else self.core.step(est.stamp, np.asarray(est.state))
        self.bus.publish(Topic.CMD, Command(stamp=self.bus.now(), u=out.u.tolist(), saturated=bool(out.saturated),
                                            fix_stamp=est.fix_stamp))
