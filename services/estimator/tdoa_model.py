"""The TDoA measurement of the range-domain filter (range_filter.py, `RangeFilter.update_tdoa`), and the
check of a TDoA fix against the differences it came from.

State (range_filter.py): x = [p (dim, m), v (dim, m/s), b_1 .. b_n (m)], b_a anchor a's range bias.
A time difference of arrival for the anchor pair (i, j) (services/uwb/tdoa.py) measures

    z = h_ij(x) + n,   h_ij(x) = ||p - a_j|| - ||p - a_i|| + (b_j - b_i),
    H_ij = [(u_j - u_i)^T (position), 0 (velocity), +1 at b_j, -1 at b_i],   u_a = (p - a_a) / ||p - a_a||

(in 2D the distances include the known vertical offset and H keeps the horizontal components). A bias
common to every anchor cancels: only the biases' differences are observable, which their prior fixes.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.stats

from uwbquad.common.errors import ConfigError
from uwbquad.common.vocabulary import FixVerdict
from uwbquad.services.estimator.range_filter import FixCheck, RangeFilterParams, _as_position, _distance


def tdoa_measurement(state: np.ndarray, index_i: int, index_j: int, anchor_i: np.ndarray, anchor_j: np.ndarray,
                     dim: int, altitude: float) -> tuple[float, np.ndarray]:
    """h_ij(x) (m) and its Jacobian row H_ij (len(state)) for the state [p (dim), v (dim), b (n)], anchors
    i and j at positions `index_i`, `index_j` in the filter's anchor_ids, at anchor_i, anchor_j (3,) m;
    in 2D the tag is at z = altitude. Trusts its inputs (the filter validates)."""
    d_i, g_i = _distance(state[:dim], anchor_i, dim, altitude)
    d_j, g_j = _distance(state[:dim], anchor_j, dim, altitude)
    bi, bj = 2 * dim + index_i, 2 * dim + index_j
    H = np.zeros(len(state))
    H[:dim] = g_j - g_i
    H[bj] = 1.0
    H[bi] = -1.0
    return d_j - d_i + float(state[bj]) - float(state[bi]), H


def validate_tdoa_fix(position: object, anchors_i: object, anchors_j: object, differences: object,
                      params: RangeFilterParams, bias_i: object | None = None, bias_j: object | None = None,
                      var_i: object | None = None, var_j: object | None = None) -> FixCheck:
    """Whether a TDoA fix `position` (dim,) m is consistent with the `differences` (m,) m d_j - d_i it
    came from, anchors at `anchors_i`, `anchors_j` (m, 3) m: the residuals z - (d_j - d_i) - (b_j - b_i),
    each whitened by sqrt(range_std^2 + Var b_i + Var b_j) (a difference's noise has the two-way std,
    services/uwb/tdoa.py), must pass a chi-square test with m - dim degrees of freedom at false-alarm
    probability params.fix_false_alarm. NaN differences are left out; at least dim + 1 are needed."""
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
    zero = np.zeros(m)
    b = [zero if v is None else np.array(v, dtype=float) for v in (bias_i, bias_j, var_i, var_j)]
    if any(x.shape != (m,) or not np.all(np.isfinite(x)) for x in b):
        raise ConfigError(f"biases and their variances must be finite arrays of shape ({m},)")
    use = np.isfinite(z)
    n = int(use.sum())
    if n < dim + 1:
        return FixCheck(False, FixVerdict.TOO_FEW_RANGES, math.nan, math.nan, n, math.nan)
    res = np.array([z[k] - (_distance(p, aj[k], dim, params.altitude)[0] - _distance(p, ai[k], dim, params.altitude)[0])
                    - (b[1][k] - b[0][k]) for k in np.nonzero(use)[0]])
    chi2 = float(np.sum(res**2 / (params.range_std**2 + b[2][use] + b[3][use])))
    threshold = float(scipy.stats.chi2.isf(params.fix_false_alarm, n - dim)) if params.fix_false_alarm > 0 else math.inf
    ok = chi2 <= threshold
    return FixCheck(ok, FixVerdict.OK if ok else FixVerdict.INCONSISTENT, chi2, threshold, n,
                    float(np.sqrt(np.mean(res**2))))
