"""The range estimator's pure core (estimator kind "range_mcc"): the RangeFilter of
range_filter.py fed with each RangeSet at its own stamp, started and re-started only at a validated
fix, and its belief written as the 10-state of common.model so the controller and dashboard read it
like the paper's estimates.

No I/O, no clock. Time comes in with each call (s, bus time). Positions m ENU.

- Anchors: from the UWB service's AnchorLayout (`set_layout`); ranges before a layout are dropped.
- Start and re-start: a UWB fix that is real (n_used > 0) starts the filter when `RangeFilter.check_fix`
  accepts it against the latest valid range of each anchor taken within `FIX_WINDOW` periods before the
  fix (chi-square on the whitened residuals, the bias estimates and their variances included); while
  the filter `wants_fix` (lost, or its position std above reacquire_std) such a fix re-initialises
  its motion (`relocks` counts them). Nothing else ever re-initialises it.
- Fusion: `on_ranges` predicts to the set's stamp and fuses its valid ranges in order; `on_tdoa` does
  the same with a TdoaSet's valid differences d_j - d_i (uwb.mode "tdoa", `RangeFilter.update_tdoa`).
  A set stamped before the last one (reordered by a link) is fused without predicting back (its dt is
  taken as 0) and counted in `late_sets`.
- In TDoA mode the start rule checks the fix with `RangeFilter.check_tdoa_fix` against the latest
  valid difference of each anchor pair within `FIX_WINDOW` periods before it (when there are too few
  recent two-way ranges for `check_fix`).
- Position failsafe (as EstimatorCore's): the position is lost once the last set with an accepted
  range (or the last start) is more than cfg.position_timeout s old with no valid range since (no
  anchors behind the sets), or more than cfg.weight_timeout s old with the ranges all gated or
  weighted out; `losses` counts the losses. The filter keeps predicting and fusing what ranges come
  (its belief is published, flagged `position_lost`); the position is back only at a validated fix,
  which re-initialises the filter there as the start rule does.
- Motion model (cfg.range_motion): "constant_velocity", the generic model of range_filter.py (white
  acceleration of density range_accel_noise); or "hover", the paper's translation at held altitude
  (eq. 4, thrust f_T = m g / (cos phi cos theta); eq. 5 is its linearisation) driven by the IMU
  attitude: a = g [cos psi tan theta + sin psi tan phi / cos theta,
                   sin psi tan theta - cos psi tan phi / cos theta] (m/s^2, ENU),
  held from each ImuSample to the next (`on_imu` predicts to each IMU stamp), with white acceleration
  of density range_hover_accel_noise for what it leaves out (disturbances, IMU noise). The inner-loop
  model with the applied command (eq. 6) is not used: the IMU attitude is measured at 100 Hz.
  The attitude channels of the 10-state are the IMU's own (`estimate`).
"""

from __future__ import annotations

import bisect
import logging
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from uwbquad.common.config import EstimatorConfig
from uwbquad.common.errors import ConfigError
from uwbquad.common.model import GRAVITY, N_STATE, PHI, PSI, THETA, X, Y
from uwbquad.common.vocabulary import RangeMotion
from uwbquad.services.estimator.range_filter import (
    AnchorHealth,
    RangeFilter,
    RangeFilterParams,
    RangeUpdate,
)

log = logging.getLogger(__name__)

# The window (in estimator periods, 1/rate_hz) of ranges a fix is checked against: a round of the
# "all" schedule has the fix's own stamp, a cycle of the "slot" schedule spans one period before it.
FIX_WINDOW = 1.5
INPUT_HISTORY = 400  # IMU samples kept (4 s at 100 Hz): ranges later than that are fused with the oldest
_ANGLES = np.array([PHI, THETA, PSI])
_RATES = _ANGLES + 1  # phi_dot, theta_dot, psi_dot follow their angles
_ATTITUDE_DIAGONAL = np.concatenate([_ANGLES, _RATES]) * (N_STATE + 1)  # flat indices of their variances


def _stamp(item: tuple[float, np.ndarray]) -> float:
    return item[0]


def hover_acceleration(attitude: np.ndarray, g: float = GRAVITY) -> np.ndarray:
    """Horizontal acceleration (m/s^2, ENU x, y) of eq. 4 at held altitude for attitude [phi, theta,
    psi] (rad, ZYX): the thrust m g / (cos phi cos theta) tilted by the attitude."""
    phi, theta, psi = np.asarray(attitude, dtype=float)[:3].tolist()
    tp, tt, ct = math.tan(phi), math.tan(theta), math.cos(theta)
    c, s = math.cos(psi), math.sin(psi)
    return np.array([g * (c * tt + s * tp / ct), g * (s * tt - c * tp / ct)])


def range_params(cfg: EstimatorConfig) -> RangeFilterParams:
    """The RangeFilter tuning that cfg selects (the rest are range_filter.py's documented defaults)."""
    q = cfg.range_hover_accel_noise if cfg.range_motion == RangeMotion.HOVER else cfg.range_accel_noise
    return RangeFilterParams(dim=cfg.range_dim, altitude=cfg.range_altitude, accel_noise=q,
                             range_std=cfg.range_std, estimate_biases=cfg.range_estimate_biases,
                             kernel_efficiency=cfg.range_kernel_efficiency, gate_prob=cfg.range_gate_prob,
                             bias_prior_std=cfg.range_bias_prior_std)


@dataclass(frozen=True, slots=True, eq=False)
class RangeStep:
    """What one RangeSet did: the updates of its valid ranges (in order), and whether the filter is
    running (False while it waits for a validated fix: nothing was fused)."""

    t: float
    updates: tuple[RangeUpdate, ...]
    running: bool


class RangeEstimatorCore:
    """RangeFilter with the start rule of the module docstring; `estimate` gives the 10-state."""

    def __init__(self, cfg: EstimatorConfig) -> None:
        self.cfg = cfg
        self.params = range_params(cfg)
        self.period = 1.0 / cfg.rate_hz
        self._filter: RangeFilter | None = None
        self._positions: dict[int, np.ndarray] = {}
        self._latest: dict[int, tuple[float, float]] = {}  # anchor -> (stamp s, range m), valid ranges only
        # (anchor_i, anchor_j) -> (stamp s, difference d_j - d_i m), valid TDoA measurements only
        self._latest_tdoa: dict[tuple[int, int], tuple[float, float]] = {}
        self._running = False
        self._t: float | None = None
        # (stamp s, acceleration m/s^2 (2,)) of the hover model, each held until the next.
        self._inputs: deque[tuple[float, np.ndarray]] = deque(maxlen=INPUT_HISTORY)
        self.hover = cfg.range_motion == RangeMotion.HOVER
        self.relocks = 0
        self.late_sets = 0
        self._state_index = np.array([X, Y, X + 1, Y + 1])
        self._filter_index = np.array([0, 1, self.params.dim, self.params.dim + 1])
        self._last_usable: float | None = None  # stamp of the last accepted range or start, s
        self._real_since_usable = False          # a valid range came since (all gated or weighted out)
        self._lost = False
        self.losses = 0

    @property
    def position_lost(self) -> bool:
        """The position failsafe is engaged (module docstring)."""
        return self._lost

    @property
    def running(self) -> bool:
        """True once a validated fix has started the filter (and until reset)."""
        return self._running

    @property
    def filter(self) -> RangeFilter | None:
        return self._filter

    @property
    def last_time(self) -> float | None:
        return self._t

    def set_layout(self, anchor_ids: Sequence[int], positions: np.ndarray) -> None:
        """The anchors (ids, positions (n, 3) m ENU). A layout with other ids rebuilds the filter (it then
        waits for a validated fix again); the same ids only move the anchors."""
        ids = tuple(int(i) for i in anchor_ids)
        pos = np.asarray(positions, dtype=float).reshape(len(ids), 3)
        if not np.all(np.isfinite(pos)):
            raise ConfigError("anchor positions must be finite")
        self._positions = {a: pos[k].copy() for k, a in enumerate(ids)}
        if self._filter is None or self._filter.anchor_ids != ids:
            start = np.mean(pos[:, :self.params.dim], axis=0)
            wide = np.eye(self.params.dim) * self.params.max_position_std**2
            self._filter = RangeFilter(ids, self.params, start, wide)
            self._running = False
            self._latest.clear()
            self._latest_tdoa.clear()

    def reset(self) -> None:
        """Wait for a validated fix again; the anchors and the bias estimates are kept."""
        self._running = False
        self._t = None
        self._latest.clear()
        self._latest_tdoa.clear()
        self._last_usable, self._lost = None, False

    def on_imu(self, t: float, attitude: np.ndarray, g: float = GRAVITY) -> None:
        """An IMU attitude [phi, theta, psi] (rad) at t (s): with the hover model, its acceleration holds
        from t until the next sample's stamp (kept for INPUT_HISTORY s, so late ranges are fused at their
        own stamp with the inputs that applied then)."""
        if not self.hover:
            return
        if self._inputs and t < self._inputs[-1][0]:
            return  # out of order: the inputs stay sorted by stamp
        self._inputs.append((t, hover_acceleration(attitude, g)))

    def _advance(self, f: RangeFilter, t_from: float, t_to: float) -> None:
        """Predict f from t_from to t_to (s), piecewise under the held inputs of the hover model."""
        if not self.hover or not self._inputs:
            f.predict(t_to - t_from)
            return
        d = self.params.dim
        inputs = self._inputs
        k = max(bisect.bisect_right(inputs, t_from, key=_stamp) - 1, 0)  # the input in force at t_from (or the oldest)
        t = t_from
        while t < t_to:
            nxt = inputs[k + 1][0] if k + 1 < len(inputs) else math.inf
            end = min(nxt, t_to)
            a = inputs[k][1]
            f.predict(end - t, a if d == 2 else np.append(a, 0.0))
            t = end
            if end == nxt:
                k += 1

    @property
    def input_time(self) -> float | None:
        """Stamp of the latest hover-model input (s), None without one."""
        return self._inputs[-1][0] if self.hover and self._inputs else None

    def on_ranges(self, t: float, anchor_ids: Sequence[int], ranges: Sequence[float],
                  valid: Sequence[bool]) -> RangeStep:
        """Fuse one RangeSet taken at t (s): predict to t, then each valid range to a known anchor."""
        if not math.isfinite(t):
            raise ConfigError(f"range stamp must be finite, got {t!r}")
        f = self._filter
        known = [(int(a), float(r)) for a, r, v in zip(anchor_ids, ranges, valid, strict=True)
                 if v and int(a) in self._positions]
        for a, r in known:
            self._latest[a] = (t, r)
        if f is None or not self._predict_to(f, t):
            return RangeStep(t, (), False)
        updates = tuple(f.update_range(a, r, self._positions[a]) for a, r in known)
        self._track_usable(t, updates)
        return RangeStep(t, updates, True)

    def _predict_to(self, f: RangeFilter, t: float) -> bool:
        """Predict a running filter to a set's stamp t (s); a set stamped before the last one is fused
        without predicting back and counted in late_sets. False while the filter has not started."""
        if not self._running:
            return False
        assert self._t is not None
        if t < self._t:
            self.late_sets += 1
        else:
            self._advance(f, self._t, t)
            self._t = t
        return True

    def on_tdoa(self, t: float, anchor_i: Sequence[int], anchor_j: Sequence[int], differences: Sequence[float],
                valid: Sequence[bool]) -> RangeStep:
        """Fuse one TdoaSet taken at t (s): predict to t, then each valid difference d_j - d_i (m) between
        two known anchors."""
        if not math.isfinite(t):
            raise ConfigError(f"TDoA stamp must be finite, got {t!r}")
        f = self._filter
        known = [(int(i), int(j), float(dz)) for i, j, dz, v in zip(anchor_i, anchor_j, differences, valid, strict=True)
                 if v and int(i) in self._positions and int(j) in self._positions and int(i) != int(j)]
        for i, j, dz in known:
            self._latest_tdoa[(i, j)] = (t, dz)
        if f is None or not self._predict_to(f, t):
            return RangeStep(t, (), False)
        updates = tuple(f.update_tdoa(i, j, dz, self._positions[i], self._positions[j]) for i, j, dz in known)
        self._track_usable(t, updates)
        return RangeStep(t, updates, True)

    def _track_usable(self, t: float, updates: tuple[RangeUpdate, ...]) -> None:
        """The failsafe's bookkeeping after a set at t (module docstring)."""
        if self._lost:
            return  # released only at a validated fix (on_fix)
        if any(u.accepted for u in updates):
            self._last_usable, self._real_since_usable = t, False
            return
        self._real_since_usable |= bool(updates)
        if self._last_usable is None:
            self._last_usable = t
        timeout = self.cfg.weight_timeout if self._real_since_usable else self.cfg.position_timeout
        if timeout and t - self._last_usable > timeout:
            self._lost = True
            self.losses += 1
            log.warning("position lost at t = %.2f s: no usable UWB information for %.2f s (%s)", t,
                        t - self._last_usable, "ranges weighted out" if self._real_since_usable else "no ranges")

    def on_fix(self, t: float, position: Sequence[float], n_used: int) -> bool:
        """A UWB fix at t (s), position m ENU: starts or re-starts the filter there when it is real and
        check_fix accepts it (module docstring). Returns whether it did."""
        f = self._filter
        if f is None or n_used <= 0 or (self._running and not (f.wants_fix or self._lost)):
            return False
        d = self.params.dim
        since = t - FIX_WINDOW * self.period
        recent = [(a, r) for a, (ts, r) in self._latest.items() if since <= ts <= t + 1e-9]
        p = np.asarray(position[:d], dtype=float)
        if len(recent) >= d + 1:
            ids = [a for a, _ in recent]
            check = f.check_fix(p, ids, np.array([r for _, r in recent]), np.array([self._positions[a] for a in ids]))
        else:  # TDoA mode: the recent differences
            pairs = [(i, j, dz) for (i, j), (ts, dz) in self._latest_tdoa.items() if since <= ts <= t + 1e-9]
            if len(pairs) < d + 1:
                return False
            check = f.check_tdoa_fix(p, [i for i, _, _ in pairs], [j for _, j, _ in pairs],
                                     np.array([dz for _, _, dz in pairs]),
                                     np.array([self._positions[i] for i, _, _ in pairs]),
                                     np.array([self._positions[j] for _, j, _ in pairs]))
        if not check.ok:
            return False
        # The fix's own spread: the range noise, a factor for the geometry (GDOP of a room's anchors ~ 1-2).
        f.reinitialise(np.asarray(position[:d], dtype=float), np.eye(d) * (2.0 * self.params.range_std) ** 2)
        if self._running:
            self.relocks += 1
        self._running = True
        self._t = t if self._t is None else max(self._t, t)
        if self._lost:
            log.warning("position re-acquired at a validated fix at t = %.2f s", t)
        self._last_usable, self._real_since_usable, self._lost = t, False, False
        return True

    def estimate(self, attitude: np.ndarray, rates: np.ndarray,
                 ahead_to: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(state (10,), covariance (10, 10)) in common.model's order: x, x_dot, y, y_dot from the filter
        (position m, velocity m/s ENU, their covariance), phi, theta, psi and their rates from the IMU
        (rad, rad/s) with variance r_attitude. With `ahead_to` (s) later than the last range, the belief
        predicted there under the hover model's inputs, the filter itself unchanged (ranges that come
        late are still fused at their own stamps). Only while running."""
        f = self._filter
        if f is None or not self._running:
            raise ConfigError("the range estimator has not started (no validated fix yet)")
        if ahead_to is not None and self._t is not None and ahead_to > self._t:
            saved = f.snapshot()  # what predicting changes; a deep copy of the filter cost ten times more
            try:
                self._advance(f, self._t, ahead_to)
                motion = f.motion(self._filter_index)
            finally:
                f.restore(saved)
        else:
            motion = f.motion(self._filter_index)
        x = np.zeros(N_STATE)
        P = np.zeros((N_STATE, N_STATE))
        x[_ANGLES] = attitude[:3]
        x[_RATES] = rates[:3]
        P.reshape(-1)[_ATTITUDE_DIAGONAL] = self.cfg.r_attitude
        idx = self._state_index  # x, y, x_dot, y_dot; the filter's order is [p (d), v (d)]
        x[idx], P[idx[:, None], idx] = motion
        return x, P

    def health(self) -> tuple[AnchorHealth, ...]:
        return () if self._filter is None else self._filter.health()
