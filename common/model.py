"""The linear vehicle model of the paper (eqs. 5-6, Table I), shared by plant, estimator and controller.

Frames: world ENU (x east, y north, z up), body FLU. Angles in rad, rates in rad/s, positions in m.
State (10): [phi, phi_dot, theta, theta_dot, psi, psi_dot, x, x_dot, y, y_dot].
Input (3): [u_phi (rad), u_theta (rad), u_psidot (rad/s)], the set-points of the autopilot's inner loops.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from uwbquad.common.errors import ConfigError

GRAVITY = 9.81  # m/s^2

N_STATE = 10
N_INPUT = 3

PHI, PHI_DOT, THETA, THETA_DOT, PSI, PSI_DOT, X, X_DOT, Y, Y_DOT = range(N_STATE)
STATE_NAMES = ("phi", "phi_dot", "theta", "theta_dot", "psi", "psi_dot", "x", "x_dot", "y", "y_dot")
INPUT_NAMES = ("u_phi", "u_theta", "u_psidot")

# What the estimator measures: attitude from the IMU, (x, y) from the UWB fix. z is not a state
# (altitude is held by the autopilot), so it is not measured; see docs/FIDELITY.md item 1.
MEASURED = (PHI, THETA, PSI, X, Y)
MEASUREMENT_NAMES = tuple(STATE_NAMES[i] for i in MEASURED)
N_MEAS = len(MEASURED)
# The tracked outputs of the integral action (eq. 17): E y = [x, y, psi].
TRACKED = (X, Y, PSI)


@dataclass(frozen=True)
class SecondOrderLoop:
    """An attitude inner loop: angle_ddot = -a0 angle - a1 angle_dot + b0 u (eq. 6)."""

    a0: float  # 1/s^2
    a1: float  # 1/s
    b0: float  # 1/s^2


@dataclass(frozen=True)
class FirstOrderLoop:
    """The yaw-rate inner loop: rate_dot = -a0 rate + b0 u (eq. 6 read as first order in the rate,
    Table I giving yaw only a0 and b0; docs/FIDELITY.md)."""

    a0: float  # 1/s
    b0: float  # 1/s


@dataclass(frozen=True)
class VehicleParams:
    """Identified inner loops of the DJI Matrice 100 (Table I) and gravity."""

    roll: SecondOrderLoop = field(default_factory=lambda: SecondOrderLoop(40.00, 6.90, 37.70))
    pitch: SecondOrderLoop = field(default_factory=lambda: SecondOrderLoop(38.24, 6.51, 36.14))
    yaw_rate: FirstOrderLoop = field(default_factory=lambda: FirstOrderLoop(2.338, 2.339))
    g: float = GRAVITY

    def __post_init__(self) -> None:
        for name in ("roll", "pitch"):
            loop = getattr(self, name)
            for coef in ("a0", "a1", "b0"):
                value = getattr(loop, coef)
                if not np.isfinite(value) or value <= 0:
                    raise ConfigError(f"vehicle.{name}.{coef} must be a positive finite number, got {value!r}")
        for coef in ("a0", "b0"):
            value = getattr(self.yaw_rate, coef)
            if not np.isfinite(value) or value <= 0:
                raise ConfigError(f"vehicle.yaw_rate.{coef} must be a positive finite number, got {value!r}")
        if not np.isfinite(self.g) or self.g <= 0:
            raise ConfigError(f"vehicle.g must be a positive finite number, got {self.g!r}")


def continuous_model(params: VehicleParams | None = None, psi0: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Continuous-time (A, B) of eqs. 5-6 linearised at hover with heading psi0 (rad)."""
    p = params or VehicleParams()
    if not np.isfinite(psi0):
        raise ConfigError(f"psi0 must be finite, got {psi0!r}")
    A = np.zeros((N_STATE, N_STATE))
    B = np.zeros((N_STATE, N_INPUT))
    # Inner loops (eq. 6).
    A[PHI, PHI_DOT] = 1.0
    A[PHI_DOT, PHI] = -p.roll.a0
    A[PHI_DOT, PHI_DOT] = -p.roll.a1
    B[PHI_DOT, 0] = p.roll.b0
    A[THETA, THETA_DOT] = 1.0
    A[THETA_DOT, THETA] = -p.pitch.a0
    A[THETA_DOT, THETA_DOT] = -p.pitch.a1
    B[THETA_DOT, 1] = p.pitch.b0
    A[PSI, PSI_DOT] = 1.0
    A[PSI_DOT, PSI_DOT] = -p.yaw_rate.a0
    B[PSI_DOT, 2] = p.yaw_rate.b0
    # Translation linearised at hover (eq. 5).
    c, s = np.cos(psi0), np.sin(psi0)
    A[X, X_DOT] = 1.0
    A[X_DOT, THETA] = p.g * c
    A[X_DOT, PHI] = p.g * s
    A[Y, Y_DOT] = 1.0
    A[Y_DOT, THETA] = p.g * s
    A[Y_DOT, PHI] = -p.g * c
    return A, B


def discretize(A: np.ndarray, B: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation: Phi = expm(A h), Gamma = int_0^h expm(A s) B ds (h in s)."""
    if not np.isfinite(h) or h <= 0:
        raise ConfigError(f"sample period h must be a positive finite number of seconds, got {h!r}")
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    n, m = B.shape
    if A.shape != (n, n):
        raise ConfigError(f"A must be {n}x{n} to match B {B.shape}, got {A.shape}")
    # expm([[A, B], [0, 0]] h) = [[Phi, Gamma], [0, I]] (Van Loan).
    block = np.zeros((n + m, n + m))
    block[:n, :n] = A
    block[:n, n:] = B
    E = scipy.linalg.expm(block * h)
    return E[:n, :n].copy(), E[:n, n:].copy()


def discrete_model(
    h: float, params: VehicleParams | None = None, psi0: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """(Phi, Gamma) of the hover model for period h (s). Cached: Monte Carlo builds thousands of
    estimators and controllers on the same model; each caller gets its own copies."""
    Phi, Gamma = _discrete_model_cached(float(h), params or VehicleParams(), float(psi0))
    return Phi.copy(), Gamma.copy()


@functools.lru_cache(maxsize=64)
def _discrete_model_cached(h: float, params: VehicleParams, psi0: float) -> tuple[np.ndarray, np.ndarray]:
    A, B = continuous_model(params, psi0)
    return discretize(A, B, h)


def measurement_matrix() -> np.ndarray:
    """C (5x10) selecting [phi, theta, psi, x, y] from the state."""
    C = np.zeros((N_MEAS, N_STATE))
    for row, idx in enumerate(MEASURED):
        C[row, idx] = 1.0
    return C


def tracked_matrix() -> np.ndarray:
    """E (3x10) selecting the tracked outputs [x, y, psi] (eq. 17)."""
    E = np.zeros((len(TRACKED), N_STATE))
    for row, idx in enumerate(TRACKED):
        E[row, idx] = 1.0
    return E


def saturate(u: np.ndarray, u_max: np.ndarray) -> np.ndarray:
    """u = [u_phi rad, u_theta rad, u_psidot rad/s] clipped to |u_i| <= u_max_i: the controller's
    saturation, applied again by whoever acts on a command (plant, estimator's prediction)."""
    return np.minimum(np.maximum(np.asarray(u, dtype=float), -u_max), u_max)
