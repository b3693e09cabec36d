"""The range estimator's pure core (estimator kind "range_mcc", issue 12): the RangeFilter of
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
- Fusion: `on_ranges` predicts to the set's stamp and fuses its valid ranges in order. A set stamped
  before the last one (reordered by a link) is fused without predicting back (its dt is taken as 0)
  and counted in `late_sets`.
- Motion model: the generic constant-velocity one of range_filter.py (2D at a known altitude, or 3D).
  The paper's hover model with the IMU attitude and the applied command is not yet a motion model of
  this filter; the attitude channels of the 10-state are the IMU's own (`estimate`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from uwbquad.common.config import EstimatorConfig
from uwbquad.common.errors import ConfigError
from uwbquad.common.model import N_STATE, PHI, PSI, THETA, X, Y
from uwbquad.services.estimator.range_filter import (
    AnchorHealth,
    RangeFilter,
    RangeFilterParams,
    RangeUpdate,
)

# The window (in estimator periods, 1/rate_hz) of ranges a fix is checked against: a round of the
# "all" schedule has the fix's own stamp, a cycle of the "slot" schedule spans one period before it.
FIX_WINDOW = 1.5
_RATE_INDICES = (PHI + 1, THETA + 1, PSI + 1)  # phi_dot, theta_dot, psi_dot follow their angles


def range_params(cfg: EstimatorConfig) -> RangeFilterParams:
    """The RangeFilter tuning that cfg selects (the rest are range_filter.py's documented defaults)."""
    return RangeFilterParams(dim=cfg.range_dim, altitude=cfg.range_altitude, accel_noise=cfg.range_accel_noise,
                             range_std=cfg.range_std, estimate_biases=cfg.range_estimate_biases,
                             kernel_efficiency=cfg.range_kernel_efficiency, gate_prob=cfg.range_gate_prob)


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
        self._running = False
        self._t: float | None = None
        self.relocks = 0
        self.late_sets = 0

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

    def reset(self) -> None:
        """Wait for a validated fix again; the anchors and the bias estimates are kept."""
        self._running = False
        self._t = None
        self._latest.clear()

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
        if f is None or not self._running:
            return RangeStep(t, (), False)
        assert self._t is not None
        if t < self._t:
            self.late_sets += 1
        else:
            f.predict(t - self._t)
            self._t = t
        updates = tuple(f.update_range(a, r, self._positions[a]) for a, r in known)
        return RangeStep(t, updates, True)

    def on_fix(self, t: float, position: Sequence[float], n_used: int) -> bool:
        """A UWB fix at t (s), position m ENU: starts or re-starts the filter there when it is real and
        check_fix accepts it (module docstring). Returns whether it did."""
        f = self._filter
        if f is None or n_used <= 0 or (self._running and not f.wants_fix):
            return False
        d = self.params.dim
        recent = [(a, r) for a, (ts, r) in self._latest.items()
                  if t - FIX_WINDOW * self.period <= ts <= t + 1e-9]
        if len(recent) < d + 1:
            return False
        ids = [a for a, _ in recent]
        check = f.check_fix(np.asarray(position[:d], dtype=float), ids, np.array([r for _, r in recent]),
                            np.array([self._positions[a] for a in ids]))
        if not check.ok:
            return False
        # The fix's own spread: the range noise, a factor for the geometry (GDOP of a room's anchors ~ 1-2).
        f.reinitialise(np.asarray(position[:d], dtype=float), np.eye(d) * (2.0 * self.params.range_std) ** 2)
        if self._running:
            self.relocks += 1
        self._running = True
        self._t = t if self._t is None else max(self._t, t)
        return True

    def estimate(self, attitude: np.ndarray, rates: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(state (10,), covariance (10, 10)) in common.model's order: x, x_dot, y, y_dot from the filter
        (position m, velocity m/s ENU, their covariance), phi, theta, psi and their rates from the IMU
        (rad, rad/s) with variance r_attitude. Only while running."""
        f = self._filter
        if f is None or not self._running:
            raise ConfigError("the range estimator has not started (no validated fix yet)")
        e = f.estimate()
        d = self.params.dim
        x = np.zeros(N_STATE)
        P = np.zeros((N_STATE, N_STATE))
        for k, i in enumerate((PHI, THETA, PSI)):
            x[i] = attitude[k]
            x[_RATE_INDICES[k]] = rates[k]
            P[i, i] = P[_RATE_INDICES[k], _RATE_INDICES[k]] = self.cfg.r_attitude
        idx = [X, Y, X + 1, Y + 1]  # x, y, x_dot, y_dot; the filter's order is [p (d), v (d)]
        src = [0, 1, d, d + 1]
        x[idx] = np.concatenate([e.position[:2], e.velocity[:2]])
        P[np.ix_(idx, idx)] = e.covariance[np.ix_(src, src)]
        return x, P

    def health(self) -> tuple[AnchorHealth, ...]:
        return () if self._filter is None else self._filter.health()
