"""The estimator's pure core: one KF / MCC-KF / gated-KF step per UWB fix on the hover model.

No I/O, no clock: time comes in with each call. State, input and measurement are those of
common.model: x = [phi, phi_dot, theta, theta_dot, psi, psi_dot, x, x_dot, y, y_dot] (rad, rad/s, m,
m/s; world ENU), u = [u_phi rad, u_theta rad, u_psidot rad/s], y = [phi, theta, psi, x, y].
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from uwbquad.common.config import EstimatorConfig
from uwbquad.common.constraints import LOCKED_WEIGHT
from uwbquad.common.errors import ConfigError
from uwbquad.common.model import N_INPUT, N_MEAS, N_STATE, VehicleParams, X, Y, discrete_model, measurement_matrix
from uwbquad.common.vocabulary import EstimatorKind, choices
from uwbquad.services.estimator.filters import (
    KalmanFilter,
    LinearModel,
    StepDiagnostics,
    as_covariance,
    as_vector,
    make_filter,
)

log = logging.getLogger(__name__)

MAX_COAST_STEPS = 100  # extra predictions for missed fixes before the time base is re-initialised
# A fix validates a (re-)initialisation when it and the fix before it are real (not failed) and their
# horizontal positions agree within this (m): a single fix may be a failed one published as zeros, or
# a moving median still filling up with one (it then averages a zero in).
INIT_AGREEMENT = 0.5
# A gap is counted in whole periods; this slack absorbs jitter in the stamps (fraction of a period).
_PERIOD_ROUNDING = 0.5


@dataclass(frozen=True, slots=True, eq=False)
class EstimateOutput:
    """One estimate at time t (s). state (10,), covariance (10, 10) in the units of the state;
    kind: the filter that produced it; coasted: extra predictions made for missed periods."""

    t: float
    state: np.ndarray
    covariance: np.ndarray
    diagnostics: StepDiagnostics
    kind: str
    coasted: int = 0
    initialised: bool = False  # this step (re-)initialised the state at the measurement
    position_lost: bool = False  # the position failsafe is engaged (class EstimatorCore): a prediction only


class EstimatorCore:
    """KF, MCC-KF or gated KF on the discretised hover model, at one step per period h = 1/rate_hz.

    Phi, Gamma from common.model.discrete_model(h, vehicle); Q = diag(cfg.process_noise);
    R = diag(cfg.measurement_noise); x0 = cfg.initial_state; P0 = cfg.p0 I; the psi innovation is
    wrapped to [-pi, pi).

    The gated KF runs on its own process noise, Q = diag(cfg.gated_process_noise) (`gated_model`).

    Start rule: with cfg.init_from_first_fix the core publishes nothing (step returns None) until a
    validated fix, one that is real (not `failed`) and within INIT_AGREEMENT of the real fix before
    it; that fix puts the measured channels of x0 at the measurement instead of being filtered (also
    after reset()). An MCC-KF started far from the truth otherwise rejects every fix, since its
    kernel sees the innovation against R, not against P. With cfg.relock_after = n > 0, after n
    consecutive MCC steps with L_k < LOCKED_WEIGHT (the filter has locked out) the next validated
    fix re-initialises the same way (a failed fix never does); `relocks` counts them.

    Position failsafe: the position is lost once the last usable step (a real fix the filter weighed
    in: L_k >= LOCKED_WEIGHT and accepted; or an initialisation) is more than cfg.position_timeout s
    old with only failed fixes since, or more than cfg.weight_timeout s old with real fixes all
    weighted or gated out. While lost the core fuses nothing (a failed fix's zeros never enter the
    state; each step is a prediction, flagged position_lost) and re-acquires only at a validated
    fix, which re-initialises the state as the start rule does; `losses` counts the losses. Until
    the timeout the filters see every fix as before (the KF's response to failed fixes is the
    paper's finding, section VI).
    """

    def __init__(
        self,
        cfg: EstimatorConfig,
        vehicle: VehicleParams | None = None,
        *,
        max_coast_steps: int = MAX_COAST_STEPS,
    ) -> None:
        if isinstance(max_coast_steps, bool) or not isinstance(max_coast_steps, int) or max_coast_steps < 0:
            raise ConfigError(f"max_coast_steps must be an integer >= 0, got {max_coast_steps!r}")
        self.cfg = cfg
        self.period = 1.0 / cfg.rate_hz  # h, s
        self.max_coast_steps = max_coast_steps
        Phi, Gamma = discrete_model(self.period, vehicle)
        self.model = LinearModel(
            Phi=Phi,
            Gamma=Gamma,
            C=measurement_matrix(),
            Q=np.diag(cfg.process_noise),
            R=np.diag(cfg.measurement_noise),
            wrap_indices=(2,),  # psi
        )
        self.gated_model = LinearModel(
            Phi=Phi, Gamma=Gamma, C=measurement_matrix(), Q=np.diag(cfg.gated_process_noise),
            R=np.diag(cfg.measurement_noise), wrap_indices=(2,))
        measured = self.model.measured
        self._xy = [measured.index(X), measured.index(Y)]  # the fix's (x, y) within y
        self._x0 = as_vector("estimator.initial_state", cfg.initial_state, N_STATE)
        self._P0 = as_covariance("P0", cfg.p0 * np.eye(N_STATE), N_STATE)
        self._sigma = cfg.sigma
        self._filter: KalmanFilter = self._make(cfg.kind, cfg.sigma)
        self._x = self._x0.copy()
        self._P = self._P0.copy()
        self._t_prev: float | None = None
        self._initialised = not cfg.init_from_first_fix
        self._locked_steps = 0
        self._previous_fix: np.ndarray | None = None  # (x, y) of the last real fix, m
        self.relocks = 0
        self._last_usable: float | None = None  # t of the last usable step (class docstring), s
        self._real_since_usable = False          # a real fix came after it (weighted out)
        self._lost = False
        self.losses = 0
        # x, P at the last usable step and the inputs of every period since: a lost position is
        # predicted from there, so fixes filtered before the timeout (a KF's zeros) leave no trace.
        self._usable_state: tuple[np.ndarray, np.ndarray] | None = None
        self._since_usable: list[np.ndarray] = []

    @property
    def initialised(self) -> bool:
        """False until the first validated fix when cfg.init_from_first_fix (and again after reset())."""
        return self._initialised

    @property
    def position_lost(self) -> bool:
        """The position failsafe is engaged (class docstring)."""
        return self._lost

    @property
    def kind(self) -> str:
        return self._filter.kind

    @property
    def sigma(self) -> float:
        """MCC kernel size (kept while another kind runs, used when switching back)."""
        return self._sigma

    @property
    def state(self) -> np.ndarray:
        return self._x.copy()

    @property
    def covariance(self) -> np.ndarray:
        return self._P.copy()

    @property
    def last_time(self) -> float | None:
        """t of the last step or prediction (s), None before the first and after reset()."""
        return self._t_prev

    def step(self, t: float, u: np.ndarray, y: np.ndarray, *, failed: bool = False) -> EstimateOutput | None:
        """Fuse measurement y taken at time t (s); u is the command applied over the last period.

        failed: the fix in y is a failed one (the UWB fix's n_used == 0, published as zeros or averaged
        into a median); it is filtered like any other but never validates a (re-)initialisation.
        Returns None while the start rule waits for a validated fix (class docstring)."""
        t = self._check_time(t)
        u_arr = as_vector("u", u, N_INPUT)
        y_arr = as_vector("y", y, N_MEAS)
        validated = self._validates(y_arr, failed)
        if not self._initialised:
            return self._initialise(t, y_arr) if validated else None
        if self._lost:
            if validated:
                log.warning("position re-acquired at a validated fix at t = %.2f s", t)
                return self._initialise(t, y_arr)
            return self._predicted(t, u_arr)
        coasted = self._coast(t, u_arr)
        self._x, self._P, diag = self._filter.step(self._x, self._P, u_arr, y_arr)
        self._t_prev = t
        if not failed and diag.accepted and diag.mcc_weight >= LOCKED_WEIGHT:
            self._usable(t)
        else:
            self._since_usable.extend([u_arr] * (coasted + 1))
            if len(self._since_usable) > self.max_coast_steps:  # too old to predict from (or the failsafe is off)
                self._usable_state, self._since_usable = None, []
            if self._times_out(t, failed):
                return self._predicted(t, u_arr, coasted)
        if self.cfg.relock_after and diag.mcc_weight < LOCKED_WEIGHT:
            self._locked_steps += 1
            if self._locked_steps >= self.cfg.relock_after and validated:
                log.warning("MCC-KF locked out for %d steps at t = %.2f s: re-initialising at the fix",
                            self._locked_steps, t)
                self.relocks += 1
                return self._initialise(t, y_arr)
        else:
            self._locked_steps = 0
        return EstimateOutput(t, self._x.copy(), self._P.copy(), diag, self.kind, coasted)

    def _times_out(self, t: float, failed: bool) -> bool:
        """After an unusable step at t: has the position just been lost (class docstring)?"""
        self._real_since_usable |= not failed
        if self._last_usable is None:
            self._last_usable = t
        timeout = self.cfg.weight_timeout if self._real_since_usable else self.cfg.position_timeout
        if not (timeout and t - self._last_usable > timeout):
            return False
        log.warning("position lost at t = %.2f s: no usable UWB information for %.2f s (%s)", t,
                    t - self._last_usable, "fixes weighted out" if self._real_since_usable else "failed fixes")
        self._lost = True
        self.losses += 1
        if self._usable_state is not None:
            x, P = self._usable_state
            for u in self._since_usable:
                x, P = self._filter.predict(x, P, u)
            self._x, self._P = x, P
        self._usable_state, self._since_usable = None, []
        return True

    def _usable(self, t: float) -> None:
        self._last_usable, self._real_since_usable = t, False
        self._usable_state, self._since_usable = (self._x.copy(), self._P.copy()), []

    def _predicted(self, t: float, u: np.ndarray, coasted: int = 0) -> EstimateOutput:
        """A step while the position is lost: the prediction to t (already made if this step's filter ran)."""
        if self._t_prev != t:
            coasted = self.predict_only(t, u).coasted
        diag = StepDiagnostics(innovation=np.zeros(N_MEAS), nis=0.0, mcc_weight=0.0,
                               trace_p=float(np.trace(self._P)), accepted=False)
        return EstimateOutput(t, self._x.copy(), self._P.copy(), diag, self.kind, coasted, position_lost=True)

    def _validates(self, y: np.ndarray, failed: bool) -> bool:
        """The start rule: this fix and the one before it are real and agree within INIT_AGREEMENT."""
        if failed:
            self._previous_fix = None
            return False
        here, before = y[self._xy], self._previous_fix
        self._previous_fix = here
        return before is not None and math.dist(here.tolist(), before.tolist()) <= INIT_AGREEMENT

    def _initialise(self, t: float, y: np.ndarray) -> EstimateOutput:
        """x0 with its measured channels at y, P0; velocities and rates from x0 (zero by default)."""
        x = self._x0.copy()
        x[list(self.model.measured)] = y
        self._x, self._P = x, self._P0.copy()
        self._t_prev = t
        self._initialised = True
        self._locked_steps = 0
        self._lost = False
        self._usable(t)
        diag = StepDiagnostics(innovation=np.zeros(N_MEAS), nis=0.0, mcc_weight=1.0,
                               trace_p=float(np.trace(self._P)), accepted=True)
        return EstimateOutput(t, self._x.copy(), self._P.copy(), diag, self.kind, 0, initialised=True)

    def resume(self, t: float, state: np.ndarray, covariance: np.ndarray) -> None:
        """Continue from an estimate published at time t (s) by a previous instance (a restarted
        estimator): x and P as given, started, its time base at t, so the next step predicts over the
        periods missed since (up to max_coast_steps)."""
        t = self._check_time(t)
        self._x = as_vector("resumed state", state, N_STATE)
        self._P = as_covariance("resumed covariance", covariance, N_STATE)
        self._t_prev = t
        self._initialised = True
        self._locked_steps = 0
        self._lost = False
        self._usable(t)

    def predict_only(self, t: float, u: np.ndarray) -> EstimateOutput:
        """Advance to time t (s) without a measurement (no fix this period)."""
        t = self._check_time(t)
        u_arr = as_vector("u", u, N_INPUT)
        coasted = self._coast(t, u_arr)
        self._x, self._P = self._filter.predict(self._x, self._P, u_arr)
        self._t_prev = t
        diag = StepDiagnostics(
            innovation=np.zeros(N_MEAS), nis=0.0, mcc_weight=1.0, trace_p=float(np.trace(self._P)), accepted=False
        )
        return EstimateOutput(t, self._x.copy(), self._P.copy(), diag, self.kind, coasted)

    def set_kind(self, kind: str, sigma: float | None = None) -> None:
        """Switch filter at run time, keeping the current x and P; sigma (MCC kernel) if given."""
        new_sigma = self._sigma if sigma is None else sigma
        if isinstance(new_sigma, bool) or not isinstance(new_sigma, int | float) or not (
            math.isfinite(new_sigma) and new_sigma > 0
        ):
            raise ConfigError(f"sigma must be a positive finite number, got {new_sigma!r}")
        self._filter = self._make(kind, new_sigma)
        self._sigma = float(new_sigma)

    def reset(self) -> None:
        """Back to x0, P0 and no time base (re-initialised at the next validated fix if
        cfg.init_from_first_fix, the fix before the reset not counted); the filter kind and sigma stay."""
        self._x = self._x0.copy()
        self._P = self._P0.copy()
        self._t_prev = None
        self._initialised = not self.cfg.init_from_first_fix
        self._locked_steps = 0
        self._previous_fix = None
        self._lost, self._last_usable, self._real_since_usable = False, None, False
        self._usable_state, self._since_usable = None, []

    def _make(self, kind: str, sigma: float) -> KalmanFilter:
        if kind not in set(EstimatorKind):
            raise ConfigError(f"kind must be one of {choices(EstimatorKind)}, got {kind!r}")
        return make_filter(
            kind,
            self.gated_model if kind == EstimatorKind.GATED_KF else self.model,
            sigma=sigma,
            denominator=self.cfg.mcc_denominator,
            gate_probability=self.cfg.gate_probability,
            product_norm=self.cfg.mcc_product_norm,
        )

    def _check_time(self, t: float) -> float:
        if isinstance(t, bool) or not isinstance(t, int | float | np.floating | np.integer) or not math.isfinite(t):
            raise ConfigError(f"t must be a finite number of seconds, got {t!r}")
        t = float(t)
        if self._t_prev is not None and t < self._t_prev:
            raise ConfigError(f"t = {t} s is earlier than the previous step's t = {self._t_prev} s")
        return t

    def _coast(self, t: float, u: np.ndarray) -> int:
        """Predict once per period missed since the last step (holding u), before this step's own predict."""
        if self._t_prev is None:
            return 0
        missed = math.floor((t - self._t_prev) / self.period + _PERIOD_ROUNDING) - 1
        if missed <= 0:
            return 0
        if missed > self.max_coast_steps:
            log.warning(
                "%.3f s since the last step (%d periods): predicting %d and restarting the time base at %.3f s",
                t - self._t_prev, missed + 1, self.max_coast_steps, t,
            )
            missed = self.max_coast_steps
        predict = self._filter.predict
        x, P = self._x, self._P
        for _ in range(missed):
            x, P = predict(x, P, u)
        self._x, self._P = x, P
        return missed
