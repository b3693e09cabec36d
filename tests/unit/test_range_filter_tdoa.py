"""The range filter's TDoA update (services/estimator/range_filter.py, `RangeFilter.update_tdoa`) against
independent oracles (finite differences, a plain EKF on the differences written here) and on simulated
TDoA flights in the default room (consecutive pairs, as services/uwb/tdoa.py takes them)."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from uwbquad.common.config import UwbConfig
from uwbquad.services.estimator.range_filter import (
    FixVerdict,
    RangeFilter,
    RangeFilterParams,
    RangeUpdate,
    tdoa_measurement,
    validate_tdoa_fix,
)

ANCHORS = np.array([a.position for a in UwbConfig().anchors])
IDS = tuple(a.id for a in UwbConfig().anchors)
N = len(IDS)
NOISE = 0.05
HOVER = np.array([2.0, 4.0, 1.0])


def truth_at(t: float) -> np.ndarray:
    w = 2.0 * math.pi / 30.0
    return HOVER + np.array([0.2 * math.sin(w * t), 0.2 * (math.cos(w * t) - 1.0), 0.0])


def params(dim: int, **changes: object) -> RangeFilterParams:
    args: dict[str, object] = {"dim": dim, "altitude": HOVER[2], "accel_noise": 0.1, "range_std": NOISE}
    args.update(changes)
    return RangeFilterParams(**args)  # type: ignore[arg-type]


def new_filter(dim: int, std: float = 0.1, **changes: object) -> RangeFilter:
    return RangeFilter(IDS, params(dim, **changes), truth_at(0.0)[:dim], np.eye(dim) * std**2)


def fly(f: RangeFilter, rng: np.random.Generator, t0: float, t1: float,
        excess: Callable[[float, int], float] = lambda t, a: 0.0,
        lost: Callable[[float], bool] = lambda t: False) -> tuple[np.ndarray, np.ndarray, list[RangeUpdate]]:
    """Consecutive-pair differences at 120 Hz (each anchor at 20 Hz, as the TDoA emulator's default),
    each reception with noise NOISE / sqrt 2 and `excess(t, anchor)`; `lost(t)`: no reception then.
    Returns (stamps, horizontal errors, updates)."""
    stamps = np.arange(math.ceil(t0 * 120), math.floor(t1 * 120)) / 120.0
    prev: tuple[int, float] | None = None
    t_prev = t0
    errors, updates = [], []
    for t in stamps.tolist():
        k = round(t * 120) % N
        p = truth_at(t)
        toa = float(np.linalg.norm(p - ANCHORS[k])) + rng.normal(0.0, NOISE / math.sqrt(2.0)) + excess(t, k)
        f.predict(t - t_prev)
        t_prev = t
        if lost(t):
            prev = None
        else:
            if prev is not None:
                i = prev[0]
                updates.append(f.update_tdoa(IDS[i], IDS[k], toa - prev[1], ANCHORS[i], ANCHORS[k]))
            prev = (k, toa)
        est = f.estimate().position
        errors.append(float(np.hypot(est[0] - p[0], est[1] - p[1])))
    return stamps, np.array(errors), updates


def rmse(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(e**2)))


# ---- oracles -----------------------------------------------------------------------------------

@pytest.mark.parametrize("dim", [2, 3])
def test_tdoa_jacobian_matches_finite_differences(dim: int) -> None:
    rng = np.random.default_rng(11)
    n = 2 * dim + N
    for _ in range(20):
        x = np.concatenate([rng.uniform(0.5, 5.5, dim), rng.normal(0, 1, dim), rng.normal(0, 0.2, N)])
        i, j = (int(v) for v in rng.choice(N, 2, replace=False))

        def h(x: np.ndarray, i: int = i, j: int = j) -> float:
            return tdoa_measurement(x, i, j, ANCHORS[i], ANCHORS[j], dim, 1.0)[0]
        value, H = tdoa_measurement(x, i, j, ANCHORS[i], ANCHORS[j], dim, 1.0)
        fd = np.array([(h(x + dx) - h(x - dx)) / 2e-6 for dx in np.eye(n) * 1e-6])
        np.testing.assert_allclose(H, fd, atol=1e-8)
        p3 = np.append(x[:2], 1.0) if dim == 2 else x[:3]
        expect = (np.linalg.norm(p3 - ANCHORS[j]) - np.linalg.norm(p3 - ANCHORS[i])
                  + x[2 * dim + j] - x[2 * dim + i])
        assert value == pytest.approx(expect)


@pytest.mark.parametrize("dim", [2, 3])
def test_with_an_infinite_kernel_and_no_gate_the_tdoa_update_is_the_plain_ekf_on_differences(dim: int) -> None:
    rng = np.random.default_rng(3)
    f = new_filter(dim, std=0.3, kernel_efficiency=1.0, gate_prob=0.0, irls_iterations=1, bias_prior_std=0.2,
                   adaptive_noise=False)
    assert f.params.kernel_size == math.inf
    n = 2 * dim + N
    for step in range(40):
        i, j = step % N, (step + 1) % N
        f.predict(0.02)
        x, P = f.state.copy(), f.covariance.copy()
        d = np.linalg.norm(truth_at(0.0) - ANCHORS, axis=1)
        z = float(d[j] - d[i]) + rng.normal(0.0, 0.3)  # big errors, all taken
        # Plain EKF on the difference, written out: H = [u_j - u_i, 0, +1 at b_j, -1 at b_i].
        p3 = np.append(x[:2], HOVER[2]) if dim == 2 else x[:3]
        u = (p3 - ANCHORS) / np.linalg.norm(p3 - ANCHORS, axis=1)[:, None]
        H = np.zeros(n)
        H[:dim] = (u[j] - u[i])[:dim]
        H[2 * dim + j], H[2 * dim + i] = 1.0, -1.0
        dist = np.linalg.norm(p3 - ANCHORS, axis=1)
        e = z - (dist[j] - dist[i]) - (x[2 * dim + j] - x[2 * dim + i])
        S = H @ P @ H + NOISE**2
        K = P @ H / S
        upd = f.update_tdoa(IDS[i], IDS[j], z, ANCHORS[i], ANCHORS[j])
        assert upd.weight == 1.0 and upd.accepted and not upd.gated
        assert (upd.anchor_id, upd.other_anchor) == (IDS[j], IDS[i])
        assert upd.innovation == pytest.approx(e, rel=1e-12)
        assert upd.innovation_std == pytest.approx(math.sqrt(S), rel=1e-12)
        np.testing.assert_allclose(f.state, x + K * e, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(f.covariance, P - np.outer(K, K) * S, rtol=1e-8, atol=1e-12)


def test_a_huge_finite_kernel_is_the_plain_ekf_to_within_its_weight() -> None:
    # Efficiency 1 - 1e-10: sigma 350 whitened units, a 3-sigma innovation weighted 1 - 4e-5.
    f, g = (new_filter(2, kernel_efficiency=eff, gate_prob=0.0, irls_iterations=1, adaptive_noise=False)
            for eff in (1.0, 1.0 - 1e-10))
    assert 300.0 < g.params.kernel_size < math.inf
    rng = np.random.default_rng(8)
    for step in range(30):
        i, j = step % N, (step + 1) % N
        z = float(np.linalg.norm(HOVER - ANCHORS[j]) - np.linalg.norm(HOVER - ANCHORS[i])) + rng.normal(0, 0.05)
        for h in (f, g):
            h.predict(0.01)
            h.update_tdoa(IDS[i], IDS[j], z, ANCHORS[i], ANCHORS[j])
    np.testing.assert_allclose(g.state, f.state, atol=1e-6)
    np.testing.assert_allclose(g.covariance, f.covariance, rtol=1e-4, atol=1e-9)


def test_validate_tdoa_fix_passes_the_truth_and_refuses_a_fix_a_metre_off() -> None:
    p = params(2)
    d = np.linalg.norm(HOVER - ANCHORS, axis=1)
    ii, jj = np.array([(k - 1) % N for k in range(N)]), np.arange(N)
    z = d[jj] - d[ii] + np.random.default_rng(0).normal(0.0, NOISE, N)
    good = validate_tdoa_fix(HOVER[:2], ANCHORS[ii], ANCHORS[jj], z, p)
    bad = validate_tdoa_fix(HOVER[:2] + np.array([1.0, 0.0]), ANCHORS[ii], ANCHORS[jj], z, p)
    assert good.ok and good.reason == FixVerdict.OK and good.n_used == N
    assert not bad.ok and bad.reason == FixVerdict.INCONSISTENT
    few = validate_tdoa_fix(HOVER[:2], ANCHORS[ii[:2]], ANCHORS[jj[:2]], z[:2], p)
    assert few.reason == FixVerdict.TOO_FEW_RANGES


# ---- flights -----------------------------------------------------------------------------------

@pytest.mark.parametrize("dim", [2, 3])
def test_tdoa_flight_in_line_of_sight_tracks_the_truth(dim: int) -> None:
    _, err, ups = fly(new_filter(dim), np.random.default_rng(1), 0.0, 30.0)
    assert rmse(err[1200:]) < 0.03
    assert np.mean([u.accepted for u in ups]) > 0.98


@pytest.mark.parametrize("bias", [0.3, 1.0])
def test_one_nlos_anchor_on_tdoa_costs_little_against_line_of_sight(bias: float) -> None:
    t, los, _ = fly(new_filter(2), np.random.default_rng(2), 0.0, 40.0)
    f = new_filter(2)
    t, nlos, _ = fly(f, np.random.default_rng(2), 0.0, 40.0,
                     excess=lambda t, a: bias if (a == 2 and t >= 10.0) else 0.0)
    after = t >= 10.0
    assert rmse(nlos[after]) < 0.03 and rmse(nlos[after]) < 1.3 * rmse(los[after])
    b = f.estimate().biases
    assert b[2] - np.median(b) == pytest.approx(bias, abs=0.1)  # the excess went into anchor 2's bias
    assert not f.lost


def test_tdoa_filter_recovers_by_itself_after_a_10s_outage() -> None:
    f = new_filter(2)
    t, err, _ = fly(f, np.random.default_rng(4), 0.0, 30.0, lost=lambda t: 10.0 <= t < 20.0)
    assert rmse(err[t >= 22.0]) < 0.03 and not f.lost


def test_two_nlos_anchors_around_a_clean_one_are_told_apart_from_it() -> None:
    """Anchors 0 and 2 NLOS: anchor 1's two differences are both spoiled, but it reads short in both
    (the excess is its partners'), so it is not blamed, and only 0 and 2 take biases."""
    f = new_filter(2)
    t, err, _ = fly(f, np.random.default_rng(6), 0.0, 40.0,
                    excess=lambda t, a: 0.6 if (a in (0, 2) and t >= 10.0) else 0.0)
    assert rmse(err[t >= 10.0]) < 0.04 and not f.lost
    b = f.estimate().biases
    assert b[0] - b[3] == pytest.approx(0.6, abs=0.1) and b[2] - b[3] == pytest.approx(0.6, abs=0.1)
    assert abs(b[1] - b[3]) < 0.1


def test_tdoa_filter_recovers_by_itself_from_a_confident_wrong_start_2m_away() -> None:
    """As the two-way test: within 3 s below 0.1 m for good (measured, seeds 1, 2, 9: 0.43 to 0.5 s),
    and the biases do not take up the start error (they keep about their prior's 0.02 m)."""
    f = RangeFilter(IDS, params(2), truth_at(0.0)[:2] + np.array([2.0, 0.0]), np.eye(2) * 0.1**2)
    t, err, _ = fly(f, np.random.default_rng(9), 0.0, 20.0)
    assert np.max(err[t >= 3.0]) < 0.1 and not f.lost
    assert np.max(np.abs(f.estimate().biases)) < 0.1
