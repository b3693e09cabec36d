"""Linear filters of the estimator: Kalman filter, MCC-KF (PAPER.md eqs. 11-16) and chi-square gated KF.

Pure: no I/O, no clock, no randomness. A filter holds only constants (the model and its tuning); the
belief (x, P) is passed in and new arrays are returned, so the caller can switch filter at run time and
keep x and P. Units and frames are those of the model the filter is built with (common.model: rad,
rad/s, m, m/s, world ENU). A filter reuses private scratch buffers: use one filter object per thread.

The hot path trusts its inputs (float64 arrays of the model's shapes); validate once at the edge with
`as_vector` / `as_covariance` (EstimatorCore does).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import scipy.linalg
import scipy.special
from scipy.linalg.lapack import dposv

from common.errors import ConfigError

MCC_DENOMINATORS = ("izanloo", "literal")
DEFAULT_WRAP_INDICES = (2,)  # psi in the measurement [phi, theta, psi, x, y]
# The literal form of (13) can give L > 1; capping log L at ln(1e6) keeps L finite and P well conditioned
# (measured channels cannot shrink below R / 1e6).
DEFAULT_MAX_LOG_WEIGHT = math.log(1e6)

_TAU = 2.0 * math.pi


def _symmetry_tol(M: np.ndarray) -> float:
    return 1e-9 * max(1.0, float(np.max(np.abs(M))))


def as_matrix(name: str, value: object, shape: tuple[int, int]) -> np.ndarray:
    """`value` as a finite float64 matrix of `shape`, or ConfigError naming `name`."""
    try:
        M = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{name} must be a numeric {shape[0]}x{shape[1]} matrix: {exc}") from None
    if M.shape != shape:
        raise ConfigError(f"{name} must have shape {shape}, got {M.shape}")
    if not np.isfinite(M).all():
        raise ConfigError(f"{name} must be finite, got NaN or inf")
    return M


def as_vector(name: str, value: object, n: int) -> np.ndarray:
    """`value` as a finite float64 vector of length n, or ConfigError naming `name`."""
    try:
        v = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{name} must be a numeric vector of length {n}: {exc}") from None
    if v.shape != (n,):
        raise ConfigError(f"{name} must have shape ({n},), got {v.shape}")
    if not np.isfinite(v).all():
        raise ConfigError(f"{name} must be finite, got {v.tolist()}")
    return v


def as_covariance(name: str, value: object, n: int, *, definite: bool = True) -> np.ndarray:
    """`value` as a symmetric positive definite (or, with definite=False, semi-definite) n x n matrix.

    Asymmetry below 1e-9 of the largest entry is removed; more raises ConfigError naming `name`.
    """
    M = as_matrix(name, value, (n, n))
    if np.max(np.abs(M - M.T)) > _symmetry_tol(M):
        raise ConfigError(f"{name} must be symmetric")
    M = 0.5 * (M + M.T)
    if definite:
        try:
            np.linalg.cholesky(M)
        except np.linalg.LinAlgError:
            raise ConfigError(
                f"{name} must be positive definite (smallest eigenvalue {np.linalg.eigvalsh(M)[0]:.3g})"
            ) from None
    else:
        lowest = float(np.linalg.eigvalsh(M)[0])
        if lowest < -1e-12 * max(1.0, float(np.max(np.abs(M)))):
            raise ConfigError(f"{name} must be positive semi-definite (smallest eigenvalue {lowest:.3g})")
    return M


def _selection(C: np.ndarray) -> tuple[int, ...]:
    """The state index each row of C picks; C must be a 0/1 selection matrix with distinct columns."""
    picked: list[int] = []
    for row in C:
        ones = np.flatnonzero(row)
        if len(ones) != 1 or row[ones[0]] != 1.0:
            raise ConfigError("C must be a selection matrix: exactly one entry 1.0 per row, the rest 0")
        picked.append(int(ones[0]))
    if len(set(picked)) != len(picked):
        raise ConfigError(f"C must select distinct states, got columns {picked}")
    return tuple(picked)


def wrap_angle(angle: float) -> float:
    """`angle` (rad) wrapped to [-pi, pi)."""
    w = (angle + math.pi) % _TAU - math.pi
    return w - _TAU if w >= math.pi else w


@dataclass(frozen=True, eq=False)
class LinearModel:
    """x_{k+1} = Phi x_k + Gamma u_k + w_k, w ~ N(0, Q);  y_k = C x_k + v_k, v ~ N(0, R).

    C must be a selection matrix (each measurement is one state). `wrap_indices` are the measurement
    channels that are angles (rad): their innovation is wrapped to [-pi, pi).
    Arrays are validated, symmetrised (Q, R) and stored read-only.
    """

    Phi: np.ndarray
    Gamma: np.ndarray
    C: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    wrap_indices: tuple[int, ...] = DEFAULT_WRAP_INDICES

    def __post_init__(self) -> None:
        Phi = np.array(self.Phi, dtype=float) if not isinstance(self.Phi, np.ndarray) else self.Phi
        if Phi.ndim != 2 or Phi.shape[0] != Phi.shape[1] or Phi.shape[0] == 0:
            raise ConfigError(f"Phi must be a square matrix, got shape {Phi.shape}")
        n = Phi.shape[0]
        Phi = as_matrix("Phi", Phi, (n, n))
        Gamma = np.array(self.Gamma, dtype=float)
        if Gamma.ndim != 2 or Gamma.shape[0] != n:
            raise ConfigError(f"Gamma must have shape ({n}, p), got {Gamma.shape}")
        Gamma = as_matrix("Gamma", Gamma, Gamma.shape)
        C = np.array(self.C, dtype=float)
        if C.ndim != 2 or C.shape[1] != n or C.shape[0] == 0:
            raise ConfigError(f"C must have shape (m, {n}) with m >= 1, got {C.shape}")
        C = as_matrix("C", C, C.shape)
        _selection(C)
        m = C.shape[0]
        Q = as_covariance("Q", self.Q, n, definite=False)
        R = as_covariance("R", self.R, m, definite=True)
        wrap = tuple(self.wrap_indices)
        for i in wrap:
            if isinstance(i, bool) or not isinstance(i, int | np.integer) or not 0 <= i < m:
                raise ConfigError(f"wrap_indices must be measurement indices in [0, {m}), got {wrap!r}")
        if len(set(wrap)) != len(wrap):
            raise ConfigError(f"wrap_indices must be distinct, got {wrap!r}")
        for name, arr in (("Phi", Phi), ("Gamma", Gamma), ("C", C), ("Q", Q), ("R", R)):
            arr.flags.writeable = False
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "wrap_indices", tuple(int(i) for i in wrap))

    @property
    def n_state(self) -> int:
        return int(self.Phi.shape[0])

    @property
    def n_input(self) -> int:
        return int(self.Gamma.shape[1])

    @property
    def n_meas(self) -> int:
        return int(self.C.shape[0])

    @property
    def measured(self) -> tuple[int, ...]:
        """The state index each measurement channel observes."""
        return _selection(self.C)


@dataclass(frozen=True, slots=True, eq=False)
class StepDiagnostics:
    """What one filter step saw and did.

    innovation: y - C x_pred (m,), angle channels wrapped to [-pi, pi); units of y.
    nis: the squared innovation size the estimator used: nu^T R^-1 nu for the MCC-KF (the kernel's
        argument), nu^T S^-1 nu with S = C P_pred C^T + R for the KF and the gated KF.
    mcc_weight: L_k of (13) (1.0 for the KF and gated KF).
    trace_p: trace of the returned P (mixed units: rad^2, m^2, ...).
    accepted: the measurement was used (False: the gate rejected it, or predict only).
    """

    innovation: np.ndarray
    nis: float
    mcc_weight: float
    trace_p: float
    accepted: bool


class KalmanFilter:
    """Kalman filter: predict (11)-(12), update with the optimal gain and the Joseph form (16)."""

    kind: ClassVar[str] = "kf"

    def __init__(self, model: LinearModel) -> None:
        self.model = model
        n, m = model.n_state, model.n_meas
        self._n = n
        self._Phi = np.ascontiguousarray(model.Phi)
        self._PhiT = np.ascontiguousarray(model.Phi.T)
        self._Gamma = np.ascontiguousarray(model.Gamma)
        self._Q = np.ascontiguousarray(model.Q)
        self._R = np.ascontiguousarray(model.R)
        self._wrap = model.wrap_indices
        idx = model.measured
        steps = {b - a for a, b in zip(idx, idx[1:], strict=False)}
        sel: slice | np.ndarray
        if len(idx) == 1 or (len(steps) == 1 and min(steps) > 0):
            # Evenly spaced increasing indices: basic slicing gives views (no copies).
            step = idx[1] - idx[0] if len(idx) > 1 else 1
            sel = slice(idx[0], idx[-1] + 1, step)
            self._ix: tuple[slice, slice] | tuple[np.ndarray, ...] = (sel, sel)
        else:
            sel = np.array(idx)
            self._ix = np.ix_(sel, sel)
        self._sel = sel
        # Joseph form (16) as one product: [I - K C, K] diag(P_pred, R) [I - K C, K]^T.
        # _M's columns of unmeasured states stay those of I; _W keeps R and the zero blocks.
        eye = np.eye(n)
        self._I_sel = np.ascontiguousarray(eye[:, sel])
        self._M = np.zeros((n, n + m))
        self._M[:, :n] = eye
        self._W = np.zeros((n + m, n + m))
        self._W[n:, n:] = self._R
        self._Wp = self._W[:n, :n]  # P_pred lives here during a step
        # Right-hand side [L C P_pred | nu] of the gain solve, Fortran order so LAPACK works in place.
        self._B = np.zeros((m, n + 1), order="F")

    def predict(self, x: np.ndarray, P: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One time update without a measurement: (x_pred, P_pred), new arrays."""
        x_pred = self._Phi @ x + self._Gamma @ u  # (11)
        P_pred = self._Phi @ P @ self._PhiT + self._Q  # (12)
        return x_pred, P_pred

    def step(
        self, x: np.ndarray, P: np.ndarray, u: np.ndarray, y: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, StepDiagnostics]:
        """Predict with the applied input u, then update with measurement y: (x, P, diagnostics)."""
        x_pred, nu, _ = self._predict_innovate(x, P, u)
        return self._update(x_pred, nu, 1.0, None)

    def _predict_innovate(
        self, x: np.ndarray, P: np.ndarray, u: np.ndarray, y: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        raise NotImplementedError  # replaced below; see _predict_innovate_impl

    def _update(
        self, x_pred: np.ndarray, nu: np.ndarray, weight: float, nis: float | None
    ) -> tuple[np.ndarray, np.ndarray, StepDiagnostics]:
        raise NotImplementedError
