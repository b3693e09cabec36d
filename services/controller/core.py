"""LQR with integral action on [x, y, psi] (eqs. 17-18): the controller's pure core.

Augmented state x_bar = [x (10, common.model), i (3)], i_{k+1} = i_k + r_k - E x_hat_k (17), gain
from the discrete algebraic Riccati equation of the augmented system with Q = diag(q_state,
q_integral) and R = diag(r_input) (18). Units: x_hat in the model's units (rad, rad/s, m, m/s),
r = [x m, y m, psi rad] ENU, u = [u_phi rad, u_theta rad, u_psidot rad/s].

Two forms of the control law, same gain and closed-loop poles:
- "deviation" (default): u = -L_x (x_hat - x_ref) - L_i i, x_ref the hover equilibrium at r
  (x, y, psi from r, everything else 0); the integrator only trims steady-state errors.
- "literal": u = -L_x x_hat - L_i i, eq. 17 as printed; with i starting at 0 it regulates toward
  the origin until the integrator has wound up to -L_i^-1 L_x x_ref.
The integrator is fed with the estimate E x_hat (not a raw fix), so a failed UWB fix published as
zeros does not wind it up any more than it moves the estimate.

x_hat is the estimator's posterior x_{k|k} (eq. 15) by default. With cfg.prior_estimate the law
runs on the a-priori estimate x_{k|k-1} = Phi x_{k-1|k-1} + Gamma u_{k-1} (eq. 11), formed here from
the previous estimate and the previous (saturated) command; the first step after construction or
reset() has no previous one and uses the posterior.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import cast

import numpy as np
import scipy.linalg

from uwbquad.common.config import ControllerConfig
from uwbquad.common.errors import ConfigError
from uwbquad.common.model import N_INPUT, N_STATE, PSI, TRACKED, VehicleParams, X, Y, discrete_model, tracked_matrix
from uwbquad.common.vocabulary import ControllerForm, choices

log = logging.getLogger(__name__)

N_TRACKED = len(TRACKED)
Form = ControllerForm


@dataclass(frozen=True, slots=True)
class ControlOutput:
    """u: saturated command [u_phi rad, u_theta rad, u_psidot rad/s]; saturated: some channel
    was clipped; integral: i_{k+1} after this step, the running sum of r - E x_hat over steps
    [x m, y m, psi rad] (a sum, not scaled by h)."""

    u: np.ndarray
    saturated: bool
    integral: np.ndarray


def augmented_system(Phi: np.ndarray, Gamma: np.ndarray, E: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(A_bar, B_bar) of [x; i] with x+ = Phi x + Gamma u and i+ = i - E x (+ r, exogenous) (17)."""
    n, m = Gamma.shape
    p = E.shape[0]
    A = np.zeros((n + p, n + p))
    A[:n, :n] = Phi
    A[n:, :n] = -E
    A[n:, n:] = np.eye(p)
    B = np.zeros((n + p, m))
    B[:n] = Gamma
    return A, B


def dlqr_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Infinite-horizon discrete LQR: (K, P) with u = -K x minimising sum x'Qx + u'Ru.

    P solves P = A'PA - A'PB (R + B'PB)^-1 B'PA + Q; K = (R + B'PB)^-1 B'PA. Raises ConfigError
    when no stabilising solution exists (a marginal mode left unweighted, or not stabilisable).
    Memoised on the matrices' bytes: Monte Carlo builds thousands of identical controllers.
    """
    key = tuple(np.ascontiguousarray(M, dtype=float).tobytes() + bytes(str(M.shape), "ascii") for M in (A, B, Q, R))
    if key not in _GAINS:
        _GAINS[key] = _solve_dlqr(A, B, Q, R)
    K, P = _GAINS[key]
    return K.copy(), P.copy()


_GAINS: dict[tuple[bytes, ...], tuple[np.ndarray, np.ndarray]] = {}


def _solve_dlqr(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    try:
        P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ConfigError(f"controller: the Riccati equation has no stabilising solution ({exc})") from None
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    radius = float(np.max(np.abs(np.linalg.eigvals(A - B @ K))))
    if not radius < 1.0:
        raise ConfigError(
            f"controller: the LQR closed loop is not stable (spectral radius {radius:.6f}); "
            "every marginal mode (positions, yaw, integrators) needs a positive weight")
    return K, P


class LqrController:
    """Discrete LQR with integral action (eqs. 17-18), saturation and optional anti-windup.

    cfg: gains, limits, initial reference; Phi (10x10), Gamma (10x3): the discrete model at
    h = 1 / cfg.rate_hz; form: "deviation" or "literal" (module docstring).
    """

    def __init__(self, cfg: ControllerConfig, Phi: np.ndarray, Gamma: np.ndarray,
                 form: Form = ControllerForm.DEVIATION) -> None:
        if not isinstance(cfg, ControllerConfig):
            raise ConfigError(f"controller: cfg must be a ControllerConfig, got {type(cfg).__name__}")
        if form not in set(ControllerForm):
            raise ConfigError(f"controller.form must be one of {choices(ControllerForm)}, got {form!r}")
        Phi = np.asarray(Phi, dtype=float)
        Gamma = np.asarray(Gamma, dtype=float)
        if Phi.shape != (N_STATE, N_STATE):
            raise ConfigError(f"controller: Phi must be {N_STATE}x{N_STATE}, got {Phi.shape}")
        if Gamma.shape != (N_STATE, N_INPUT):
            raise ConfigError(f"controller: Gamma must be {N_STATE}x{N_INPUT}, got {Gamma.shape}")
        if not (np.isfinite(Phi).all() and np.isfinite(Gamma).all()):
            raise ConfigError("controller: Phi and Gamma must be finite")
        for name, values, size in (("q_state", cfg.q_state, N_STATE), ("q_integral", cfg.q_integral, N_TRACKED),
                                   ("r_input", cfg.r_input, N_INPUT), ("u_max", cfg.u_max, N_INPUT),
                                   ("reference", cfg.reference, N_TRACKED)):
            if len(values) != size:
                raise ConfigError(f"controller.{name} must have {size} entries, got {len(values)}")
        self._cfg = cfg
        self._form: Form = form
        self._E = tracked_matrix()
        self._tracked = np.array(TRACKED)
        A, B = augmented_system(Phi, Gamma, self._E)
        Q = np.diag([*cfg.q_state, *cfg.q_integral])  # (18) Q = diag(q_state, q_integral)
        R = np.diag(cfg.r_input)                        # (18) R = diag(r_input)
        for i, q in enumerate(cfg.q_integral):
            if q <= 0:
                raise ConfigError(
                    f"controller.q_integral[{i}] must be > 0: an unweighted integrator is a marginal mode, got {q!r}")
        self._K, self._P = dlqr_gain(A, B, Q, R)
        self._Phi, self._Gamma = Phi, Gamma
        self._prior = cfg.prior_estimate
        self._previous: tuple[np.ndarray, np.ndarray] | None = None  # (x_{k-1|k-1}, u_{k-1})
        self._A_bar, self._B_bar = A, B
        self._Lx = self._K[:, :N_STATE].copy()
        self._Li = self._K[:, N_STATE:].copy()
        self._u_max = np.array(cfg.u_max, dtype=float)
        self._anti_windup = cfg.anti_windup
        self._reference = np.zeros(N_TRACKED)
        self._x_ref = np.zeros(N_STATE)
        self._integral = np.zeros(N_TRACKED)
        self.set_reference(np.array(cfg.reference, dtype=float))

    @classmethod
    def from_config(cls, cfg: ControllerConfig, vehicle: VehicleParams | None = None,
                    form: Form | None = None, psi0: float | None = None) -> LqrController:
        """Build from the hover model discretised at h = 1 / cfg.rate_hz, linearised at heading psi0
        (rad; default the configured reference heading); form defaults to cfg.form."""
        heading = cfg.reference[2] if psi0 is None else psi0
        Phi, Gamma = discrete_model(1.0 / cfg.rate_hz, vehicle, heading)
        return cls(cfg, Phi, Gamma, form=form or cast(Form, cfg.form))

    @property
    def gain_state(self) -> np.ndarray:
        """L_x (3x10)."""
        return self._Lx.copy()

    @property
    def gain_integral(self) -> np.ndarray:
        """L_i (3x3)."""
        return self._Li.copy()

    @property
    def riccati(self) -> np.ndarray:
        """P (13x13) of the augmented problem."""
        return self._P.copy()

    @property
    def augmented(self) -> tuple[np.ndarray, np.ndarray]:
        """(A_bar 13x13, B_bar 13x3) of the augmented system."""
        return self._A_bar.copy(), self._B_bar.copy()

    @property
    def form(self) -> Form:
        return self._form

    @property
    def reference(self) -> np.ndarray:
        """r = [x m, y m, psi rad]."""
        return self._reference.copy()

    @property
    def integral(self) -> np.ndarray:
        return self._integral.copy()

    def restore_integral(self, value: np.ndarray) -> None:
        """Set the integrator i (3,) to an earlier value of it (the position failsafe rolls back what
        it integrated from estimates no usable measurement backed)."""
        v = np.asarray(value, dtype=float)
        if v.shape != (N_TRACKED,) or not np.isfinite(v).all():
            raise ConfigError(f"controller integral must be 3 finite numbers, got {value!r}")
        self._integral = v.copy()

    def set_reference(self, r: np.ndarray) -> None:
        """Set r = [x m, y m, psi rad] (ENU); takes effect at the next step."""
        r = np.asarray(r, dtype=float)
        if r.shape != (N_TRACKED,):
            raise ConfigError(f"controller reference must have shape (3,), got {r.shape}")
        if not np.isfinite(r).all():
            raise ConfigError(f"controller reference must be finite, got {r.tolist()}")
        self._reference = r.copy()
        self._x_ref = np.zeros(N_STATE)
        self._x_ref[X], self._x_ref[Y], self._x_ref[PSI] = r

    def reset(self) -> None:
        """Zero the integrator and forget the previous estimate (the reference is kept)."""
        self._integral = np.zeros(N_TRACKED)
        self._previous = None

    def hold(self) -> ControlOutput:
        """The position failsafe's command: level attitude, zero yaw rate (u = 0). The integrator is
        held (no estimate to integrate); the previous estimate is forgotten, as after reset()."""
        self._previous = None
        return ControlOutput(u=np.zeros(N_INPUT), saturated=False, integral=self._integral.copy())

    def step(self, t: float, x_hat: np.ndarray, *, integrate: bool = True) -> ControlOutput:
        """One control period from the state estimate x_hat (10, model units) stamped t (s).

        The law is in discrete time: each call is one period of eq. 17 whatever t is, so a late or
        reordered estimate is still used (t is only checked to be finite). integrate False holds the
        integrator (the position failsafe's dead reckoning and recovery: an error that no measurement
        backs, or the return from a loss, is no steady disturbance to integrate)."""
        if not math.isfinite(t):
            raise ValueError(f"controller.step: t must be finite, got {t!r}")
        x_hat = np.asarray(x_hat, dtype=float)
        if x_hat.shape != (N_STATE,):
            raise ValueError(f"controller.step: x_hat must have shape ({N_STATE},), got {x_hat.shape}")
        if not np.isfinite(x_hat).all():
            raise ValueError(f"controller.step: x_hat must be finite, got {x_hat.tolist()}")
        if self._prior:
            posterior, previous = x_hat, self._previous
            if previous is not None:
                x_hat = self._Phi @ previous[0] + self._Gamma @ previous[1]  # (11)
        i = self._integral
        if self._form == "deviation":
            u = -self._Lx @ (x_hat - self._x_ref) - self._Li @ i
        else:
            u = -self._Lx @ x_hat - self._Li @ i  # (17) u_k = -L_x x_hat_k - L_i i_k
        clipped = np.minimum(np.maximum(u, -self._u_max), self._u_max)  # |u| <= u_max per channel
        saturated = bool((clipped != u).any())
        if integrate and not (saturated and self._anti_windup):
            # (17) i_{k+1} = i_k + r_k - E x_hat_k; conditional integration holds i while saturated.
            self._integral = i + self._reference - x_hat[self._tracked]
        if self._prior:
            self._previous = (posterior.copy(), clipped)
        return ControlOutput(u=clipped, saturated=saturated, integral=self._integral.copy())
