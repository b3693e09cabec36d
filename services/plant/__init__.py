"""Plant: truth dynamics (eqs. 4, 6) and the IMU emulator."""

from uwbquad.services.plant.core import ImuOut, PlantCore, TruthOut

__all__ = ["ImuOut", "PlantCore", "TruthOut"]
