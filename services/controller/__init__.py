"""Controller: LQR with integral action (eqs. 17-18)."""

from uwbquad.services.controller.core import ControlOutput, LqrController

__all__ = ["ControlOutput", "LqrController"]
