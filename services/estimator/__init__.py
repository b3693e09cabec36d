"""Estimator: KF, MCC-KF and gated KF on the hover model (pure filters, a core, a service shell)."""

from uwbquad.services.estimator.core import EstimateOutput, EstimatorCore
from uwbquad.services.estimator.filters import (
    GatedKalmanFilter,
    KalmanFilter,
    LinearModel,
    MccKalmanFilter,
    StepDiagnostics,
    make_filter,
)

__all__ = [
    "EstimateOutput",
    "EstimatorCore",
    "GatedKalmanFilter",
    "KalmanFilter",
    "LinearModel",
    "MccKalmanFilter",
    "StepDiagnostics",
    "make_filter",
]
