"""Controller service: LQR with integral action on each estimate; setpoint settable at run time."""

from __future__ import annotations

import logging
import math

import numpy as np

from uwbquad.common.bus.base import Bus
from uwbquad.common.config import ControllerConfig, StackConfig
from uwbquad.common.errors import ConfigError
from uwbquad.common.keys import Topic
from uwbquad.common.messages import Command, Estimate, Setpoint
from uwbquad.common.model import VehicleParams
from uwbquad.services.controller.core import LqrController

log = logging.getLogger(__name__)


class ControllerService:
    """Computes u from each estimate (eq. 17) and publishes it; the plant holds it until the next.
    A setpoint outside `room` (x_min, x_max, y_min, y_max m; StackConfig.room_box) or with
    |psi| > pi rad is refused and counted ("control/setpoint/outside_room", ".../bad_heading").
    An estimate flagged position_lost gets the safe command instead (LqrController.hold)."""

    def __init__(self, bus: Bus, cfg: ControllerConfig, vehicle: VehicleParams | None = None,
                 *, room: tuple[float, float, float, float] | None = None):
        self.bus = bus
        self.room = StackConfig().room_box if room is None else room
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

    def _on_estimate(self, est: Estimate) -> None:
        if est.position_lost != self._holding:
            self._holding = est.position_lost
            log.warning("position %s: %s", *(("lost", "holding level attitude and zero yaw rate") if self._holding
                                              else ("back", "control resumes")))
            self._report_state()
        out = self.core.hold() if est.position_lost else self.core.step(est.stamp, np.asarray(est.state))
        self.bus.publish(Topic.CMD, Command(stamp=self.bus.now(), u=out.u.tolist(), saturated=bool(out.saturated),
                                            fix_stamp=est.fix_stamp))
