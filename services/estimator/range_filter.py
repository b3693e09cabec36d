"""A tightly coupled, robust range-domain filter: each two-way range is fused on its own, at its own
stamp, with a per-anchor range bias in the state. The paper's filters (filters.py) fuse the
multilaterated fix; this one sees which anchor disagrees.

State (SI, world ENU), dim = 2 or 3:
    x = [p (dim, m), v (dim, m/s), b_1 .. b_n (m)]
with p the tag position (in 2D: x, y with the tag's altitude known, as the "2.5d" fix), v its velocity,
and b_i the range bias of anchor i (excess path: positive when the line of sight is blocked).

Motion model ("generic": constant velocity, no inputs), continuous white acceleration of density
q = accel_noise (m/s^2/sqrt(Hz)) on each axis; over dt (s), per axis:
    F = [[1, dt], [0, 1]],   Q = q^2 [[dt^3/3, dt^2/2], [dt^2/2, dt]],
exact for any dt, so predict(a) then predict(b) equals predict(a + b). Biases are random walks of
density s_b = bias_walk (m/sqrt(s)): Var(b(t + dt) - b(t)) = s_b^2 dt, from a prior N(0, bias_prior_std^2).
Defaults 0.02 m and 0.001 m/sqrt(s) say a line-of-sight link of a calibrated system is nearly unbiased:
near hover the biases and the position are not separable (the geometry hardly changes), and a loose
prior lets range noise leak into the position through them (measured, 2D, the default room's six
anchors, a 0.2 m circle in 30 s, one range per slot at 10 Hz per anchor, 5 seeds, RMSE after 10 s:
0.024 m with 0.02 m, 0.027 m with 0.05 m, 0.036 m with 0.1 m, 0.053 m with 0.3 m). An NLOS excess is taken up by the
inflation rule below, not by the prior. Uncalibrated hardware (antenna delays, 0.1 to 0.3 m per link)
wants bias_prior_std 0.1 to 0.3 m; the recording test does so (tests/unit/test_range_filter_real_data.py).

Measurement of anchor i at a_i (m):  z = h_i(x) + n,  h_i(x) = ||p - a_i|| + b_i,  n ~ N(0, R), R = range_std^2,
    H_i = [(p - a_i)^T / ||p - a_i||, 0 (velocity), e_i^T (1 at b_i)]
(in 2D the distance includes the known vertical offset, and H keeps the horizontal components).

Robust update (one range):
    e_j = z - h_i(x_j) - H_j (x_pred - x_j)       innovation linearised at the iterate x_j (x_0 = x_pred)
    S_j = H_j P_pred H_j^T + R                     its variance: whitened e_j / sqrt(S_j), not e_j / sqrt(R)
    w_j = G_sigma(e_j / sqrt(S_j)) = exp(-e_j^2 / (2 sigma^2 S_j))     correntropy (Gaussian kernel) weight
    K_j = P_pred H_j^T / (H_j P_pred H_j^T + R / w_j),   x_{j+1} = x_pred + K_j e_j
for j = 0 .. irls_iterations - 1: iteratively reweighted least squares with relinearisation (an
iterated EKF whose weight is re-evaluated at each iterate), stopped once a step's second-order range
term |dp|^2 / (2 ||p - a_i||) is below range_std / 10 (in ordinary tracking after one pass: a
relinearisation there gains nothing and, at an estimate that jitters, adds spurious information along
the unobservable bias-position directions). Its fixed point minimises
    (x - x_pred)^T P_pred^-1 (x - x_pred) + w (z - h_i(x))^2 / R
with the final weight w; the covariance is the Joseph form with the noise the gain assumed:
    P = (I - K H) P_pred (I - K H)^T + K (R / w) K^T.
In code: a measurement row model gives h, its Jacobian row H and the radius of its second-order term
(`_range_row` for a range), and one robust update (`RangeFilter._robust_update`) runs the IRLS above
on any such row; the Joseph form is evaluated by its rank-1 terms, P - K (P H)^T - (P H) K^T +
(H P H^T + R / w) K K^T (H P H^T is a scalar), which is the same covariance without n x n products.
Kernel on S, not R: S carries the state's own uncertainty, so after an outage or an inflation (S large)
the same miss gets a large weight and the filter re-acquires instead of locking out. With weight 1
(kernel_efficiency = 1) and one iteration this is the plain EKF update.

Per-anchor noise (adaptive_noise): an NLOS excess varies from range to range (a spread of 0.3 m
against 0.05 m of LOS noise), which a bias state cannot follow; the kernel then still gives a fair
weight to ranges 0.1 to 0.2 m off. So each anchor's R is re-estimated from its last nlos_window prior
innovations e_0: with spread^2 = (1.4826 MAD(e_0))^2 (robust, centred on the median, which the bias
takes), R_i = spread^2 - median(H P_pred H^T) when spread^2 exceeds 4 times the predicted
median(H P_pred H^T) + R, else R. A 20-sample MAD of Gaussian innovations passes that ratio with
probability 1.8e-4 (Monte Carlo), so in line of sight an anchor's R (and its "noise" flag) is adapted
for a range now and then, about once a minute among 6 anchors at 10 Hz. The innovations of a lost
filter are not recorded (they measure the filter's error).
Measured as above, with bias 0.6 m + N(0, 0.3 m) on anchor 2 (and 0) from t = 10 s: horizontal RMSE
0.028 m with one such anchor and 0.032 m with two, as with those anchors' ranges left out (0.028,
0.032 m); 0.031 and 0.041 m without adaptive_noise; 0.024 m in LOS.

Hard gate: before weighting, a range whose whitened innovation e_0^2 / S_0 exceeds the chi-square
(1 dof) quantile of false-rejection probability gate_prob is rejected outright (weight 0). A range is
counted as rejected when gated or when its weight is below reject_weight.

Kernel size rule: sigma (in whitened units) is the tuning constant of the Welsch / correntropy
M-estimator whose asymptotic efficiency at the Gaussian is kernel_efficiency. For psi(r) = r G_sigma(r)
and r ~ N(0, 1): E psi' = (1 + 1/sigma^2)^(-3/2), E psi^2 = (1 + 2/sigma^2)^(-3/2), efficiency
(E psi')^2 / E psi^2 = (1 + 2/sigma^2)^(3/2) / (1 + 1/sigma^2)^3. The default 95 % gives
sigma = 2.110, i.e. c = sqrt(2) sigma = 2.985 in Holland and Welsch's form exp(-(r/c)^2): a
line-of-sight range loses 5 % of its information, a range 4.5 sqrt(S) off gets weight < 0.1, and the
gate (default 3.9 sqrt(S)) takes what is further. Because the innovation is whitened by S, one sigma
serves every geometry, outage and rate: nothing else is hand-set.

No lock-out (covariance inflation, never a silent freeze):
- isolated disagreement: when one anchor's ranges have been rejected bias_inflate_after times in a row
  while no more than max_nlos_anchors anchors are rejecting, and the rejected ranges average no more
  than max_short_bias short of the geometric distance ||p - a_i|| (mean e + b_i > -max_short_bias: an
  excess path, a calibration residue of either sign, or a bias estimate that took up an outlier of a
  heavy-tailed excess and now reads too high), that anchor's
  bias variance grows by max(bias_prior_std^2, mean e^2), unless the filter was lost or its position
  std above reacquire_std within the last settle_time (its misses would then be its own error):
  the next range of that anchor is absorbed by its bias state, not by the position. An anchor whose R
  is adapted (above) and whose last nlos_window innovations have a mean above 3 sqrt(R_i / nlos_window)
  (it reads long on average) gets the same inflation, and its innovation window starts again;
- general disagreement: when more than max_nlos_anchors anchors (at most n - dim - 1, the number a fix
  can outvote) are rejecting, or an anchor's rejected ranges read more than max_short_bias short of
  the geometric distance bias_inflate_after times in a row (an excess path cannot shorten a range, a
  calibration residue is small: the state is wrong, e.g. in a mirror minimum of the geometry after an
  outage), after every motion_inflate_after such updates the position-velocity block
  of P is scaled by motion_inflation^k at the k-th time (correlations kept), capped at
  max_position_std. The filter is then `lost`; the shell may re-initialise it with `reinitialise` at
  a least-squares fix of the recent ranges that `validate_fix` accepts (never otherwise).

Per-anchor health (AnchorHealth): last and windowed mean weight, estimated bias and its std, the
range noise used, and an NLOS flag, raised by any of: b_i - 2 std(b_i) > nlos_bias_threshold (an
excess path significantly above what a line-of-sight link shows); the mean weight over the anchor's
last nlos_window updates below nlos_weight_threshold (once half the window is filled); its R adapted.

Known weak spots (measured, 2D and 3D, the setting of the adaptive-noise numbers above): a constant
offset on one anchor too small for the gate (+0.1 m, -0.2 m) is not isolated and pulls the position
(horizontal RMSE 0.05 and 0.085 m against 0.024 m); from +0.2 m (2D) or +0.3 m (3D) up, and at -0.5 m,
it is absorbed. After an outage of minutes the filter alone re-acquires in seconds (3D, 300 s: 1.8
to 5.7 s, 3 seeds; a validated fix at once), but once its error passes the 20 m cap of its position
std (an outage of tens of minutes) it cannot: `wants_fix` is up, and a validated fix restores it.

TDoA (update_tdoa; uwb.mode "tdoa", services/uwb/tdoa.py): a time difference of arrival between anchors
i and j measures z = h_ij(x) + n with
    h_ij(x) = ||p - a_j|| - ||p - a_i|| + (b_j - b_i),   H_ij = [(u_j - u_i)^T, 0, +1 at b_j, -1 at b_i],
R_ij = R_i + R_j - range_std^2 (each reception carries half of a difference's range_std^2; an adapted
anchor adds its excess). It goes through the same robust update (kernel on S, IRLS, gate; the stop
rule's radius is the nearer anchor's distance). The bookkeeping puts the innovation on both anchors,
signed as each one's range reads it (+e for j, -e for i). A rejection counts against an anchor only
when it reads long (an excess path only adds: the one reading short is the partner of the culprit),
and an anchor counts as rejecting after 2 such rejections in a row: with consecutive pairs an NLOS
anchor spoils both of its differences of a cycle, reading long in both, its neighbours one each,
reading short; so with anchors 0 and 2 NLOS, anchor 1, both of whose differences are spoiled, is not
blamed (measured, stack, seeds 0-1: RMSE after the occlusion 0.48 m before this rule, which took 0, 1
and 2 for a general disagreement and inflated the motion, 0.032 to 0.035 m with it). A bias is
re-opened only for the more suspect anchor of a pair (longer streak), and not by the noisy-reads-long
rule, whose window of a
neighbour holds half the NLOS anchor's excess (measured, stack, one anchor occluded, seeds 0-2: with
that rule the neighbours' biases were re-opened too and the RMSE after the occlusion was 0.031 m mean,
0.04 m worst; without it 0.021 m and 0.022 m, as two-way ranging's 0.022 m and 0.023 m). A bias common to every anchor
cancels from every difference: only their differences are observed, and the priors hold the rest.
With a lost degree of freedom (the time of transmission), the anchors that can be outvoted are
n - dim - 2. Weak spot: an anchor reading persistently short (a calibration error) is never blamed in
TDoA, so its bias is not re-opened and its differences stay weighted down (robust, but unused).

The generic constant-velocity model is here; `predict` also takes a known acceleration, which is how
the stack's shell (range_core.py) runs the paper's translation model with the IMU attitude as input
(eq. 4 at held altitude). The inner-loop model with the applied command (eq. 6) is not used: the
IMU's attitude at 100 Hz is fresher than a prediction of it.

Pure: no I/O, no clock, no randomness. Inputs are validated at the edge (NaN, shape, unknown anchor ->
ConfigError naming what); outputs are frozen dataclasses holding read-only arrays.
"""

from __future__ import annotations

import math
import numbers
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.stats

from uwbquad.common.constraints import (
    COUNT,
    FALSE_ALARM,
    KERNEL_EFFICIENCY,
    NON_NEGATIVE,
    POSITIVE,
    PROBABILITY,
    Constraint,
)
from uwbquad.common.errors import ConfigError
from uwbquad.common.vocabulary import FixVerdict, Inflation, NlosCause

_FLOAT64 = np.dtype(np.float64)  # the native float64 dtype (other float64 dtypes take the checked path)
_WEIGHT_FLOOR = 1e-12  # R / w stays finite; below reject_weight anyway
# A TDoA anchor counts as rejecting after 2 rejections in a row: its two differences of a cycle (as j,
# then as i); a neighbour of an NLOS anchor has one rejected difference and one accepted per cycle.
_TDOA_STREAK = 2


def welsch_efficiency(sigma: float) -> float:
    """Asymptotic efficiency at the standard Gaussian of the correntropy (Welsch) M-estimator of
    location with kernel size sigma (in units of the noise std); 1 for sigma = inf."""
    if sigma == math.inf:
        return 1.0
    a = 1.0 / (sigma * sigma)
    return float((1.0 + 2.0 * a) ** 1.5 / (1.0 + a) ** 3)


def kernel_size_for_efficiency(efficiency: float) -> float:
    """The kernel size sigma (whitened units) with welsch_efficiency(sigma) = efficiency, in (0, 1];
    inf for 1 (every weight 1). Bisection on log sigma: the efficiency increases with sigma."""
    if not (0.0 < efficiency <= 1.0):
        raise ConfigError(f"kernel_efficiency must be in (0, 1], got {efficiency!r}")
    if efficiency == 1.0:
        return math.inf
    lo, hi = 1e-3, 1e6
    for _ in range(200):
        mid = math.sqrt(lo * hi)
        if welsch_efficiency(mid) < efficiency:
            lo = mid
        else:
            hi = mid
    return math.sqrt(lo * hi)


# The filter's own rules on numbers (the shared ones are in common/constraints.py).
_AT_LEAST_ONE = Constraint("count of one or more", ge=1, integer=True)
_GROWTH = Constraint("inflation factor", gt=1.0)


@dataclass(frozen=True)
class RangeFilterParams:
    """Tuning of RangeFilter (module docstring for the equations). Units: m, s, ENU."""

    dim: int = 2                        # 2 (x, y at a known altitude) or 3 (x, y, z)
    altitude: float = 1.0               # m, the tag's z in 2D (unused in 3D)
    accel_noise: float = 0.5            # m/s^2/sqrt(Hz), white acceleration density q
    range_std: float = 0.05             # m, line-of-sight range noise, R = range_std^2
    estimate_biases: bool = True        # False: biases held at 0 (no bias states; for comparison)
    adaptive_noise: bool = True         # per-anchor R from its innovation spread when that is excessive
    bias_prior_std: float = 0.02        # m, std of each anchor's bias before any range (calibrated LOS)
    bias_walk: float = 0.001            # m/sqrt(s), random-walk density of each bias
    velocity_prior_std: float = 1.0     # m/s, velocity std at start and at reinitialise
    kernel_efficiency: float = 0.95     # Gaussian efficiency that sets the kernel size (1: no kernel)
    gate_prob: float = 1e-4             # false-rejection probability of the hard gate (0: no gate)
    irls_iterations: int = 3            # reweighting iterations per range (>= 1)
    reject_weight: float = 0.1          # a weight below this counts as a rejection
    bias_inflate_after: int = 5         # consecutive rejections of one anchor before its bias inflates
    max_nlos_anchors: int = 2           # anchors that may disagree at once and still be called NLOS
    motion_inflate_after: int = 10      # updates with too many anchors rejecting before P inflates
    motion_inflation: float = 4.0       # factor on the position-velocity variances at each inflation
    max_position_std: float = 20.0      # m, cap on the inflated position std
    reacquire_std: float = 1.0          # m, a position std above this asks the shell for a fix
    max_short_bias: float = 1.0         # m, a persistent shortfall beyond this is a state error, not a bias
    settle_time: float = 2.0            # s after being lost or wide before a bias may be re-opened
    nlos_window: int = 20               # updates per anchor in the health window
    nlos_bias_threshold: float = 0.2    # m, bias - 2 std above this flags NLOS
    nlos_weight_threshold: float = 0.5  # windowed mean weight below this flags NLOS
    fix_false_alarm: float = 1e-3       # validate_fix: probability of refusing a good fix

    def __post_init__(self) -> None:
        if self.dim not in (2, 3):
            raise ConfigError(f"range_filter.dim must be 2 or 3, got {self.dim!r}")
        if not math.isfinite(self.altitude):
            raise ConfigError(f"range_filter.altitude must be finite, got {self.altitude!r}")
        for name in ("accel_noise", "range_std", "bias_prior_std", "velocity_prior_std", "max_position_std",
                     "reacquire_std", "max_short_bias", "settle_time", "nlos_bias_threshold"):
            POSITIVE.check(f"range_filter.{name}", getattr(self, name))
        NON_NEGATIVE.check("range_filter.bias_walk", self.bias_walk)
        KERNEL_EFFICIENCY.check("range_filter.kernel_efficiency", self.kernel_efficiency)
        for name in ("gate_prob", "fix_false_alarm"):
            FALSE_ALARM.check(f"range_filter.{name}", getattr(self, name))
        for name in ("reject_weight", "nlos_weight_threshold"):
            PROBABILITY.check(f"range_filter.{name}", getattr(self, name))
        if not isinstance(self.estimate_biases, bool):
            raise ConfigError(f"range_filter.estimate_biases must be true or false, got {self.estimate_biases!r}")
        for name in ("irls_iterations", "bias_inflate_after", "motion_inflate_after", "nlos_window"):
            _AT_LEAST_ONE.check(f"range_filter.{name}", getattr(self, name))
        COUNT.check("range_filter.max_nlos_anchors", self.max_nlos_anchors)
        _GROWTH.check("range_filter.motion_inflation", self.motion_inflation)

    @property
    def kernel_size(self) -> float:
        """sigma of the Gaussian kernel, in units of sqrt(S) (inf: every weight 1)."""
        return kernel_size_for_efficiency(self.kernel_efficiency)

    @property
    def gate(self) -> float:
        """Threshold on e^2 / S (chi-square, 1 dof); inf without a gate."""
        return math.inf if self.gate_prob == 0.0 else float(scipy.stats.chi2.isf(self.gate_prob, 1))


def _median(ordered: list[float]) -> float:
    """The median of a sorted, non-empty list, as statistics.median computes it (the mean of the two
    middle values for an even count)."""
    n = len(ordered)
    i = n // 2
    return ordered[i] if n % 2 == 1 else (ordered[i - 1] + ordered[i]) / 2


def _frozen(a: np.ndarray) -> np.ndarray:
    out = np.array(a, dtype=float)
    out.flags.writeable = False
    return out


@dataclass(frozen=True)
class RangeUpdate:
    """What one range (or TDoA difference) did. innovation m (z - h(x_pred)); whitened = innovation /
    sqrt(S); weight in [0, 1] (0 when gated); accepted: not gated and weight >= reject_weight;
    inflated: what this update inflated; a TDoA update names anchor j in anchor_id and i in other_anchor."""

    anchor_id: int
    innovation: float
    innovation_std: float
    whitened: float
    weight: float
    gated: bool
    accepted: bool
    iterations: int
    inflated: Inflation
    other_anchor: int | None = None  # a TDoA update: anchor i of d_j - d_i (anchor_id is j)


@dataclass(frozen=True)
class RangeEstimate:
    """The belief: position m and velocity m/s (dim,), their covariance (2 dim, 2 dim) in that order,
    bias m and its std per anchor (in anchor_ids order), and whether the filter is lost (inflating)."""

    position: np.ndarray
    velocity: np.ndarray
    covariance: np.ndarray
    anchor_ids: tuple[int, ...]
    biases: np.ndarray
    bias_std: np.ndarray
    lost: bool


@dataclass(frozen=True)
class AnchorHealth:
    """One anchor: last weight, mean weight over its window (nan before any range), bias m and its
    std, NLOS flag and its causes (empty when not flagged), ranges fused, rejection
    streak, and the range noise std (m) its last range was fused with (range_std unless adapted)."""

    anchor_id: int
    weight: float
    mean_weight: float
    bias: float
    bias_std: float
    nlos: bool
    nlos_causes: tuple[NlosCause, ...]
    n_updates: int
    rejection_streak: int
    noise_std: float


@dataclass(frozen=True)
class FixCheck:
    """Verdict of validate_fix: ok, reason, chi-square of the
    whitened residuals, its threshold, ranges used, RMS residual m."""

    ok: bool
    reason: FixVerdict
    chi2: float
    threshold: float
    n_used: int
    residual_rms: float


def _as_position(value: object, dim: int, name: str) -> np.ndarray:
    try:
        p = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be an array of {dim} numbers, got {value!r}") from None
    if p.shape != (dim,):
        raise ConfigError(f"{name} must have shape ({dim},), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ConfigError(f"{name} must be finite, got {p.tolist()}")
    return p


def _as_covariance(value: object, dim: int, name: str) -> np.ndarray:
    try:
        c = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be a ({dim}, {dim}) array of numbers") from None
    if c.shape != (dim, dim):
        raise ConfigError(f"{name} must have shape ({dim}, {dim}), got {c.shape}")
    if not np.all(np.isfinite(c)):
        raise ConfigError(f"{name} must be finite")
    if not np.allclose(c, c.T, rtol=1e-9, atol=1e-12):
        raise ConfigError(f"{name} must be symmetric")
    try:
        np.linalg.cholesky(c)
    except np.linalg.LinAlgError:
        raise ConfigError(f"{name} must be positive definite") from None
    return 0.5 * (c + c.T)


def _distance(p: np.ndarray, anchor: np.ndarray, dim: int, altitude: float) -> tuple[float, np.ndarray]:
    """(||p - a||, d||p - a|| / dp) with the known altitude in 2D; the gradient is 0 on the anchor."""
    diff = p - anchor if dim == 3 else np.array([p[0] - anchor[0], p[1] - anchor[1], altitude - anchor[2]])
    d = float(np.linalg.norm(diff))
    grad = diff[:dim] / d if d > 0.0 else np.zeros(dim)
    return d, grad


def _trusted_list(value: object, dim: int, name: str, which: object = "") -> list[float]:
    """_as_position as a list of floats, without its copy for a float64 array of the right shape; anything
    else goes through _as_position (its checks and its message, naming `name` and `which`: built only
    then, as this runs for every range)."""
    if type(value) is np.ndarray and value.dtype is _FLOAT64 and value.shape == (dim,):  # `is`: == costs more
        values: list[float] = value.tolist()
        if all(map(math.isfinite, values)):
            return values
    return _as_position(value, dim, f"{name} {which}".strip()).tolist()


# A measurement row model: (h(x), its Jacobian row H (len(x)), radius) at a state x, where radius (m)
# is the length whose |dp|^2 / (2 radius) bounds h's second-order term over a position step dp (the
# IRLS stop rule of the module docstring).
Row = tuple[float, np.ndarray, float]


def _range_row(state: np.ndarray, dim: int, bias_index: int, anchor: Sequence[float], altitude: float) -> Row:
    """h_i = ||p - a_i|| + b_i, H_i and the radius ||p - a_i|| (module docstring), by scalar math: the
    row touches the position and one bias only."""
    s = state.tolist()
    dx, dy = s[0] - anchor[0], s[1] - anchor[1]
    dz = (s[2] if dim == 3 else altitude) - anchor[2]
    dist = math.sqrt(dx * dx + dy * dy + dz * dz)
    H = np.zeros(len(s))
    if dist > 0.0:  # the gradient is 0 on the anchor
        H[0] = dx / dist
        H[1] = dy / dist
        if dim == 3:
            H[2] = dz / dist
    H[bias_index] = 1.0
    return dist + s[bias_index], H, dist


def range_measurement(state: np.ndarray, anchor_index: int, anchor_position: np.ndarray, dim: int,
                      altitude: float) -> tuple[float, np.ndarray]:
    """h_i(x) = ||p - a_i|| + b_i (m) and its Jacobian row H_i (len(state)) for the state
    [p (dim), v (dim), b (n)] and anchor `anchor_index` (position in the filter's anchor_ids) at
    `anchor_position` (3,) m; in 2D the tag is at z = altitude. Trusts its inputs (the filter validates)."""
    h, H, _ = _range_row(np.asarray(state, dtype=float), dim, 2 * dim + anchor_index,
                         np.asarray(anchor_position, dtype=float).tolist(), altitude)
    return h, H


def _tdoa_row(state: np.ndarray, dim: int, bias_i: int, bias_j: int, anchor_i: Sequence[float],
              anchor_j: Sequence[float], altitude: float) -> Row:
    """h_ij = ||p - a_j|| - ||p - a_i|| + b_j - b_i, H_ij and the radius min(||p - a_i||, ||p - a_j||)
    (module docstring, "TDoA"), by scalar math."""
    s = state.tolist()
    z = s[2] if dim == 3 else altitude
    H = np.zeros(len(s))
    dist = []
    for a, sign in ((anchor_j, 1.0), (anchor_i, -1.0)):
        dx, dy, dz = s[0] - a[0], s[1] - a[1], z - a[2]
        d = math.sqrt(dx * dx + dy * dy + dz * dz)
        if d > 0.0:  # the gradient is 0 on the anchor
            H[0] += sign * dx / d
            H[1] += sign * dy / d
            if dim == 3:
                H[2] += sign * dz / d
        dist.append(d)
    H[bias_j] = 1.0
    H[bias_i] = -1.0
    return dist[0] - dist[1] + s[bias_j] - s[bias_i], H, min(dist)


def tdoa_measurement(state: np.ndarray, index_i: int, index_j: int, anchor_i: np.ndarray, anchor_j: np.ndarray,
                     dim: int, altitude: float) -> tuple[float, np.ndarray]:
    """h_ij(x) = ||p - a_j|| - ||p - a_i|| + b_j - b_i (m) and its Jacobian row H_ij (len(state)) for the
    state [p (dim), v (dim), b (n)] and anchors i, j at positions `index_i`, `index_j` in the filter's
    anchor_ids, at anchor_i, anchor_j (3,) m; in 2D the tag is at z = altitude. Trusts its inputs."""
    h, H, _ = _tdoa_row(np.asarray(state, dtype=float), dim, 2 * dim + index_i, 2 * dim + index_j,
                        np.asarray(anchor_i, dtype=float).tolist(), np.asarray(anchor_j, dtype=float).tolist(),
                        altitude)
    return h, H


def validate_tdoa_fix(position: object, anchors_i: object, anchors_j: object, differences: object,
                      params: RangeFilterParams, bias_i: object | None = None, bias_j: object | None = None,
                      var_i: object | None = None, var_j: object | None = None) -> FixCheck:
    """validate_fix for a TDoA fix: the residuals z - (d_j - d_i) - (b_j - b_i) of the `differences`
    (m,) m to anchors at `anchors_i`, `anchors_j` (m, 3) m, each whitened by sqrt(range_std^2 + Var b_i
    + Var b_j) (a difference's noise has the two-way std, services/uwb/tdoa.py), must pass a chi-square
    test with m - dim degrees of freedom at params.fix_false_alarm. NaN differences are left out; at
    least dim + 1 are needed."""
    dim = params.dim
    p = _as_position(position, dim, "fix position")
    ai, aj = np.array(anchors_i, dtype=float), np.array(anchors_j, dtype=float)
    z = np.array(differences, dtype=float)
    m = len(z)
    if z.shape != (m,) or ai.shape != (m, 3) or aj.shape != (m, 3):
        raise ConfigError(f"differences (m,) and anchor positions (m, 3) must agree, got {z.shape}, {ai.shape} "
                          f"and {aj.shape}")
    if not (np.all(np.isfinite(ai)) and np.all(np.isfinite(aj))):
        raise ConfigError("anchor positions must be finite")
    b = [np.zeros(m) if v is None else np.array(v, dtype=float) for v in (bias_i, bias_j, var_i, var_j)]
    if any(x.shape != (m,) or not np.all(np.isfinite(x)) for x in b):
        raise ConfigError(f"biases and their variances must be finite arrays of shape ({m},)")
    use = np.isfinite(z)
    n = int(use.sum())
    if n < dim + 1:
        return FixCheck(False, FixVerdict.TOO_FEW_RANGES, math.nan, math.nan, n, math.nan)
    alt = params.altitude
    res = np.array([z[k] - (_distance(p, aj[k], dim, alt)[0] - _distance(p, ai[k], dim, alt)[0]) - (b[1][k] - b[0][k])
                    for k in np.nonzero(use)[0]])
    chi2 = float(np.sum(res**2 / (params.range_std**2 + b[2][use] + b[3][use])))
    threshold = float(scipy.stats.chi2.isf(params.fix_false_alarm, n - dim)) if params.fix_false_alarm > 0 else math.inf
    ok = chi2 <= threshold
    return FixCheck(ok, FixVerdict.OK if ok else FixVerdict.INCONSISTENT, chi2, threshold, n,
                    float(np.sqrt(np.mean(res**2))))


def validate_fix(position: object, anchor_positions: object, ranges: object, params: RangeFilterParams,
                 biases: object | None = None, bias_var: object | None = None) -> FixCheck:
    """Whether a least-squares fix `position` (dim,) m is consistent with the `ranges` (m,) m it came
    from, to anchors at `anchor_positions` (m, 3) m: the residuals z_i - ||p - a_i|| - b_i, each
    whitened by sqrt(range_std^2 + Var b_i) (biases and their variances default to 0), must pass a
    chi-square test with m - dim degrees of freedom at false-alarm probability params.fix_false_alarm.
    NaN ranges are left out; at least dim + 1 ranges (one redundant) are needed."""
    dim = params.dim
    p = _as_position(position, dim, "fix position")
    a = np.array(anchor_positions, dtype=float)
    z = np.array(ranges, dtype=float)
    m = len(z)
    if z.shape != (m,) or a.shape != (m, 3):
        raise ConfigError(f"ranges (m,) and anchor_positions (m, 3) must agree, got {z.shape} and {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ConfigError("anchor_positions must be finite")
    b = np.zeros(m) if biases is None else np.array(biases, dtype=float)
    bv = np.zeros(m) if bias_var is None else np.array(bias_var, dtype=float)
    if b.shape != (m,) or bv.shape != (m,) or not (np.all(np.isfinite(b)) and np.all(np.isfinite(bv))):
        raise ConfigError(f"biases and bias_var must be finite arrays of shape ({m},)")
    use = np.isfinite(z)
    n = int(use.sum())
    if n < dim + 1:
        return FixCheck(False, FixVerdict.TOO_FEW_RANGES, math.nan, math.nan, n, math.nan)
    res = np.array([z[k] - _distance(p, a[k], dim, params.altitude)[0] - b[k] for k in np.nonzero(use)[0]])
    chi2 = float(np.sum(res**2 / (params.range_std**2 + bv[use])))
    threshold = float(scipy.stats.chi2.isf(params.fix_false_alarm, n - dim)) if params.fix_false_alarm > 0 else math.inf
    ok = chi2 <= threshold
    return FixCheck(ok, FixVerdict.OK if ok else FixVerdict.INCONSISTENT, chi2, threshold, n,
                    float(np.sqrt(np.mean(res**2))))


class _AnchorTrack:
    """Mutable bookkeeping of one anchor (private): windows of weights and prior innovations, the
    rejection streak, the noise used."""

    __slots__ = ("innovations", "last_weight", "n_updates", "noise", "predicted", "rejecting", "streak",
                 "streak_sum", "weights")

    def __init__(self, window: int) -> None:
        self.weights: deque[float] = deque(maxlen=window)
        self.innovations: deque[float] = deque(maxlen=window)  # e_0, m
        self.predicted: deque[float] = deque(maxlen=window)    # H P_pred H^T, m^2
        self.last_weight = math.nan
        self.noise = math.nan  # R used for the last range, m^2
        self.n_updates = 0
        self.rejecting = False
        self.streak = 0
        self.streak_sum = 0.0  # sum of the rejected innovations in the streak, m


class RangeFilter:
    """Robust range-domain EKF over `anchor_ids` (module docstring). Holds its belief; call
    predict(dt) to each range's stamp, then update_range. Positions m ENU, velocities m/s."""

    def __init__(self, anchor_ids: Sequence[int], params: RangeFilterParams, position: object,
                 position_cov: object) -> None:
        ids = tuple(int(i) for i in anchor_ids)
        if len(ids) == 0:
            raise ConfigError("anchor_ids must list at least one anchor")
        if len(set(ids)) != len(ids):
            raise ConfigError(f"anchor_ids has duplicates: {list(ids)}")
        self.params = params
        self.anchor_ids = ids
        self._index = {a: k for k, a in enumerate(ids)}
        d = params.dim
        self._d = d
        self._n = 2 * d + len(ids)
        self._R = params.range_std**2
        self._sigma2 = params.kernel_size**2
        self._gate = params.gate
        self._stop = 0.1 * params.range_std  # m, IRLS stop rule on the second-order range term
        self._q2 = params.accel_noise**2
        self._bias_walk2 = params.bias_walk**2
        # Flat indices of Q's nonzero entries: p-p, p-v, v-p, v-v diagonals, then the bias diagonal.
        n, i = self._n, np.arange(d)
        self._n_bias_walk = len(ids) if params.estimate_biases else 0
        self._q_index = np.concatenate([i * (n + 1), i * n + i + d, (i + d) * n + i, (i + d) * (n + 1),
                                        np.arange(2 * d, 2 * d + self._n_bias_walk) * (n + 1)])
        self._pos_diag = tuple(k * (n + 1) for k in range(d))  # flat indices of the position variances
        self._cap2 = params.max_position_std**2
        self._reacquire2 = params.reacquire_std**2
        self._x = np.zeros(self._n)
        self._P = np.zeros((self._n, self._n))
        if params.estimate_biases:
            self._P[2 * d:, 2 * d:] = np.eye(len(ids)) * params.bias_prior_std**2
        self._tracks = {a: _AnchorTrack(params.nlos_window) for a in ids}
        self._motion_count = 0
        self._inflations = 0
        self._elapsed = 0.0    # s, sum of the predicted dt (the filter's own time, no clock)
        self._unsettled = 0.0  # s, last _elapsed at which the filter was lost or its position wide
        self.reinitialise(position, position_cov)

    # ---- belief -------------------------------------------------------------------------------
    def reinitialise(self, position: object, cov: object) -> None:
        """Restart the motion at `position` (dim,) m with covariance `cov` (dim, dim) m^2, velocity 0
        with velocity_prior_std; the biases and their covariance are kept, decorrelated from the motion."""
        d = self._d
        p = _as_position(position, d, "position")
        c = _as_covariance(cov, d, "position covariance")
        self._x[:d] = p
        self._x[d:2 * d] = 0.0
        self._P[:2 * d, :] = 0.0
        self._P[:, :2 * d] = 0.0
        self._P[:d, :d] = c
        self._P[d:2 * d, d:2 * d] = np.eye(d) * self.params.velocity_prior_std**2
        self._motion_count = 0
        self._inflations = 0
        self._unsettled = self._elapsed
        for tr in self._tracks.values():
            tr.rejecting = False
            tr.streak = 0
            tr.streak_sum = 0.0
            tr.innovations.clear()
            tr.predicted.clear()

    @property
    def state(self) -> np.ndarray:
        """A copy of the full state [p, v, b] (read-only)."""
        return _frozen(self._x)

    @property
    def covariance(self) -> np.ndarray:
        """A copy of the full covariance (read-only)."""
        return _frozen(self._P)

    @property
    def lost(self) -> bool:
        """Too many anchors (or one reading short) have been rejecting for motion_inflate_after
        updates or more: the filter is inflating its covariance to re-acquire."""
        return self._motion_count >= self.params.motion_inflate_after

    @property
    def wants_fix(self) -> bool:
        """Lost, or the position std is above reacquire_std (after a long outage): the shell should
        try a least-squares fix of the recent ranges, and `reinitialise` at it if `check_fix` accepts
        it. Sequential single ranges from a belief metres wide can settle in a mirror minimum."""
        pos_var = self._position_var()
        return self.lost or pos_var > self.params.reacquire_std**2

    def estimate(self) -> RangeEstimate:
        d = self._d
        bvar = np.clip(np.diag(self._P)[2 * d:], 0.0, None)
        return RangeEstimate(_frozen(self._x[:d]), _frozen(self._x[d:2 * d]), _frozen(self._P[:2 * d, :2 * d]),
                             self.anchor_ids, _frozen(self._x[2 * d:]), _frozen(np.sqrt(bvar)), self.lost)

    def motion(self, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The entries `index` (integers below 2 dim) of [p, v] and their covariance block, as copies: the
        part of estimate() a consumer of the motion alone reads, without estimate()'s other copies."""
        return self._x[index], self._P[index[:, None], index]

    def snapshot(self) -> tuple[np.ndarray, np.ndarray, float, float]:
        """What predict() changes (state, covariance, elapsed and unsettled time), for `restore`: a
        consumer may predict ahead of the ranges and come back."""
        return self._x.copy(), self._P.copy(), self._elapsed, self._unsettled

    def restore(self, saved: tuple[np.ndarray, np.ndarray, float, float]) -> None:
        """Return, once, to a `snapshot` taken since the last update (the predictions since are undone)."""
        self._x, self._P, self._elapsed, self._unsettled = saved

    def estimate_ahead(self, dt: float) -> RangeEstimate:
        """The estimate predicted dt >= 0 s ahead, the belief unchanged: for a consumer that needs the
        state at its own time when the ranges arrive late (the filter runs at the ranges' stamps)."""
        saved = self.snapshot()
        try:
            self.predict(dt)
            return self.estimate()
        finally:
            self.restore(saved)

    def health(self) -> tuple[AnchorHealth, ...]:
        """Per-anchor health in anchor_ids order (NLOS rule in the module docstring)."""
        p = self.params
        out = []
        biases = self._x[2 * self._d:].tolist()
        variances = self._P.diagonal()[2 * self._d:].tolist()
        for k, a in enumerate(self.anchor_ids):
            tr = self._tracks[a]
            bias = biases[k]
            std = math.sqrt(max(variances[k], 0.0))
            mean_w = math.fsum(tr.weights) / len(tr.weights) if tr.weights else math.nan
            by_bias = bias - 2.0 * std > p.nlos_bias_threshold
            by_weight = 2 * len(tr.weights) >= p.nlos_window and mean_w < p.nlos_weight_threshold
            by_noise = tr.noise > self._R
            causes: tuple[NlosCause, ...] = ()
            if by_bias or by_weight or by_noise:
                causes = tuple(c for c, on in ((NlosCause.BIAS, by_bias), (NlosCause.WEIGHT, by_weight),
                                               (NlosCause.NOISE, by_noise)) if on)
            out.append(AnchorHealth(a, tr.last_weight, mean_w, bias, std, bool(causes), causes, tr.n_updates,
                                    tr.streak, math.sqrt(tr.noise) if tr.n_updates else math.nan))
        return tuple(out)

    def check_fix(self, position: object, anchor_ids: Sequence[int], ranges: object,
                  anchor_positions: object) -> FixCheck:
        """validate_fix with this filter's bias estimates and variances for `anchor_ids`."""
        idx = [self._anchor_index(a) for a in anchor_ids]
        d = self._d
        j = [2 * d + k for k in idx]
        return validate_fix(position, anchor_positions, ranges, self.params, self._x[j],
                            np.clip(np.diag(self._P)[j], 0.0, None))

    def check_tdoa_fix(self, position: object, anchor_i: Sequence[int], anchor_j: Sequence[int], differences: object,
                       positions_i: object, positions_j: object) -> FixCheck:
        """validate_tdoa_fix with this filter's bias estimates and variances for the pairs (anchor_i[k],
        anchor_j[k]) at positions_i, positions_j (m, 3) m."""
        d = self._d
        bi = [2 * d + self._anchor_index(a) for a in anchor_i]
        bj = [2 * d + self._anchor_index(a) for a in anchor_j]
        var = np.clip(np.diag(self._P), 0.0, None)
        return validate_tdoa_fix(position, positions_i, positions_j, differences, self.params, self._x[bi], self._x[bj],
                                 var[bi], var[bj])

    def _anchor_index(self, anchor_id: int) -> int:
        try:
            return self._index[int(anchor_id)]
        except (KeyError, TypeError, ValueError):
            raise ConfigError(
                f"unknown anchor {anchor_id!r}; this filter has anchors {list(self.anchor_ids)}") from None

    # ---- time update --------------------------------------------------------------------------
    def predict(self, dt: float, accel: object | None = None) -> None:
        """Propagate by dt >= 0 s: constant velocity with white acceleration, biases random walks; with
        `accel` (dim,) m/s^2 ENU, a known acceleration held over dt is added (p += v dt + a dt^2 / 2,
        v += a dt: the hover model's input, e.g. eq. 4's thrust tilt from the IMU attitude); the
        covariance is the same either way (the input is known)."""
        # A float needs only the range check (the common call, and the ABC check costs a microsecond).
        if ((type(dt) is not float and (isinstance(dt, bool) or not isinstance(dt, numbers.Real)))
                or not (0.0 <= dt < math.inf)):
            raise ConfigError(f"dt must be a finite number of seconds >= 0, got {dt!r}")
        dt = float(dt)
        if dt == 0.0:
            return
        d, x, P = self._d, self._x, self._P
        if not P.flags.c_contiguous:  # the strided views below need the flat P to be a view
            P = self._P = np.ascontiguousarray(P)
        # The motion in plain floats: the float operations of x[:d] += dt v; x[:d] += (dt^2 / 2) a;
        # v += dt a, in that order, without six array operations on two numbers each.
        s = x[:2 * d].tolist()
        if accel is None:
            x[:d] = [s[i] + dt * s[d + i] for i in range(d)]
        else:
            a = _trusted_list(accel, d, "acceleration")
            h = 0.5 * dt * dt
            x[:2 * d] = [s[i] + dt * s[d + i] + h * a[i] for i in range(d)] + [s[d + i] + dt * a[i] for i in range(d)]
        # P <- F P F^T with F = [[I, dt I], [0, I]] on the motion block, by rows then columns.
        P[:d, :] += dt * P[d:2 * d, :]
        P[:, :d] += dt * P[:, d:2 * d]
        # + Q, in one indexed add on the flat P (entries in _q_index's order).
        q2 = self._q2
        q_pv = q2 * dt**2 / 2.0
        P.reshape(-1)[self._q_index] += ([q2 * dt**3 / 3.0] * d + [q_pv] * (2 * d) + [q2 * dt] * d
                                         + [self._bias_walk2 * dt] * self._n_bias_walk)
        pos_var = self._position_var()
        if pos_var > self._cap2:  # below the cap _cap_motion(1.0) leaves P as it is
            self._cap_motion(1.0)
            pos_var = self._position_var()
        self._elapsed += dt
        if pos_var > self._reacquire2 or self.lost:  # _mark_unsettled
            self._unsettled = self._elapsed

    def _position_var(self) -> float:
        """The largest position variance, m^2."""
        return max(map(self._P.item, self._pos_diag))

    def _mark_unsettled(self) -> None:
        """Remember when the filter was last lost or wide (position std > reacquire_std): biases may
        not be re-opened until settle_time later, or they would take up a position error."""
        if self.lost or self._position_var() > self._reacquire2:
            self._unsettled = self._elapsed

    # ---- measurement update -------------------------------------------------------------------
    def update_range(self, anchor_id: int, range_m: float, anchor_position: object) -> RangeUpdate:
        """Fuse one range (m) to anchor `anchor_id` at `anchor_position` (3,) m ENU, robustly."""
        k = self._anchor_index(anchor_id)
        if ((type(range_m) is not float and (isinstance(range_m, bool) or not isinstance(range_m, numbers.Real)))
                or not (0.0 <= range_m < math.inf)):
            raise ConfigError(f"range of anchor {anchor_id} must be a finite number >= 0 m, got {range_m!r}")
        range_m = float(range_m)
        anchor = _trusted_list(anchor_position, 3, "position of anchor", anchor_id)
        d, altitude, jb = self._d, self.params.altitude, 2 * self._d + k
        R = self._noise(anchor_id)
        e0, s0, weight, gated, iterations = self._robust_update(
            range_m, R, lambda x: _range_row(x, d, jb, anchor, altitude))
        accepted = (not gated) and weight >= self.params.reject_weight
        tr = self._tracks[anchor_id]
        if not self.lost:  # a lost filter's innovations measure its own error, not the anchor's noise
            tr.innovations.append(e0)
            tr.predicted.append(s0 - R)
        inflated = self._bookkeep(anchor_id, weight, accepted, e0)
        return RangeUpdate(int(anchor_id), e0, math.sqrt(s0), e0 / math.sqrt(s0), weight, gated, accepted,
                           iterations, inflated)

    def update_tdoa(self, anchor_i: int, anchor_j: int, difference: float, position_i: object,
                    position_j: object) -> RangeUpdate:
        """Fuse one time difference of arrival d_j - d_i (m) between anchors `anchor_i` and `anchor_j` at
        `position_i`, `position_j` (3,) m ENU, robustly (module docstring, "TDoA")."""
        ki, kj = self._anchor_index(anchor_i), self._anchor_index(anchor_j)
        if ki == kj:
            raise ConfigError(f"a TDoA measurement needs two different anchors, got {anchor_i} twice")
        if ((type(difference) is not float and (isinstance(difference, bool)
                                                 or not isinstance(difference, numbers.Real)))
                or not math.isfinite(difference)):
            raise ConfigError(f"TDoA difference of anchors {anchor_j} - {anchor_i} must be a finite number of m, "
                              f"got {difference!r}")
        difference = float(difference)
        ai = _trusted_list(position_i, 3, "position of anchor", anchor_i)
        aj = _trusted_list(position_j, 3, "position of anchor", anchor_j)
        d, altitude = self._d, self.params.altitude
        bi, bj = 2 * d + ki, 2 * d + kj
        # Each reception's noise is the anchor's (range_std^2 unless adapted) halved; the two add.
        R = self._noise(anchor_i) + self._noise(anchor_j) - self._R
        e0, s0, weight, gated, iterations = self._robust_update(
            difference, R, lambda x: _tdoa_row(x, d, bi, bj, ai, aj, altitude))
        accepted = (not gated) and weight >= self.params.reject_weight
        # Per anchor, the innovation as that anchor's range reads it: + for j, - for i.
        signed = ((anchor_j, e0), (anchor_i, -e0))
        for a, e in signed:
            tr = self._tracks[a]
            if not self.lost:
                tr.innovations.append(e)
                tr.predicted.append(s0 - R)
            self._track(a, weight, accepted, e, _TDOA_STREAK, blame=e > 0.0)
        inflated = self._decide((anchor_j, anchor_i), 1)
        return RangeUpdate(int(anchor_j), e0, math.sqrt(s0), e0 / math.sqrt(s0), weight, gated, accepted,
                           iterations, inflated, int(anchor_i))

    def _robust_update(self, z: float, R: float, row: Callable[[np.ndarray], Row]) -> tuple[
            float, float, float, bool, int]:
        """The robust IRLS update of one scalar measurement z with noise variance R (m^2) and row model
        `row` (module docstring): updates the belief unless gated; returns (e_0, S_0, final weight (0
        when gated), gated, iterations)."""
        P, x_pred, d = self._P, self._x, self._d
        x_j = x_pred
        e0 = s0 = w = c = math.nan
        K = PH = x_pred  # set by the loop's first pass (irls_iterations >= 1)
        iterations = 0
        for it in range(self.params.irls_iterations):
            h, H, radius = row(x_j)
            e = z - h if it == 0 else z - h - float(H @ (x_pred - x_j))  # linearised at x_j
            PH = P @ H
            HPH = float(H @ PH)
            S = HPH + R                                                   # S = H P H^T + R
            if it == 0:
                e0, s0 = e, S
                if e * e / S > self._gate:
                    return e0, s0, 0.0, True, 0
            w = max(math.exp(-e * e / (2.0 * self._sigma2 * S)), _WEIGHT_FLOOR) if self._sigma2 < math.inf else 1.0
            c = HPH + R / w
            K = PH / c                                                    # K = P H^T (H P H^T + R/w)^-1
            Ke = K * e
            x_next = x_pred + Ke
            iterations = it + 1
            step = Ke if it == 0 else x_next - x_j  # x_j is x_pred at first
            dp = step[:d]
            # Relinearise only where it matters: the second-order term of h over the step,
            # |dp|^2 / (2 radius), against a tenth of the range noise (or a step of nothing).
            done = float(dp @ dp) / (2.0 * max(radius, 1e-9)) < self._stop or float(step @ step) < 1e-18
            x_j = x_next
            if done:
                break
        self._x = x_j
        # Joseph form with R / w, as rank-1 terms (H P H^T is a scalar):
        # (I - K H) P (I - K H)^T + K (R/w) K^T = P - K (P H)^T - (P H) K^T + (H P H^T + R/w) K K^T,
        # written as sym(P) + K v^T + v K^T with v = c K / 2 - P H (exactly symmetric).
        M = np.multiply.outer(K, (0.5 * c) * K - PH)
        M += 0.5 * P
        self._P = M + M.T
        return e0, s0, w, False, iterations

    def _noise(self, anchor_id: int) -> float:
        """R of this anchor's next range: range_std^2, or, when the robust spread of its last
        nlos_window innovations exceeds 4 times the variance the filter predicts (an NLOS excess that varies
        from range to range), that spread minus the predicted part (module docstring)."""
        p = self.params
        tr = self._tracks[anchor_id]
        tr.noise = self._R
        if not p.adaptive_noise or 2 * len(tr.innovations) < p.nlos_window:
            return tr.noise
        # statistics.median's arithmetic (_median) on 10 to 20 floats; np.median costs several times that
        centre = _median(sorted(tr.innovations))
        spread2 = (1.4826 * _median(sorted([abs(x - centre) for x in tr.innovations]))) ** 2
        hph = _median(sorted(tr.predicted))
        if spread2 > 4.0 * (hph + self._R):
            tr.noise = max(self._R, spread2 - hph)
        return tr.noise

    def _bookkeep(self, anchor_id: int, weight: float, accepted: bool, innovation: float) -> Inflation:
        self._track(anchor_id, weight, accepted, innovation, 1)
        return self._decide((anchor_id,), 0)

    def _track(self, anchor_id: int, weight: float, accepted: bool, innovation: float, min_streak: int,
               blame: bool = True) -> None:
        """Record one measurement of `anchor_id`: it is rejecting after min_streak rejections in a row;
        a rejection without `blame` (TDoA: the anchor reads short, so the excess is its partner's)
        neither counts nor ends the streak."""
        tr = self._tracks[anchor_id]
        tr.weights.append(weight)
        tr.last_weight = weight
        tr.n_updates += 1
        if accepted:
            tr.rejecting, tr.streak, tr.streak_sum = False, 0, 0.0
        elif blame:
            tr.streak += 1
            tr.streak_sum += innovation
            tr.rejecting = tr.streak >= min_streak

    def _decide(self, anchor_ids: tuple[int, ...], lost_dof: int) -> Inflation:
        """The inflation rules of the module docstring after a measurement of `anchor_ids` (a bias is
        re-opened for the first of them that qualifies); lost_dof: degrees of freedom a measurement of
        this kind leaves unobserved beyond a range's (TDoA: 1, the time of transmission)."""
        p = self.params
        after = p.bias_inflate_after
        seen = rejecting = 0
        short = False
        tracks = self._tracks.values()
        for t in tracks:
            seen += t.n_updates > 0
            rejecting += t.rejecting
            short = short or t.streak >= after
        if short:  # an anchor with a long streak: is it reading short (biases in anchor_ids order)?
            biases = self._x[2 * self._d:].tolist()
            # An anchor that keeps reading far short of its geometric distance (e + b: the innovation
            # with this anchor's bias estimate added back) is no bias (an excess path only adds, a
            # calibration residue is small): the state is wrong. Short of h alone but not of the
            # distance, the bias estimate itself is too high (it took up an outlier): re-open it.
            short = any(t.streak >= after and t.streak_sum + b * t.streak < -p.max_short_bias * t.streak
                        for t, b in zip(tracks, biases, strict=True))
        isolated = min(p.max_nlos_anchors, max(seen - self._d - 1 - lost_dof, 0))
        if rejecting <= isolated and not short:
            self._motion_count = 0
            self._inflations = 0
            if not p.estimate_biases or self._elapsed - self._unsettled < p.settle_time:
                return Inflation.NONE
            # A TDoA difference implicates two anchors: only the more suspect (longer rejection streak,
            # then larger noise) may have its bias re-opened; its neighbour's window holds half its excess.
            suspect = anchor_ids[0] if len(anchor_ids) == 1 else max(
                anchor_ids, key=lambda a: (self._tracks[a].streak, self._tracks[a].noise))
            for anchor_id in (suspect,):
                tr = self._tracks[anchor_id]
                j = 2 * self._d + self._index[anchor_id]
                if tr.streak >= p.bias_inflate_after:
                    mean_e = tr.streak_sum / tr.streak
                    self._P[j, j] += max(p.bias_prior_std**2, mean_e * mean_e)
                    tr.streak, tr.streak_sum = 0, 0.0
                    return Inflation.BIAS
                if not lost_dof and tr.noise > self._R and len(tr.innovations) == p.nlos_window:
                    mean_e = math.fsum(tr.innovations) / p.nlos_window
                    if mean_e > 3.0 * math.sqrt(tr.noise / p.nlos_window):  # a noisy anchor whose ranges read long
                        self._P[j, j] += max(p.bias_prior_std**2, mean_e * mean_e)
                        tr.innovations.clear()
                        tr.predicted.clear()
                        return Inflation.BIAS
            return Inflation.NONE
        self._motion_count += 1
        if self._motion_count % p.motion_inflate_after == 0:
            self._inflate_motion()
            self._mark_unsettled()
            return Inflation.MOTION
        return Inflation.NONE

    def _inflate_motion(self) -> None:
        """P <- D P D with D = sqrt(f) on the position-velocity entries (keeps P positive definite and
        its correlations), f = motion_inflation^k at the k-th inflation of one episode (the ranges
        that are still accepted shrink P again, so a fixed factor can stall in a false minimum),
        unless the position std would pass its cap."""
        self._inflations += 1
        for tr in self._tracks.values():
            tr.innovations.clear()
            tr.predicted.clear()
        try:
            factor = self.params.motion_inflation**self._inflations
        except OverflowError:  # a long episode: the cap below decides anyway
            factor = math.inf
        self._cap_motion(factor)

    def _cap_motion(self, factor: float) -> None:
        """Scale the position-velocity block of P by `factor`, or by what brings the largest position
        variance to max_position_std^2 where that is smaller (prediction over a long outage too)."""
        d = self._d
        pos_var = self._position_var()
        f = min(factor, self.params.max_position_std**2 / max(pos_var, 1e-300))
        if f == 1.0:
            return
        s = np.ones(self._n)
        s[:2 * d] = math.sqrt(f)
        self._P = self._P * np.outer(s, s)


@dataclass(frozen=True)
class RangeTrack:
    """filter_ranges' output, one row per epoch (after that epoch's ranges): position m (n, dim),
    velocity m/s (n, dim), bias and bias std m (n, anchors), weight (n, anchors; nan where no range),
    lost (n,); `updates` ranges fused and `rejected` of them."""

    position: np.ndarray
    velocity: np.ndarray
    bias: np.ndarray
    bias_std: np.ndarray
    weight: np.ndarray
    lost: np.ndarray
    updates: int
    rejected: int


def filter_ranges(stamps: object, ranges: object, anchor_positions: object, params: RangeFilterParams,
                  position: object, position_cov: object, anchor_ids: Sequence[int] | None = None) -> RangeTrack:
    """Run a RangeFilter over a recording: `stamps` (n,) s non-decreasing, `ranges` (n, m) m with NaN
    where an anchor gave no range, anchors at `anchor_positions` (m, 3) m (ids 0 .. m-1 unless given),
    started at `position` (dim,) m with covariance `position_cov` (dim, dim) m^2. The ranges of one
    epoch share its stamp and are fused in anchor order. No re-initialisation: what the filter does
    on its own."""
    t = np.array(stamps, dtype=float)
    z = np.array(ranges, dtype=float)
    a = np.array(anchor_positions, dtype=float)
    if t.ndim != 1 or z.ndim != 2 or z.shape[0] != t.shape[0]:
        raise ConfigError(f"stamps (n,) and ranges (n, m) must agree, got {t.shape} and {z.shape}")
    m = z.shape[1]
    if a.shape != (m, 3) or not np.all(np.isfinite(a)):
        raise ConfigError(f"anchor_positions must be a finite ({m}, 3) array, got shape {a.shape}")
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) < 0):
        raise ConfigError("stamps must be finite and non-decreasing")
    if np.any(z[np.isfinite(z)] < 0) or np.any(np.isinf(z)):
        raise ConfigError("ranges must be >= 0 m, or NaN where missing")
    ids = tuple(range(m)) if anchor_ids is None else tuple(anchor_ids)
    if len(ids) != m:
        raise ConfigError(f"anchor_ids must name {m} anchors, got {len(ids)}")
    f = RangeFilter(ids, params, position, position_cov)
    n, d = len(t), params.dim
    pos, vel = np.empty((n, d)), np.empty((n, d))
    bias, bstd, weight = np.empty((n, m)), np.empty((n, m)), np.full((n, m), np.nan)
    lost = np.zeros(n, dtype=bool)
    updates = rejected = 0
    t_prev = float(t[0]) if n else 0.0
    for k in range(n):
        f.predict(float(t[k]) - t_prev)
        t_prev = float(t[k])
        for i in np.nonzero(np.isfinite(z[k]))[0]:
            u = f.update_range(ids[i], float(z[k, i]), a[i])
            weight[k, i] = u.weight
            updates += 1
            rejected += not u.accepted
        est = f.estimate()
        pos[k], vel[k], bias[k], bstd[k], lost[k] = est.position, est.velocity, est.biases, est.bias_std, est.lost
    lost.flags.writeable = False
    return RangeTrack(_frozen(pos), _frozen(vel), _frozen(bias), _frozen(bstd), _frozen(weight), lost, updates,
                      rejected)
