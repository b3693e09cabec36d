"""Linear filters of the estimator: Kalman filter, MCC-KF (the paper's eqs. 11-16) and chi-square gated KF.

Pure: no I/O, no clock, no randomness. A filter holds only constants (the model and its tuning); the
belief (x, P) is passed in and new arrays are returned, so the caller can switch filter at run time and
keep x and P. Units and frames are those of the model the filter is built with (common.model: rad,
rad/s, m, m/s, world ENU). A filter reuses private scratch buffers: use one filter object per thread.

The hot path trusts the shapes of its inputs (float64 arrays of the model's shapes); validate once at
the edge with `as_vector` / `as_covariance` (EstimatorCore does). Every filter refuses a measurement
with a NaN or infinite entry: that step is predict only, marked not accepted.
"""

from __future__ import annotations

import itertools
import logging
import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import scipy.linalg
import scipy.special
from scipy.linalg.lapack import dposv

from uwbquad.common.errors import ConfigError
from uwbquad.common.vocabulary import Eq13Denominator, EstimatorKind, choices

log = logging.getLogger(__name__)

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


def _as_2d(name: str, value: object) -> np.ndarray:
    try:
        M = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{name} must be a numeric matrix: {exc}") from None
    if M.ndim != 2 or 0 in M.shape:
        raise ConfigError(f"{name} must be a non-empty 2-D matrix, got shape {M.shape}")
    return as_matrix(name, M, (M.shape[0], M.shape[1]))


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
        Phi = _as_2d("Phi", self.Phi)
        n = Phi.shape[0]
        if Phi.shape != (n, n):
            raise ConfigError(f"Phi must be a square matrix, got shape {Phi.shape}")
        Gamma = _as_2d("Gamma", self.Gamma)
        if Gamma.shape[0] != n:
            raise ConfigError(f"Gamma must have shape ({n}, p) to match Phi, got {Gamma.shape}")
        C = _as_2d("C", self.C)
        if C.shape[1] != n:
            raise ConfigError(f"C must have shape (m, {n}) to match Phi, got {C.shape}")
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
    nis: the squared innovation size the estimator used: ||nu||^2_{R^-1} for the MCC-KF (the kernel's
        argument, nu^T R^-1 nu or |R^-1 nu|^2 by its norm reading), nu^T S^-1 nu with
        S = C P_pred C^T + R for the KF and the gated KF. Not finite when y was (the step refused it).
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
        self._m = m
        # ndarray.dot has a fraction of the call overhead of `@` on arrays this small.
        self._Phi = np.ascontiguousarray(model.Phi)
        self._PhiT = np.ascontiguousarray(model.Phi.T)
        self._Gamma = np.ascontiguousarray(model.Gamma)
        self._Q = np.ascontiguousarray(model.Q)
        self._R = np.ascontiguousarray(model.R)
        self._wrap = model.wrap_indices
        idx = model.measured
        steps = {b - a for a, b in itertools.pairwise(idx)}
        sel: slice | np.ndarray
        if len(idx) == 1 or (len(steps) == 1 and min(steps) > 0):
            # Evenly spaced increasing indices: C P = P[sel, :] and C P C^T = P[sel, sel] are views.
            step = idx[1] - idx[0] if len(idx) > 1 else 1
            sel = slice(idx[0], idx[-1] + 1, step)
            self._ix: tuple[slice, slice] | tuple[np.ndarray, ...] = (sel, sel)
        else:
            sel = np.array(idx)
            self._ix = np.ix_(sel, sel)
        self._sel = sel
        # Joseph form (16) as one product M W M^T with M = [I - K C, K] = E - K F, E = [I, 0],
        # F = [C, -I] and W = diag(P_pred, R); W keeps R and its zero blocks, P_pred is written in.
        self._E = np.hstack([np.eye(n), np.zeros((n, m))])
        self._F = np.hstack([model.C, -np.eye(m)])
        self._W = np.zeros((n + m, n + m))
        self._W[n:, n:] = self._R
        self._Wp = self._W[:n, :n]  # P_pred of the current step
        # Right-hand side [C P_pred | nu] of the gain solve, Fortran order so LAPACK works in place.
        self._B = np.zeros((m, n + 1), order="F")
        self._Bp = self._B[:, :n]

    def predict(self, x: np.ndarray, P: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One time update without a measurement: (x_pred, P_pred), new arrays."""
        x_pred = self._Phi.dot(x) + self._Gamma.dot(u)  # (11)
        P_pred = self._Phi.dot(P).dot(self._PhiT) + self._Q  # (12)
        return x_pred, P_pred

    def step(
        self, x: np.ndarray, P: np.ndarray, u: np.ndarray, y: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, StepDiagnostics]:
        """Predict with the applied input u, then update with measurement y: (x, P, diagnostics)."""
        _, x_pred, nu = self._prior(x, P, u, y)
        K, s_inv_nu = self._gain_and_whitened(nu)
        nis = float(nu.dot(s_inv_nu))  # nu^T S^-1 nu
        if not math.isfinite(nis):  # a NaN or inf in y
            return self._refused(x_pred, nu, nis)
        x_new, P_new = self._apply(K, x_pred, nu)
        return x_new, P_new, StepDiagnostics(nu, nis, 1.0, _trace(P_new), True)

    # The parts of a step, shared by every filter. They work in the scratch buffers.

    def _prior(
        self, x: np.ndarray, P: np.ndarray, u: np.ndarray, y: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(Gamma u, x_pred, innovation); leaves P_pred in self._Wp."""
        gu = self._Gamma.dot(u)
        x_pred = self._Phi.dot(x) + gu  # (11)
        self._Wp[...] = self._Phi.dot(P).dot(self._PhiT) + self._Q  # (12)
        nu = y - x_pred[self._sel]  # y - C x_pred
        for i in self._wrap:
            nu[i] = wrap_angle(nu.item(i))
        return gu, x_pred, nu

    def _gain_and_whitened(self, nu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(K, S^-1 nu) of the KF: S = C P_pred C^T + R, K = P_pred C^T S^-1, by one Cholesky solve."""
        Wp, B = self._Wp, self._B
        S = Wp[self._ix] + self._R
        self._Bp[...] = Wp[self._sel, :]
        B[:, self._n] = nu
        # S is symmetric, so its transpose (Fortran order, no copy) is the same matrix.
        _, X, info = dposv(S.T, B, overwrite_a=1, overwrite_b=1)
        if info != 0:
            raise np.linalg.LinAlgError(f"innovation covariance S is not positive definite (LAPACK info {info})")
        return X[:, : self._n].T, X[:, self._n]

    def _refused(
        self, x_pred: np.ndarray, nu: np.ndarray, nis: float
    ) -> tuple[np.ndarray, np.ndarray, StepDiagnostics]:
        """The step without its measurement: (x_pred, P_pred, diagnostics marked not accepted)."""
        P_pred = self._Wp.copy()
        return x_pred, P_pred, StepDiagnostics(nu, nis, 1.0, _trace(P_pred), False)

    def _apply(self, K: np.ndarray, x_pred: np.ndarray, nu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(15) and (16) for gain K; new arrays."""
        x_new = x_pred + K.dot(nu)  # (15)
        M = self._E - K.dot(self._F)  # [I - K C, K]
        P_new = M.dot(self._W).dot(M.T)  # (16) (I - K C) P_pred (I - K C)^T + K R K^T
        return x_new, P_new


def _trace(P: np.ndarray) -> float:
    return sum(P.ravel()[:: P.shape[0] + 1].tolist())


class MccKalmanFilter(KalmanFilter):
    """MCC-KF (eqs. 11-16, after Izanloo et al. 2016) with the Gaussian kernel of size sigma on the
    R^-1-weighted innovation norm (dimensionless).

    denominator "izanloo" (default): G_sigma(||x_pred - Phi x_prev||) taken as 1, as in Izanloo's
    filter, so 0 < L <= 1 and L falls with the innovation. "literal": (13) as printed,
    G_sigma(||Gamma u||_{P_pred^-1}) since x_pred - Phi x_prev = Gamma u; then L may exceed 1 (a
    measurement trusted more than R says), capped at exp(max_log_weight).

    The weighted norm ||v||_A of (13) is read as sqrt(v^T A v) (the Mahalanobis distance, Izanloo's
    form, dimensionless). product_norm=True reads it with the paper's notation ||v||_A = ||A v||, i.e.
    ||R^-1 nu|| and ||P_pred^-1 Gamma u||, which are in inverse units of the channels (1/m, 1/rad).
    """

    kind: ClassVar[str] = "mcc_kf"

    def __init__(
        self,
        model: LinearModel,
        sigma: float,
        denominator: str = "izanloo",
        max_log_weight: float = DEFAULT_MAX_LOG_WEIGHT,
        *,
        product_norm: bool = False,
    ) -> None:
        super().__init__(model)
        if isinstance(sigma, bool) or not isinstance(sigma, int | float) or not math.isfinite(sigma) or sigma <= 0:
            raise ConfigError(f"sigma must be a positive finite number, got {sigma!r}")
        if denominator not in set(Eq13Denominator):
            raise ConfigError(f"denominator must be one of {choices(Eq13Denominator)}, got {denominator!r}")
        if not math.isfinite(max_log_weight) or max_log_weight < 0:
            raise ConfigError(f"max_log_weight must be a finite number >= 0, got {max_log_weight!r}")
        self.sigma = float(sigma)
        self.denominator = denominator
        self.max_log_weight = float(max_log_weight)
        self._literal = denominator == "literal"
        self.product_norm = bool(product_norm)
        # R^-1 once, by Cholesky (R is validated positive definite).
        self._Rinv = scipy.linalg.cho_solve(scipy.linalg.cho_factor(self._R), np.eye(model.n_meas))

    def log_weight(self, innovation_norm: float, drift_norm: float = 0.0) -> float:
        """log L of (13) from ||y - C x_pred||_{R^-1} and ||x_pred - Phi x_prev||_{P_pred^-1}.

        log G_sigma(e) = -e^2 / (2 sigma^2); the ratio is taken in log space (no under/overflow), the
        drift term only for the literal denominator, and the result capped at max_log_weight.
        """
        a = innovation_norm / self.sigma
        if not self._literal:
            return -0.5 * a * a
        b = drift_norm / self.sigma
        log_w = 0.5 * (b - a) * (b + a)
        if log_w != log_w:  # inf - inf or 0 * inf after an overflow of a or b
            if drift_norm > innovation_norm:
                log_w = math.inf
            elif drift_norm == innovation_norm < math.inf:
                log_w = 0.0
            else:
                log_w = -math.inf
        return min(log_w, self.max_log_weight)

    def step(
        self, x: np.ndarray, P: np.ndarray, u: np.ndarray, y: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, StepDiagnostics]:
        gu, x_pred, nu = self._prior(x, P, u, y)
        r_inv_nu = self._Rinv.dot(nu)
        # ||y - C x_pred||^2_{R^-1}: nu^T R^-1 nu, or |R^-1 nu|^2 with the product reading.
        e2 = float(r_inv_nu.dot(r_inv_nu) if self.product_norm else nu.dot(r_inv_nu))
        if not math.isfinite(e2):  # a NaN or inf in y
            return self._refused(x_pred, nu, e2)
        d = 0.0
        if self._literal:
            # ||Gamma u||_{P_pred^-1}; a copy of P_pred is factorised, the step still needs it.
            _, z, info = dposv(self._Wp, gu)
            if info != 0:
                raise np.linalg.LinAlgError(f"P_pred is not positive definite (LAPACK info {info})")
            d = math.sqrt(float(z.dot(z)) if self.product_norm else max(float(gu.dot(z)), 0.0))
        weight = math.exp(self.log_weight(math.sqrt(e2), d))  # (13); exp underflows to 0.0: K = 0
        x_new, P_new = self._apply(self._mcc_gain(weight), x_pred, nu)  # (15), (16)
        return x_new, P_new, StepDiagnostics(nu, e2, weight, _trace(P_new), True)

    def _mcc_gain(self, weight: float) -> np.ndarray:
        """(14) in the equivalent gain form K = L P_pred C^T (L C P_pred C^T + R)^-1, finite for L -> 0."""
        if weight == 1.0:  # the KF's own operations, so L = 1 reproduces it bit for bit
            return self._gain_and_whitened(np.zeros(self.model.n_meas))[0]
        Wp = self._Wp
        S = weight * Wp[self._ix] + self._R
        rhs = weight * Wp[self._sel, :]
        _, X, info = dposv(S.T, rhs, overwrite_a=1)
        if info != 0:
            raise np.linalg.LinAlgError(f"innovation covariance S is not positive definite (LAPACK info {info})")
        return X.T


class GatedKalmanFilter(KalmanFilter):
    """KF that rejects a measurement whose NIS nu^T S^-1 nu exceeds chi2.ppf(gate_probability, m);
    a rejected step is predict only. The outlier guard autopilots ship."""

    kind: ClassVar[str] = "gated_kf"

    def __init__(self, model: LinearModel, gate_probability: float = 0.997) -> None:
        super().__init__(model)
        if not isinstance(gate_probability, int | float) or not 0.0 < gate_probability < 1.0:
            raise ConfigError(f"gate_probability must be in (0, 1), got {gate_probability!r}")
        self.gate_probability = float(gate_probability)
        # chi2.ppf(p, m) as the inverse of the complemented chi-square distribution.
        self.threshold = float(scipy.special.chdtri(model.n_meas, 1.0 - self.gate_probability))

    def step(
        self, x: np.ndarray, P: np.ndarray, u: np.ndarray, y: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, StepDiagnostics]:
        _, x_pred, nu = self._prior(x, P, u, y)
        K, s_inv_nu = self._gain_and_whitened(nu)
        nis = float(nu.dot(s_inv_nu))  # nu^T S^-1 nu
        if not nis <= self.threshold:  # also rejects a NaN NIS (a NaN or inf in y)
            return self._refused(x_pred, nu, nis)
        x_new, P_new = self._apply(K, x_pred, nu)
        return x_new, P_new, StepDiagnostics(nu, nis, 1.0, _trace(P_new), True)


def make_filter(
    kind: str,
    model: LinearModel,
    *,
    sigma: float = 3.0,
    denominator: str = "izanloo",
    gate_probability: float = 0.997,
    max_log_weight: float = DEFAULT_MAX_LOG_WEIGHT,
    product_norm: bool = False,
) -> KalmanFilter:
    """The filter named by `kind` ("kf", "mcc_kf" or "gated_kf"); unused tuning is ignored."""
    if kind == "kf":
        return KalmanFilter(model)
    if kind == "mcc_kf":
        return MccKalmanFilter(model, sigma, denominator, max_log_weight, product_norm=product_norm)
    if kind == "gated_kf":
        return GatedKalmanFilter(model, gate_probability)
    raise ConfigError(f"kind must be one of {choices(EstimatorKind)}, got {kind!r}")
