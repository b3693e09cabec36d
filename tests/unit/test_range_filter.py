"""The robust range-domain filter (services/estimator/range_filter.py) against independent oracles
(finite differences, a plain EKF written here, scipy's least squares, numerical integration) and on
simulated flights in the project's default room (common.config UwbConfig anchors, range noise 0.05 m,
one range at a time in round-robin slots, seeded numpy Generators)."""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
import pytest
import scipy.integrate
import scipy.optimize

from uwbquad.common.config import UwbConfig
from uwbquad.common.errors import ConfigError
from uwbquad.services.estimator.range_filter import (
    FixVerdict,
    Inflation,
    RangeFilter,
    RangeFilterParams,
    RangeUpdate,
    filter_ranges,
    kernel_size_for_efficiency,
    range_measurement,
    validate_fix,
    welsch_efficiency,
)
from uwbquad.services.uwb.multilateration import Multilaterator

ANCHORS = np.array([a.position for a in UwbConfig().anchors])
IDS = tuple(a.id for a in UwbConfig().anchors)
NOISE = UwbConfig().range_noise_std
HOVER = np.array([2.0, 4.0, 1.0])  # the paper's setpoint (x 2 m, y 4 m) at the default 1 m altitude


def truth_at(t: float) -> np.ndarray:
    """A slow hover drift: a 0.2 m circle in 30 s around HOVER (m, ENU)."""
    w = 2.0 * math.pi / 30.0
    return HOVER + np.array([0.2 * math.sin(w * t), 0.2 * (math.cos(w * t) - 1.0), 0.0])


def params(dim: int, **changes: object) -> RangeFilterParams:
    args: dict[str, object] = {"dim": dim, "altitude": HOVER[2], "accel_noise": 0.1, "range_std": NOISE}
    args.update(changes)
    return RangeFilterParams(**args)  # type: ignore[arg-type]


def new_filter(dim: int, start: np.ndarray | None = None, std: float = 0.1, **changes: object) -> RangeFilter:
    p0 = truth_at(0.0)[:dim] if start is None else start
    return RangeFilter(IDS, params(dim, **changes), p0, np.eye(dim) * std**2)


Excess = Callable[[float, int], float]


class Flight(NamedTuple):
    """Errors (m) after each range: horizontal, vertical (0 in 2D, where z is known); the updates."""

    horizontal: np.ndarray
    vertical: np.ndarray
    updates: list[RangeUpdate]


def no_excess(t: float, i: int) -> float:
    return 0.0


def fly(f: RangeFilter, rng: np.random.Generator, stamps: np.ndarray, anchors: np.ndarray,
        excess: Excess = no_excess, t_prev: float = 0.0, skip: Callable[[float, int], bool] | None = None,
        truth: Callable[[float], np.ndarray] = truth_at) -> Flight:
    """Ranges (truth + N(0, NOISE) + excess) at `stamps` to anchor indices `anchors`, each predicted
    to and fused. Horizontal and vertical errors are checked apart: the default room's anchors give a
    horizontal DOP of 0.87 at the hover point but a 3D DOP of 2.3, nearly all of it vertical.
    `skip(t, i)` True leaves that range out (its random draws are still made, so runs stay paired)."""
    errors, vertical, updates = [], [], []
    for t, i in zip(stamps.tolist(), anchors.tolist(), strict=True):
        p = truth(t)
        z = float(np.linalg.norm(p - ANCHORS[i])) + rng.normal(0.0, NOISE) + excess(t, i)
        f.predict(t - t_prev)
        t_prev = t
        if skip is None or not skip(t, i):
            updates.append(f.update_range(IDS[i], z, ANCHORS[i]))
        est = f.estimate().position
        errors.append(float(np.hypot(est[0] - p[0], est[1] - p[1])))
        vertical.append(abs(float(est[2] - p[2])) if f.params.dim == 3 else 0.0)
    return Flight(np.array(errors), np.array(vertical), updates)


def slots(t0: float, t1: float, rate_per_anchor: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """One anchor per slot in turn, each anchor at rate_per_anchor (Hz): stamps (s) and anchor indices."""
    n = len(IDS)
    k = np.arange(math.ceil(t0 * rate_per_anchor * n), math.floor(t1 * rate_per_anchor * n))
    return k / (rate_per_anchor * n), k % n


# ---- oracles -----------------------------------------------------------------------------------

def test_kernel_size_rule_is_holland_welsch_95_percent_efficiency() -> None:
    sigma = kernel_size_for_efficiency(0.95)
    assert math.sqrt(2.0) * sigma == pytest.approx(2.9846, abs=5e-4)  # c of exp(-(r/c)^2), Holland & Welsch 1977
    assert params(2).kernel_size == pytest.approx(sigma)
    assert kernel_size_for_efficiency(1.0) == math.inf
    # The closed form against numerical integration of (E psi')^2 / E psi^2 at N(0, 1).
    def pdf(r: float) -> float:
        return math.exp(-r * r / 2.0) / math.sqrt(2.0 * math.pi)

    def dpsi(r: float, s: float) -> float:  # psi'(r) pdf(r), psi(r) = r exp(-r^2 / (2 s^2))
        return (1 - r * r / s**2) * math.exp(-r * r / (2 * s * s)) * pdf(r)

    def psi2(r: float, s: float) -> float:
        return r * r * math.exp(-r * r / (s * s)) * pdf(r)

    for s in (0.7, 2.11, 5.0):
        e_dpsi = scipy.integrate.quad(dpsi, -math.inf, math.inf, args=(s,))[0]
        e_psi2 = scipy.integrate.quad(psi2, -math.inf, math.inf, args=(s,))[0]
        assert welsch_efficiency(s) == pytest.approx(e_dpsi**2 / e_psi2, rel=1e-8)


@pytest.mark.parametrize("dim", [2, 3])
def test_range_jacobian_matches_finite_differences(dim: int) -> None:
    rng = np.random.default_rng(11)
    n = 2 * dim + len(IDS)
    for _ in range(20):
        x = np.concatenate([rng.uniform(0.5, 5.5, dim), rng.normal(0, 1, dim), rng.normal(0, 0.2, len(IDS))])
        k = int(rng.integers(len(IDS)))
        h, H = range_measurement(x, k, ANCHORS[k], dim, 1.0)
        fd = np.empty(n)
        for j in range(n):
            dx = np.zeros(n)
            dx[j] = 1e-6
            fd[j] = (range_measurement(x + dx, k, ANCHORS[k], dim, 1.0)[0]
                     - range_measurement(x - dx, k, ANCHORS[k], dim, 1.0)[0]) / 2e-6
        np.testing.assert_allclose(H, fd, atol=1e-8)
        p3 = np.append(x[:2], 1.0) if dim == 2 else x[:3]
        assert h == pytest.approx(np.linalg.norm(p3 - ANCHORS[k]) + x[2 * dim + k])


@pytest.mark.parametrize("dim", [2, 3])
def test_with_unit_weights_and_no_gate_the_update_is_the_plain_ekf_update(dim: int) -> None:
    rng = np.random.default_rng(3)
    f = new_filter(dim, std=0.3, kernel_efficiency=1.0, gate_prob=0.0, irls_iterations=1, bias_prior_std=0.2)
    n = 2 * dim + len(IDS)
    for step in range(40):
        k = step % len(IDS)
        f.predict(0.02)
        x, P = f.state.copy(), f.covariance.copy()
        z = float(np.linalg.norm(truth_at(0.0) - ANCHORS[k])) + rng.normal(0.0, 0.3)  # big errors, all taken
        # Plain EKF, written out: H = [u^T, 0, e_k^T], S = H P H^T + R, K = P H^T / S.
        p3 = np.append(x[:2], HOVER[2]) if dim == 2 else x[:3]
        u = (p3 - ANCHORS[k]) / np.linalg.norm(p3 - ANCHORS[k])
        H = np.zeros(n)
        H[:dim] = u[:dim]
        H[2 * dim + k] = 1.0
        e = z - np.linalg.norm(p3 - ANCHORS[k]) - x[2 * dim + k]
        S = H @ P @ H + NOISE**2
        K = P @ H / S
        upd = f.update_range(IDS[k], z, ANCHORS[k])
        assert upd.weight == 1.0 and upd.accepted and not upd.gated
        assert upd.innovation == pytest.approx(e, rel=1e-12)
        assert upd.innovation_std == pytest.approx(math.sqrt(S), rel=1e-12)
        np.testing.assert_allclose(f.state, x + K * e, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(f.covariance, P - np.outer(K, K) * S, rtol=1e-8, atol=1e-12)


def test_irls_fixed_point_solves_the_weighted_least_squares_of_one_update() -> None:
    """Converged IRLS = argmin (x - x_pred)^T P^-1 (x - x_pred) + w (z - h(x))^2 / R with its own final
    weight w, solved here by scipy.optimize.least_squares from the prediction (a 1.2 m miss with a 1 m
    prior std: the linearisation matters, so the filter iterates)."""
    rng = np.random.default_rng(5)
    for dim in (2, 3):
        f = new_filter(dim, std=1.0, irls_iterations=50, gate_prob=0.0, bias_prior_std=0.3)
        f.predict(0.1)
        x_pred, P = f.state.copy(), f.covariance.copy()
        k = 1
        z = float(np.linalg.norm(truth_at(0.0) - ANCHORS[k])) + 1.2 + rng.normal(0.0, NOISE)  # 1.2 m off
        upd = f.update_range(IDS[k], z, ANCHORS[k])
        assert 0.05 < upd.weight < 0.95 and upd.iterations > 1  # a real reweighting, not a trivial case
        L = np.linalg.cholesky(P)
        sw = math.sqrt(upd.weight) / NOISE

        def residuals(x: np.ndarray, L: np.ndarray = L, x_pred: np.ndarray = x_pred, dim: int = dim,
                      z: float = z, sw: float = sw, k: int = k) -> np.ndarray:
            h = range_measurement(x, k, ANCHORS[k], dim, HOVER[2])[0]
            return np.append(np.linalg.solve(L, x - x_pred), sw * (z - h))

        ref = scipy.optimize.least_squares(residuals, x_pred, xtol=1e-15, ftol=1e-15, gtol=1e-15)
        # The iterations stop once a step's second-order range term is below range_std / 10.
        np.testing.assert_allclose(f.state, ref.x, atol=1e-6)


# ---- robustness on simulated flights ---------------------------------------------------------------

@pytest.mark.parametrize("gate_prob", [1e-4, 0.0], ids=["gate", "kernel-only"])
def test_a_single_2m_outlier_gets_a_small_weight_and_barely_moves_the_estimate(gate_prob: float) -> None:
    rng = np.random.default_rng(7)
    f = new_filter(2, gate_prob=gate_prob)
    t, a = slots(0.0, 5.0)
    fly(f, rng, t, a)
    f.predict(1.0 / 60.0)
    before = f.estimate().position
    p = truth_at(5.0)
    upd = f.update_range(IDS[0], float(np.linalg.norm(p - ANCHORS[0])) + 2.0, ANCHORS[0])
    assert upd.weight < 0.1 and not upd.accepted
    assert upd.gated == (gate_prob > 0)
    assert np.linalg.norm(f.estimate().position - before) < 0.05


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_persistent_nlos_bias_on_one_anchor_is_absorbed_by_its_bias_state(dim: int, seed: int) -> None:
    """+0.5 m on anchor 2 from t = 5 s, 10 Hz per anchor: after 20 s its bias state holds it within
    0.15 m, the horizontal error stays below 0.1 m throughout (measured: max 0.06 to 0.07 m, RMS
    0.025 m, as in line of sight), the vertical below 0.25 m (max 0.11 to 0.17 m; 0.10 to 0.13 m in
    line of sight), and only anchor 2 is flagged NLOS."""
    rng = np.random.default_rng(seed)
    f = new_filter(dim)
    t, a = slots(0.0, 25.0)
    fl = fly(f, rng, t, a, lambda t, i: 0.5 if (i == 2 and t >= 5.0) else 0.0)
    est = f.estimate()
    nlos = t >= 5.0
    assert abs(est.biases[2] - 0.5) < 0.15
    assert np.max(fl.horizontal[nlos]) < 0.1
    assert np.sqrt(np.mean(fl.horizontal[nlos] ** 2)) < 0.035
    assert np.max(fl.vertical[nlos]) < 0.25
    assert [h.anchor_id for h in f.health() if h.nlos] == [IDS[2]]
    assert any(u.inflated == Inflation.BIAS and u.anchor_id == IDS[2] for u in fl.updates)
    assert not any(u.inflated == Inflation.MOTION for u in fl.updates)


@pytest.mark.parametrize("occluded", [(2,), (2, 0)], ids=["one", "two"])
def test_nlos_with_a_varying_excess_costs_what_leaving_those_anchors_out_costs(occluded: tuple[int, ...]) -> None:
    """The UWB service's NLOS model (UwbConfig: +0.6 m, spread 0.3 m per range) on one or two anchors
    from t = 10 s: their bias states take the mean, their noise is adapted to the spread, they alone
    are flagged, and the horizontal RMSE is that of a filter that never sees those anchors (measured
    over 5 seeds, 2D: 0.028 against 0.028 m for one, 0.033 against 0.032 m for two; LOS 0.024 m; here,
    seeds 0-2, ratios 1.00 to 1.04 for one and 1.01 to 1.09 for two; noise adapted in 23 to 27 of the
    30 one-second samples)."""
    cfg = UwbConfig()
    ratios = []
    for seed in range(3):
        runs = []
        for leave_out in (False, True):
            excess_rng = np.random.default_rng(200 + seed)

            def excess(t: float, i: int, g: np.random.Generator = excess_rng) -> float:
                draw = cfg.nlos_bias + cfg.nlos_spread * g.normal()  # drawn for every range: paired runs
                return max(draw, -0.5) if (t >= 10.0 and i in occluded) else 0.0

            f = new_filter(2)
            noise_rng = np.random.default_rng(100 + seed)
            errors, adapted, t_prev = [], 0, 0.0
            for second in range(40):  # 1 s at a time, to sample the health
                t, a = slots(float(second), second + 1.0)
                fl = fly(f, noise_rng, t, a, excess, t_prev=t_prev,
                         skip=(lambda t, i: t >= 10.0 and i in occluded) if leave_out else None)
                t_prev = float(t[-1])
                if second >= 10:
                    errors.append(fl.horizontal)
                    adapted += all(f.health()[i].noise_std > 3 * NOISE for i in occluded)
            runs.append(math.sqrt(float(np.mean(np.concatenate(errors) ** 2))))
            if not leave_out:
                health = f.health()
                assert [h.anchor_id for h in health if h.nlos] == sorted(IDS[i] for i in occluded)
                assert all(abs(health[i].bias - cfg.nlos_bias) < 0.15 for i in occluded)
                assert adapted > 15  # of 30 samples: the spread is seen most of the time
        ratios.append(runs[0] / runs[1])
    assert np.mean(ratios) < 1.15


def test_bias_states_are_observable_only_when_the_geometry_changes() -> None:
    """Known geometry, 2D, constant biases U(0, 0.3) m on all six anchors, bias prior 0.3 m. At rest the
    ranges fix the 6 sums ||p - a_i|| + b_i but not the 2 directions (dp, -H_p dp) of the
    8-dimensional [p, b] (H_p the unit lines of sight): the two largest eigenvectors of the posterior
    covariance span that null space and keep most of their prior size. On a 1.5 m circle every
    direction is learnt and the biases come out within 0.05 m.
    Measured at rest: null-space variances 0.068 and 0.092 m^2 against 0.104 and 0.116 for a linear KF
    with the same Jacobians throughout (the EKF gains a little spurious information from linearising at
    an estimate that jitters; with relinearisation at every update it was 0.026 and 0.069)."""
    rng = np.random.default_rng(31)
    b_true = rng.uniform(0.0, 0.3, len(IDS))
    rest = np.array([3.0, 3.0, HOVER[2]])

    def still(t: float) -> np.ndarray:
        return rest

    def circling(t: float) -> np.ndarray:
        return rest + np.array([1.5 * math.cos(0.3 * t) - 1.5, 1.5 * math.sin(0.3 * t), 0.0])

    def with_bias(t: float, i: int) -> float:
        return float(b_true[i])

    kw = {"bias_prior_std": 0.3, "bias_walk": 0.0}
    f = new_filter(2, start=rest[:2], std=0.5, **kw)
    fly(f, rng, *slots(0.0, 30.0), with_bias, truth=still)
    keep = [0, 1, *range(4, 4 + len(IDS))]  # [p, b]
    C = f.covariance[np.ix_(keep, keep)]
    diff = np.column_stack([rest[:2] - ANCHORS[:, :2], rest[2] - ANCHORS[:, 2]])
    Hp = (diff / np.linalg.norm(diff, axis=1)[:, None])[:, :2]
    null = np.vstack([np.eye(2), -Hp])  # [H_p | I] @ null = 0
    q_null = np.linalg.qr(null)[0]
    vals, vecs = np.linalg.eigh(C)
    top = vecs[:, -2:]
    cosines = np.linalg.svd(q_null.T @ top, compute_uv=False)  # of the principal angles
    assert np.min(cosines) > 0.99
    # Linear oracle: the data fix x up to N alpha, N = null; priors alone inform alpha.
    info = np.linalg.inv(np.diag(np.r_[0.5**2, 0.5**2, np.full(len(IDS), 0.3**2)]))
    reference = np.linalg.eigvalsh(null @ np.linalg.inv(null.T @ info @ null) @ null.T)[-2:]
    assert np.all(vals[-2:] > 0.5 * reference) and np.all(vals[-2:] < 1.05 * reference)
    assert vals[-3] < 0.01 * vals[-2]  # the observable directions are learnt

    f = new_filter(2, start=circling(0.0)[:2], std=0.5, **kw)
    fly(f, rng, *slots(0.0, 60.0), with_bias, truth=circling)
    est = f.estimate()
    np.testing.assert_allclose(est.biases, b_true, atol=0.05)
    assert np.max(est.bias_std) < 0.03


def test_estimate_ahead_predicts_without_touching_the_belief() -> None:
    f = new_filter(2)
    fly(f, np.random.default_rng(6), *slots(0.0, 2.0))
    x, P = f.state, f.covariance
    ahead = f.estimate_ahead(0.1)
    np.testing.assert_array_equal(f.state, x)
    np.testing.assert_array_equal(f.covariance, P)
    np.testing.assert_allclose(ahead.position, x[:2] + 0.1 * x[2:4], rtol=1e-12)
    f.predict(0.1)
    np.testing.assert_array_equal(f.estimate().covariance, ahead.covariance)


def test_an_estimate_ahead_leaves_the_filters_own_time_as_it_was() -> None:
    """A long peek (its prediction wide past reacquire_std) moves neither the filter's elapsed time nor
    when it was last unsettled: the settle_time rule for re-opening biases goes on as without it."""
    peeked, plain = new_filter(2), new_filter(2)
    for f in (peeked, plain):
        fly(f, np.random.default_rng(6), *slots(0.0, 2.0))
    peeked.estimate_ahead(30.0)
    assert (peeked._elapsed, peeked._unsettled) == (plain._elapsed, plain._unsettled)
    for f in (peeked, plain):
        fly(f, np.random.default_rng(7), *slots(2.0, 3.0), t_prev=2.0)
    np.testing.assert_array_equal(peeked.state, plain.state)
    np.testing.assert_array_equal(peeked.covariance, plain.covariance)


@pytest.mark.parametrize("dim", [2, 3])
def test_an_anchor_reading_half_a_metre_short_is_absorbed_by_its_bias_too(dim: int) -> None:
    """-0.5 m on anchor 2 from t = 5 s (a calibration error, not an excess path, but within
    max_short_bias): absorbed by its bias, horizontal RMSE as in line of sight (measured 0.023 to
    0.027 m), no motion inflation."""
    f = new_filter(dim)
    t, a = slots(0.0, 30.0)
    fl = fly(f, np.random.default_rng(0), t, a, lambda t, i: -0.5 if (i == 2 and t >= 5.0) else 0.0)
    assert abs(f.estimate().biases[2] + 0.5) < 0.1
    assert np.sqrt(np.mean(fl.horizontal[t >= 10.0] ** 2)) < 0.035
    assert not any(u.inflated == Inflation.MOTION for u in fl.updates)


@pytest.mark.parametrize("dim", [2, 3])
def test_a_bias_estimate_that_overshot_is_re_opened_not_taken_for_a_position_error(dim: int) -> None:
    """Anchor 2 reads +2.6 m long for 5 s (its bias learns it: a heavy-tailed NLOS excess its bias took
    up), then +1.0 m: its ranges now read 1.6 m short of h but 1 m long of the geometric distance, which
    only a bias that is too high explains. Its bias re-opens to 1 m, the position stays as in line of
    sight and the motion never inflates (before: the shortfall was taken for a state error, the motion
    inflated and the position moved to fit the anchor: 39 m off in 2D, 2.9 m in 3D here, 3.4 m in
    bench nlos, seed 20 of nlos1_b1_t3)."""
    f = new_filter(dim)
    t, a = slots(0.0, 25.0)
    fl = fly(f, np.random.default_rng(0), t, a,
             lambda t, i: 0.0 if i != 2 or t < 5.0 else (2.6 if t < 10.0 else 1.0))
    assert abs(f.estimate().biases[2] - 1.0) < 0.15
    assert np.max(fl.horizontal) < 0.1
    assert not any(u.inflated == Inflation.MOTION for u in fl.updates)


def test_without_bias_states_or_robust_weights_the_same_nlos_bias_moves_the_position() -> None:
    """The scenario above has teeth: a plain EKF on the same ranges is pulled off by the biased anchor."""
    rng = np.random.default_rng(0)
    f = new_filter(2, kernel_efficiency=1.0, gate_prob=0.0, estimate_biases=False)
    t, a = slots(0.0, 25.0)
    fl = fly(f, rng, t, a, lambda t, i: 0.5 if (i == 2 and t >= 5.0) else 0.0)
    assert np.mean(fl.horizontal[t >= 15.0]) > 0.1


@pytest.mark.parametrize("dim", [2, 3])
def test_recovers_by_itself_after_a_10s_outage(dim: int) -> None:
    """No range from t = 10 s to 20 s (the vehicle keeps drifting), then back: within 1 s the error is
    below 0.1 m horizontally (0.25 m vertically) and stays there (measured: within 0.12 s)."""
    rng = np.random.default_rng(21)
    f = new_filter(dim)
    t1, a1 = slots(0.0, 10.0)
    fly(f, rng, t1, a1)
    t2, a2 = slots(20.0, 30.0)
    fl = fly(f, rng, t2, a2, t_prev=float(t1[-1]))
    back = t2 >= 21.0
    assert np.max(fl.horizontal[back]) < 0.1 and np.max(fl.vertical[back]) < 0.25
    assert sum(u.accepted for u in fl.updates) > 0.98 * len(fl.updates)


@pytest.mark.parametrize("dim", [2, 3])
def test_recovers_by_itself_from_a_confident_wrong_start_2m_away(dim: int) -> None:
    """Started 2 m off with a 0.1 m std: every range is rejected, the position covariance inflates
    (the filter reports itself lost meanwhile), and within 3 s the error is below 0.1 m horizontally
    (0.25 m vertically) for good (measured, seeds 0-2: 0.6 to 0.9 s in 2D, 1.0 to 2.2 s in 3D); the bias states
    do not take up the start error."""
    rng = np.random.default_rng(4)
    start = truth_at(0.0)[:dim] + np.array([1.6, -1.2, 0.0])[:dim]
    f = new_filter(dim, start=start)
    assert not f.lost
    t, a = slots(0.0, 20.0)
    fl = fly(f, rng, t, a)
    assert any(u.inflated == Inflation.MOTION for u in fl.updates)
    assert np.max(fl.horizontal[t >= 3.0]) < 0.1 and np.max(fl.vertical[t >= 3.0]) < 0.25
    assert not f.lost
    assert np.max(np.abs(f.estimate().biases)) < 0.1


def test_validated_least_squares_fix_reinitialises_a_lost_filter() -> None:
    rng = np.random.default_rng(8)
    f = new_filter(3, start=truth_at(0.0) + np.array([0.0, 3.0, 0.0]), std=0.05)
    t, a = slots(0.0, 0.5)
    fly(f, rng, t, a)
    assert f.lost
    p = truth_at(0.5)
    z = np.linalg.norm(p - ANCHORS, axis=1) + rng.normal(0.0, NOISE, len(IDS))
    fix = Multilaterator(ANCHORS, "3d").solve(z, np.ones(len(IDS), bool))
    assert fix.ok
    check = f.check_fix(fix.position, IDS, z, ANCHORS)
    assert check.ok and check.n_used == len(IDS)
    assert not f.check_fix(fix.position + np.array([0.3, 0.0, 0.0]), IDS, z, ANCHORS).ok
    f.reinitialise(fix.position, np.eye(3) * 0.1**2)
    assert not f.lost
    np.testing.assert_array_equal(f.estimate().position, fix.position)
    t, a = slots(0.5, 3.0)
    fl = fly(f, rng, t, a, t_prev=0.5)
    assert np.max(fl.horizontal[t >= 1.5]) < 0.1


def test_validate_fix_needs_a_redundant_range() -> None:
    p = truth_at(0.0)
    z = np.linalg.norm(p - ANCHORS[:3], axis=1)
    check = validate_fix(p, ANCHORS[:3], z, params(3))
    assert not check.ok and check.reason == FixVerdict.TOO_FEW_RANGES
    assert validate_fix(p, ANCHORS[:4], np.linalg.norm(p - ANCHORS[:4], axis=1), params(3)).ok


def test_prediction_composes_over_irregular_intervals() -> None:
    """Constant velocity with white acceleration is exact for any dt: predict(a); predict(b) =
    predict(a + b), in the mean and the covariance."""
    rng = np.random.default_rng(9)
    for dim in (2, 3):
        f1, f2 = new_filter(dim), new_filter(dim)
        t, a = slots(0.0, 1.0)
        fly(f1, np.random.default_rng(1), t, a)
        fly(f2, np.random.default_rng(1), t, a)
        for _ in range(10):
            da, db = rng.exponential(0.05, 2)
            f1.predict(float(da))
            f1.predict(float(db))
            f2.predict(float(da + db))
            np.testing.assert_allclose(f1.state, f2.state, rtol=1e-12, atol=1e-14)
            np.testing.assert_allclose(f1.covariance, f2.covariance, rtol=1e-10, atol=1e-14)


@pytest.mark.parametrize("dim", [2, 3])
def test_ranges_at_irregular_stamps_in_random_order_track_the_truth(dim: int) -> None:
    rng = np.random.default_rng(12)
    stamps = np.cumsum(rng.exponential(1.0 / 60.0, 1800))  # about 30 s, Poisson arrivals
    anchors = rng.integers(0, len(IDS), len(stamps))
    f = new_filter(dim)
    fl = fly(f, rng, stamps, anchors)
    settled = stamps > 2.0
    assert np.sqrt(np.mean(fl.horizontal[settled] ** 2)) < 0.035
    assert np.sqrt(np.mean(fl.vertical[settled] ** 2)) < 0.08
    assert sum(not u.accepted for u in fl.updates) < 0.01 * len(fl.updates)


def test_health_reports_each_anchor_with_weight_bias_and_flag() -> None:
    f = new_filter(2)
    h = f.health()
    assert [x.anchor_id for x in h] == list(IDS)
    assert all(math.isnan(x.weight) and x.n_updates == 0 and not x.nlos for x in h)
    fly(f, np.random.default_rng(2), *slots(0.0, 3.0))
    h = f.health()
    assert all(x.n_updates == 30 and 0.0 < x.mean_weight <= 1.0 and x.bias_std > 0 and not x.nlos for x in h)
    assert all(x.noise_std == NOISE for x in h)


# ---- validation at the edge -------------------------------------------------------------------------

def test_bad_inputs_are_refused_with_a_message_naming_them() -> None:
    f = new_filter(2)
    with pytest.raises(ConfigError, match="range of anchor 1"):
        f.update_range(1, math.nan, ANCHORS[1])
    with pytest.raises(ConfigError, match="range of anchor 1"):
        f.update_range(1, -0.5, ANCHORS[1])
    with pytest.raises(ConfigError, match="unknown anchor 9"):
        f.update_range(9, 3.0, ANCHORS[1])
    with pytest.raises(ConfigError, match=r"position of anchor 1 must have shape \(3,\)"):
        f.update_range(1, 3.0, ANCHORS[1][:2])
    with pytest.raises(ConfigError, match="position of anchor 1 must be finite"):
        f.update_range(1, 3.0, np.array([1.0, math.nan, 0.0]))
    with pytest.raises(ConfigError, match="dt"):
        f.predict(-0.1)
    with pytest.raises(ConfigError, match="dt"):
        f.predict(math.nan)
    with pytest.raises(ConfigError, match=r"position must have shape \(2,\)"):
        f.reinitialise(np.zeros(3), np.eye(2))
    with pytest.raises(ConfigError, match="positive definite"):
        f.reinitialise(np.zeros(2), -np.eye(2))
    with pytest.raises(ConfigError, match="duplicates"):
        RangeFilter((1, 1), params(2), np.zeros(2), np.eye(2))
    with pytest.raises(ConfigError, match=r"range_filter\.dim"):
        RangeFilterParams(dim=4)
    with pytest.raises(ConfigError, match=r"range_filter\.kernel_efficiency"):
        RangeFilterParams(kernel_efficiency=0.0)
    with pytest.raises(ConfigError, match=r"range_filter\.accel_noise"):
        RangeFilterParams(accel_noise=math.nan)
    before = f.state
    with pytest.raises(ConfigError):
        f.update_range(1, math.inf, ANCHORS[1])
    np.testing.assert_array_equal(f.state, before)  # a refused range leaves the belief untouched


def test_outputs_are_frozen() -> None:
    f = new_filter(2)
    est = f.estimate()
    with pytest.raises(ValueError):
        est.position[0] = 1.0
    with pytest.raises(AttributeError):
        est.lost = True  # type: ignore[misc]


def test_filter_ranges_runs_a_recording_as_the_filter_does_range_by_range() -> None:
    rng = np.random.default_rng(13)
    t = np.arange(0.0, 3.0, 0.05)
    z = np.array([np.linalg.norm(truth_at(s) - ANCHORS, axis=1) for s in t]) + rng.normal(0.0, NOISE, (len(t), 6))
    z[rng.random(z.shape) < 0.1] = np.nan  # dropouts
    track = filter_ranges(t, z, ANCHORS, params(2), truth_at(0.0)[:2], np.eye(2) * 0.1**2, anchor_ids=IDS)
    f = new_filter(2)
    t_prev = 0.0
    for k in range(len(t)):
        f.predict(float(t[k] - t_prev))
        t_prev = float(t[k])
        for i in range(6):
            if not math.isnan(z[k, i]):
                assert f.update_range(IDS[i], float(z[k, i]), ANCHORS[i]).weight == track.weight[k, i]
        np.testing.assert_array_equal(f.estimate().position, track.position[k])
    assert np.isnan(track.weight).sum() == np.isnan(z).sum()
    assert track.updates == int(np.isfinite(z).sum())
    with pytest.raises(ConfigError, match="non-decreasing"):
        filter_ranges(t[::-1], z, ANCHORS, params(2), np.zeros(2), np.eye(2))
    with pytest.raises(ConfigError, match="must agree"):
        filter_ranges(t[:-1], z, ANCHORS, params(2), np.zeros(2), np.eye(2))


def test_numpy_scalars_are_accepted_and_booleans_refused() -> None:
    f = new_filter(2)
    f.predict(np.float32(0.02))
    u = f.update_range(np.int64(1), np.float32(np.linalg.norm(truth_at(0.0) - ANCHORS[1])), ANCHORS[1])
    assert u.accepted
    with pytest.raises(ConfigError, match="range of anchor 1"):
        f.update_range(1, True, ANCHORS[1])
    with pytest.raises(ConfigError, match="dt"):
        f.predict(True)


def test_after_a_long_outage_the_filter_asks_for_a_fix_and_a_validated_one_restores_it() -> None:
    """50 min without ranges: the estimate has coasted tens of metres off (on its last velocity),
    beyond the 20 m cap of its position std, so it cannot re-acquire alone (every range is gated); it
    says so (wants_fix), and a least-squares fix of
    one round of ranges that check_fix accepts puts it back (the shell's part, done here by hand)."""
    rng = np.random.default_rng(17)
    f = new_filter(3)
    t1, a1 = slots(0.0, 10.0)
    fly(f, rng, t1, a1)
    assert not f.wants_fix
    f.predict(3000.0)
    assert f.wants_fix
    assert np.sqrt(np.max(np.diag(f.estimate().covariance)[:3])) == pytest.approx(20.0)
    t = 3010.0
    z = np.linalg.norm(truth_at(t) - ANCHORS, axis=1) + rng.normal(0.0, NOISE, len(IDS))
    far = f.check_fix(f.estimate().position, IDS, z, ANCHORS)
    assert not far.ok and far.reason == FixVerdict.INCONSISTENT
    assert np.linalg.norm(f.estimate().position - truth_at(t)) > 40.0
    t2, a2 = slots(t, t + 5.0)
    alone = copy.deepcopy(f)
    assert np.min(fly(alone, np.random.default_rng(1), t2, a2, t_prev=t).horizontal) > 40.0
    fix = Multilaterator(ANCHORS, "3d").solve(z, np.ones(len(IDS), bool))
    assert f.check_fix(fix.position, IDS, z, ANCHORS).ok
    f.reinitialise(fix.position, np.eye(3) * 0.2**2)
    assert not f.wants_fix
    fl = fly(f, np.random.default_rng(1), t2, a2, t_prev=t)
    assert np.max(fl.horizontal[t2 >= t + 1.0]) < 0.1


def test_a_lost_filter_keeps_inflating_to_its_cap_through_thousands_of_rejected_ranges() -> None:
    """Ranges that fit no position, for 7000 updates (over 600 inflations of factor 4: 4^600
    overflows a float): the filter stays lost with its position std at the 20 m cap, and raises
    nothing."""
    f = new_filter(2)
    for k in range(7000):
        i = k % len(IDS)
        f.update_range(IDS[i], 1000.0 + 100.0 * i, ANCHORS[i])
    assert f.lost
    assert np.sqrt(np.max(np.diag(f.estimate().covariance)[:2])) == pytest.approx(20.0)
