"""UWB service: virtual anchors, two-way ranging, multilateration and the Pozyx behaviours."""

from uwbquad.services.uwb.core import AnchorStates, UwbCore, UwbOutput
from uwbquad.services.uwb.multilateration import Fix, Multilaterator, check_geometry, position_dop

__all__ = ["AnchorStates", "Fix", "Multilaterator", "UwbCore", "UwbOutput", "check_geometry", "position_dop"]
