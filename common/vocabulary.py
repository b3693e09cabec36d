"""The project's vocabulary: every list of names that configuration, messages, the command line, the
dashboard and the filters share, written once. Each is a StrEnum, so a member equals its string (what
configuration files and the wire carry) and `list(Enum)` gives the choices in a fixed order.
"""

from __future__ import annotations

from enum import StrEnum


class EstimatorKind(StrEnum):
    KF = "kf"              # the Kalman filter of eqs. 11-16 with L = 1
    MCC_KF = "mcc_kf"      # the paper's MCC-KF (eqs. 11-16)
    GATED_KF = "gated_kf"  # the KF with a chi-square gate on the normalised innovation
    RANGE_MCC = "range_mcc"  # the robust range-domain filter (services/estimator/range_filter.py)

    @property
    def label(self) -> str:
        """How a person reads it (dashboard, tables, figures)."""
        return _ESTIMATOR_LABELS[self]


_ESTIMATOR_LABELS = {EstimatorKind.KF: "KF", EstimatorKind.MCC_KF: "MCC-KF", EstimatorKind.GATED_KF: "gated KF",
                     EstimatorKind.RANGE_MCC: "range MCC"}

# The kinds that fuse the multilaterated fix on the paper's hover model (services/estimator/core.py).
FIX_ESTIMATORS = (EstimatorKind.KF, EstimatorKind.MCC_KF, EstimatorKind.GATED_KF)


class RangingSchedule(StrEnum):
    """How the virtual UWB radios take their two-way ranges (services/uwb/core.py)."""

    ALL = "all"    # every anchor once per round, one stamp per round (the Pozyx positioning mode)
    SLOT = "slot"  # one anchor per slot in turn, each range with its own stamp (plain TWR radios)


class UwbMode(StrEnum):
    """What the virtual UWB radios measure (services/uwb/core.py, services/uwb/tdoa.py)."""

    TWR = "twr"    # two-way ranging: the tag's distance to each anchor
    TDOA = "tdoa"  # time difference of arrival: anchors transmit in turn, the tag measures d_j - d_i


class RangeMotion(StrEnum):
    """The range estimator's motion model (services/estimator/range_core.py)."""

    CONSTANT_VELOCITY = "constant_velocity"  # generic: white acceleration, no inputs (recordings)
    HOVER = "hover"  # the paper's translation (eq. 4, altitude held) driven by the IMU attitude


class Inflation(StrEnum):
    """What a range update of the range filter inflated (range_filter.py, "No lock-out")."""

    NONE = "none"
    BIAS = "bias"      # this anchor's bias variance
    MOTION = "motion"  # the position-velocity block of P


class NlosCause(StrEnum):
    """Why the range filter flags an anchor NLOS (range_filter.py, "Per-anchor health")."""

    BIAS = "bias"      # b - 2 std(b) > nlos_bias_threshold
    WEIGHT = "weight"  # windowed mean weight < nlos_weight_threshold
    NOISE = "noise"    # its range noise is adapted


class FixVerdict(StrEnum):
    """The range filter's validate_fix verdict."""

    OK = "ok"
    TOO_FEW_RANGES = "too_few_ranges"
    INCONSISTENT = "inconsistent"


class ServiceName(StrEnum):
    """The four services of one vehicle, in the order they are built."""

    PLANT = "plant"
    UWB = "uwb"
    ESTIMATOR = "estimator"
    CONTROLLER = "controller"


class NodeName(StrEnum):
    """Everything that can run on the bus as its own node: the four services and the dashboard."""

    PLANT = "plant"
    UWB = "uwb"
    ESTIMATOR = "estimator"
    CONTROLLER = "controller"
    DASHBOARD = "dashboard"


class FixMode(StrEnum):
    THREE_D = "3d"          # x, y, z from the ranges
    TWO_HALF_D = "2.5d"     # x, y with the altitude known


class Eq13Denominator(StrEnum):
    """The denominator of the MCC weight L_k (eq. 13); docs/FIDELITY.md, ambiguity 4."""

    IZANLOO = "izanloo"    # taken as 1, as in Izanloo et al.'s MCC-KF: 0 < L <= 1
    LITERAL = "literal"    # G_sigma(||x_pred - Phi x_prev||_{P^-1}), as printed


class ControllerForm(StrEnum):
    """How eq. 17 is read; docs/FIDELITY.md, "Form of eq. 17"."""

    DEVIATION = "deviation"  # u = -L_x (x_hat - x_ref) - L_i i
    LITERAL = "literal"      # u = -L_x x_hat - L_i i, as printed


def choices(enum: type[StrEnum]) -> str:
    """The members of `enum` as a person reads them in an error: 'kf', 'mcc_kf' or 'gated_kf'."""
    names = [repr(str(m)) for m in enum]
    return names[0] if len(names) == 1 else ", ".join(names[:-1]) + " or " + names[-1]
