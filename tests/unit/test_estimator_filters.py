"""The estimator's filters against filterpy, closed forms of eqs. 13-16, and properties."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.stats
from filterpy.kalman import KalmanFilter as FilterpyKF
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.unit.paper_estimator import CFG, GAMMA, HOVER_Y, P0, PHI, X0, C, Q, R
from uwbquad.common.errors import ConfigError
from uwbquad.common.model import PSI, X, Y
from uwbquad.services.estimator.filters import (
    DEFAULT_MAX_LOG_WEIGHT,
    GatedKalmanFilter,
    KalmanFilter,
    LinearModel,
    MccKalmanFilter,
    as_covariance,
    as_vector,
    make_filter,
    wrap_angle,
)


def model(**changes: object) -> LinearModel:
    args: dict[str, object] = {"Phi": PHI, "Gamma": GAMMA, "C": C, "Q": Q, "R": R}
    args.update(changes)
    return LinearModel(**args)  # type: ignore[arg-type]


def filterpy_kf(x: np.ndarray, P: np.ndarray, R_used: np.ndarray = R) -> FilterpyKF:
    f = FilterpyKF(dim_x=10, dim_z=5, dim_u=3)
    f.F, f.B, f.H, f.Q, f.R = PHI.copy(), GAMMA.copy(), C.copy(), Q.copy(), R_used.copy()
    f.x = x.reshape(10, 1).copy()
    f.P = P.copy()
    return f


def random_sequence(rng: np.random.Generator, n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """(u, y) pairs near hover; attitude noise keeps the psi innovation far from +-pi."""
    seq = []
    for _ in range(n):
        u = rng.uniform(-0.1, 0.1, 3) * np.array([1.0, 1.0, 20.0])
        y = HOVER_Y + rng.normal(0.0, [0.02, 0.02, 0.02, 0.05, 0.05])
        seq.append((u, y))
    return seq


def prediction(x: np.ndarray, P: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return PHI @ x + GAMMA @ u, PHI @ P @ PHI.T + Q


def test_kf_matches_filterpy_joseph_update_step_by_step() -> None:
    rng = np.random.default_rng(1)
    kf = KalmanFilter(model())
    ref = filterpy_kf(X0, P0)
    x, P = X0.copy(), P0.copy()
    for u, y in random_sequence(rng, 200):
        ref.predict(u.reshape(3, 1))
        ref.update(y.reshape(5, 1))  # filterpy's update is the Joseph form
        x, P, diag = kf.step(x, P, u, y)
        np.testing.assert_allclose(x, ref.x.ravel(), rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(P, ref.P, rtol=1e-9, atol=1e-13)
        np.testing.assert_allclose(diag.innovation, ref.y.ravel(), rtol=1e-9, atol=1e-12)
        nis = (ref.y.T @ np.linalg.solve(ref.S, ref.y)).item()
        assert diag.nis == pytest.approx(nis, rel=1e-9)
        assert diag.mcc_weight == 1.0
        assert diag.accepted
        assert diag.trace_p == pytest.approx(np.trace(ref.P), rel=1e-12)


def test_predict_matches_filterpy_predict() -> None:
    kf = KalmanFilter(model())
    ref = filterpy_kf(X0, P0)
    u = np.array([0.05, -0.03, 1.0])
    ref.predict(u.reshape(3, 1))
    x, P = kf.predict(X0, P0, u)
    np.testing.assert_allclose(x, ref.x.ravel(), rtol=1e-12)
    np.testing.assert_allclose(P, ref.P, rtol=1e-12)


def test_step_leaves_its_inputs_unchanged() -> None:
    x, P = X0.copy(), P0.copy()
    u, y = np.array([0.05, 0.05, 0.5]), HOVER_Y + 0.1
    for f in (KalmanFilter(model()), MccKalmanFilter(model(), 1.0, "literal"), GatedKalmanFilter(model())):
        f.step(x, P, u, y)
        np.testing.assert_array_equal(x, X0)
        np.testing.assert_array_equal(P, P0)
        np.testing.assert_array_equal(y, HOVER_Y + 0.1)


def test_mcc_with_huge_sigma_equals_kf_to_rounding() -> None:
    rng = np.random.default_rng(2)
    kf, mcc = KalmanFilter(model()), MccKalmanFilter(model(), 1e8)
    xk, Pk, xm, Pm = X0.copy(), P0.copy(), X0.copy(), P0.copy()
    for u, y in random_sequence(rng, 100):
        xk, Pk, _ = kf.step(xk, Pk, u, y)
        xm, Pm, diag = mcc.step(xm, Pm, u, y)
        assert diag.mcc_weight == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(xm, xk, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(Pm, Pk, rtol=1e-12, atol=1e-16)


def test_mcc_weight_exactly_one_is_the_kf_bit_for_bit() -> None:
    rng = np.random.default_rng(3)
    kf = KalmanFilter(model())
    mcc = MccKalmanFilter(model(), 1e200)  # (e / sigma)^2 underflows: L == 1.0 exactly
    xk, Pk, xm, Pm = X0.copy(), P0.copy(), X0.copy(), P0.copy()
    for u, y in random_sequence(rng, 20):
        xk, Pk, _ = kf.step(xk, Pk, u, y)
        xm, Pm, diag = mcc.step(xm, Pm, u, y)
        assert diag.mcc_weight == 1.0
    np.testing.assert_array_equal(xm, xk)
    np.testing.assert_array_equal(Pm, Pk)


@pytest.mark.parametrize("target_weight", [0.9, 0.3, 1e-3])
def test_mcc_step_is_a_kf_with_r_inflated_by_one_over_l(target_weight: float) -> None:
    x = X0 + np.array([0.01, 0.0, -0.01, 0.0, 0.02, 0.0, 0.1, 0.0, -0.1, 0.0])
    P = P0 * 0.01 + 0.001
    u = np.array([0.05, -0.04, 0.8])
    y = HOVER_Y + np.array([0.01, -0.02, 0.03, 0.3, -0.2])
    # Closed form of (13) with the izanloo denominator, independently of the filter.
    x_pred, P_pred = prediction(x, P, u)
    nu = y - C @ x_pred
    e2 = float(nu @ np.linalg.solve(R, nu))
    sigma = math.sqrt(e2 / (2.0 * math.log(1.0 / target_weight)))
    L = math.exp(-e2 / (2.0 * sigma**2))
    x_mcc, P_mcc, diag = MccKalmanFilter(model(), sigma).step(x, P, u, y)
    assert diag.mcc_weight == pytest.approx(L, rel=1e-12)
    assert diag.nis == pytest.approx(e2, rel=1e-12)

    ref = filterpy_kf(x, P, R / L)
    ref.predict(u.reshape(3, 1))
    ref.update(y.reshape(5, 1))
    np.testing.assert_allclose(x_mcc, ref.x.ravel(), rtol=1e-10, atol=1e-12)
    # (14) as printed gives the same gain as the inflated-R KF.
    Rinv = np.linalg.inv(R)
    K14 = np.linalg.inv(np.linalg.inv(P_pred) + L * C.T @ Rinv @ C) @ (L * C.T @ Rinv)
    np.testing.assert_allclose(K14, ref.K, rtol=1e-8, atol=1e-12)
    # (16) weighs K with the nominal R, not R / L (so P differs from the inflated-R KF's P).
    IKC = np.eye(10) - ref.K @ C
    P16 = IKC @ P_pred @ IKC.T + ref.K @ R @ ref.K.T
    np.testing.assert_allclose(P_mcc, P16, rtol=1e-9, atol=1e-15)


def test_literal_and_izanloo_agree_without_input() -> None:
    x, P, u, y = X0, P0, np.zeros(3), HOVER_Y + np.array([0.05, 0.0, 0.1, 0.5, -0.5])
    xi, Pi, di = MccKalmanFilter(model(), 20.0, "izanloo").step(x, P, u, y)
    xl, Pl, dl = MccKalmanFilter(model(), 20.0, "literal").step(x, P, u, y)
    assert dl.mcc_weight == di.mcc_weight
    np.testing.assert_array_equal(xl, xi)
    np.testing.assert_array_equal(Pl, Pi)


def test_literal_denominator_raises_l_by_the_input_term() -> None:
    x, P = X0, P0 * 0.01
    u = np.array([0.1, -0.1, 2.0])
    y = HOVER_Y + np.array([0.05, 0.0, 0.1, 0.5, -0.5])
    sigma = 20.0
    xi, _, di = MccKalmanFilter(model(), sigma, "izanloo").step(x, P, u, y)
    xl, _, dl = MccKalmanFilter(model(), sigma, "literal").step(x, P, u, y)
    # (13) literally: x_pred - Phi x_prev = Gamma u, normed with P_pred^-1.
    _, P_pred = prediction(x, P, u)
    d = GAMMA @ u
    d2 = float(d @ np.linalg.solve(P_pred, d))
    assert d2 > 0.0
    assert dl.mcc_weight / di.mcc_weight == pytest.approx(math.exp(d2 / (2.0 * sigma**2)), rel=1e-10)
    assert not np.allclose(xl, xi, rtol=0.0, atol=1e-9)


def test_literal_weight_is_capped_and_finite() -> None:
    u = np.array([0.1, 0.1, 2.0])
    f = MccKalmanFilter(model(), 1e-3, "literal")
    y = C @ (PHI @ X0 + GAMMA @ u)  # zero innovation: the numerator of (13) is 1, the denominator tiny
    x, P, diag = f.step(X0, P0 * 1e-4, u, y)
    assert diag.mcc_weight == pytest.approx(math.exp(DEFAULT_MAX_LOG_WEIGHT))
    assert np.isfinite(x).all() and np.isfinite(P).all()
    np.linalg.cholesky(P)


@pytest.mark.parametrize(
    ("denominator", "sigma", "e", "d", "expected"),
    [
        ("izanloo", 2.0, 3.0, 5.0, -9.0 / 8.0),
        ("literal", 2.0, 3.0, 5.0, (25.0 - 9.0) / 8.0),
        ("literal", 2.0, 3.0, 0.0, -9.0 / 8.0),
        ("literal", 1e-300, 1.0, 2.0, DEFAULT_MAX_LOG_WEIGHT),  # both terms overflow, drift larger
        ("literal", 1e-300, 2.0, 1.0, -math.inf),
        ("literal", 1e-300, 2.0, 2.0, 0.0),
        ("literal", 1.0, math.inf, math.inf, -math.inf),  # an infinite innovation is never trusted
        ("izanloo", 1e-300, 1.0, 0.0, -math.inf),
    ],
)
def test_log_weight_is_the_log_of_the_kernel_ratio(
    denominator: str, sigma: float, e: float, d: float, expected: float
) -> None:
    assert MccKalmanFilter(model(), sigma, denominator).log_weight(e, d) == pytest.approx(expected, rel=1e-12)


def test_tiny_sigma_ignores_the_measurement() -> None:
    u = np.array([0.02, 0.0, 0.1])
    x, P, diag = MccKalmanFilter(model(), 1e-300).step(X0, P0, u, HOVER_Y + 0.1)
    x_pred, P_pred = prediction(X0, P0, u)
    assert diag.mcc_weight == 0.0
    np.testing.assert_allclose(x, x_pred, rtol=1e-14)
    np.testing.assert_allclose(P, P_pred, rtol=1e-14)


# A hovering vehicle's process noise per 0.05 s step (the paper's Q, 5 m^2 per step on position,
# makes a 3 m outlier look ordinary to the gate: NIS about 3.5).
Q_HOVER = np.diag([1e-4, 1e-3] * 5)


def converged(f: KalmanFilter) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(4)
    x, P = X0.copy(), P0.copy()
    for _ in range(60):
        x, P, _ = f.step(x, P, np.zeros(3), HOVER_Y + rng.normal(0.0, [0.01, 0.01, 0.01, 0.02, 0.02]))
    return x, P


def test_zero_fix_outlier_moves_mcc_far_less_than_kf_and_the_gate_rejects_it() -> None:
    zero_fix = np.zeros(5)  # a failed Pozyx fix published as (0, 0) while the vehicle is at (3, 3)
    shifts = {}
    m = model(Q=Q_HOVER)
    for f in (KalmanFilter(m), MccKalmanFilter(m, CFG.sigma), GatedKalmanFilter(m, CFG.gate_probability)):
        x, P = converged(f)
        x_new, _, diag = f.step(x, P, np.zeros(3), zero_fix)
        shifts[f.kind] = float(np.hypot(x_new[X] - x[X], x_new[Y] - x[Y]))
        if f.kind == "gated_kf":
            assert not diag.accepted
            x_pred, _ = f.predict(x, P, np.zeros(3))
            np.testing.assert_array_equal(x_new, x_pred)
            assert diag.nis > scipy.stats.chi2.ppf(CFG.gate_probability, 5)
        if f.kind == "mcc_kf":
            assert diag.mcc_weight < 1e-6
    assert shifts["kf"] > 1.0
    assert shifts["mcc_kf"] < 0.01 * shifts["kf"]
    assert shifts["gated_kf"] < 0.01 * shifts["kf"]


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")  # inf * 0 inside R^-1 nu
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("channel", [0, 2, 3])
@pytest.mark.parametrize(
    "build",
    [
        lambda m: KalmanFilter(m),
        lambda m: MccKalmanFilter(m, CFG.sigma),
        lambda m: MccKalmanFilter(m, CFG.sigma, "literal"),
        lambda m: MccKalmanFilter(m, CFG.sigma, product_norm=True),
        lambda m: GatedKalmanFilter(m, CFG.gate_probability),
    ],
)
def test_every_filter_refuses_a_measurement_that_is_not_finite(build: object, channel: int, bad: float) -> None:
    f = build(model())  # type: ignore[operator]
    y = HOVER_Y.copy()
    y[channel] = bad
    u = np.array([0.01, -0.02, 0.1])
    x_new, P_new, diag = f.step(X0, P0, u, y)
    x_pred, P_pred = f.predict(X0, P0, u)
    assert not diag.accepted
    np.testing.assert_array_equal(x_new, x_pred)
    np.testing.assert_array_equal(P_new, P_pred)
    assert not math.isfinite(diag.nis)
    # The filter goes on with the next, finite measurement.
    _, _, after = f.step(x_new, P_new, u, HOVER_Y)
    assert after.accepted


def test_gate_threshold_is_the_chi_square_quantile_and_passes_ordinary_fixes() -> None:
    f = GatedKalmanFilter(model(), 0.99)
    assert f.threshold == pytest.approx(scipy.stats.chi2.ppf(0.99, 5), rel=1e-12)
    x, P = converged(f)
    _, _, diag = f.step(x, P, np.zeros(3), HOVER_Y + 0.001)
    assert diag.accepted


def test_psi_innovation_is_wrapped() -> None:
    x = X0.copy()
    x[PSI] = -3.1
    P = P0 * 0.01
    y = np.array([0.0, 0.0, 3.1, 3.0, 3.0])
    x_new, _, diag = KalmanFilter(model()).step(x, P, np.zeros(3), y)
    assert diag.innovation[2] == pytest.approx(6.2 - 2.0 * math.pi, abs=1e-12)
    # The update turns psi the short way, through -pi, not back across 0.
    assert -math.pi - 0.1 < x_new[PSI] < -3.1
    _, _, raw = KalmanFilter(model(wrap_indices=())).step(x, P, np.zeros(3), y)
    assert raw.innovation[2] == pytest.approx(6.2, abs=1e-12)


@pytest.mark.parametrize(
    ("angle", "wrapped"),
    [(math.pi, -math.pi), (-math.pi, -math.pi), (3 * math.pi, -math.pi), (0.5, 0.5), (-7.0, -7.0 + 2 * math.pi)],
)
def test_wrap_angle_maps_into_half_open_interval(angle: float, wrapped: float) -> None:
    w = wrap_angle(angle)
    assert w == pytest.approx(wrapped, abs=1e-12)
    assert -math.pi <= w < math.pi


def all_filters(sigma: float) -> list[KalmanFilter]:
    m = model()
    return [
        KalmanFilter(m),
        MccKalmanFilter(m, sigma, "izanloo"),
        MccKalmanFilter(m, sigma, "literal"),
        GatedKalmanFilter(m),
    ]


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    log_sigma=st.floats(-8.0, 8.0),
    n_steps=st.integers(1, 60),
    outlier_rate=st.sampled_from([0.0, 0.2, 0.8]),
    outlier_size=st.sampled_from([3.0, 1e3, 1e6]),
)
def test_covariance_stays_symmetric_positive_definite_and_finite(
    seed: int, log_sigma: float, n_steps: int, outlier_rate: float, outlier_size: float
) -> None:
    rng = np.random.default_rng(seed)
    filters = all_filters(10.0**log_sigma)
    beliefs = [(X0.copy(), P0.copy()) for _ in filters]
    for _ in range(n_steps):
        u = rng.uniform(-1.0, 1.0, 3) * np.array([0.1, 0.1, 2.0])
        noise = rng.normal(0.0, [0.02, 0.02, 0.02, 0.05, 0.05])
        outlier = rng.uniform() < outlier_rate
        zero_fix = rng.uniform() < 0.5
        y = HOVER_Y + noise
        if outlier:
            y[3:] = 0.0 if zero_fix else y[3:] + outlier_size * rng.choice([-1.0, 1.0], 2)
        for i, f in enumerate(filters):
            x, P, diag = f.step(*beliefs[i], u, y)
            assert np.isfinite(x).all(), f.kind
            assert np.isfinite(P).all(), f.kind
            assert np.max(np.abs(P - P.T)) <= 1e-12 * np.max(np.abs(P)), f.kind
            np.linalg.cholesky(P)  # raises unless positive definite
            assert math.isfinite(diag.mcc_weight) and diag.mcc_weight >= 0.0
            assert math.isfinite(diag.trace_p) and diag.trace_p > 0.0
            beliefs[i] = (x, P)


def test_make_filter_builds_each_kind() -> None:
    m = model()
    assert isinstance(make_filter("kf", m), KalmanFilter)
    mcc = make_filter("mcc_kf", m, sigma=2.0, denominator="literal")
    assert isinstance(mcc, MccKalmanFilter) and mcc.sigma == 2.0 and mcc.denominator == "literal"
    gated = make_filter("gated_kf", m, gate_probability=0.9)
    assert isinstance(gated, GatedKalmanFilter) and gated.gate_probability == 0.9
    with pytest.raises(ConfigError, match="kind"):
        make_filter("ukf", m)


def test_selection_matrix_with_irregular_rows_works_like_a_general_c() -> None:
    # Rows in another order than 0, 2, 4, ...: the filter must use index arrays, and agree with filterpy.
    order = [3, 0, 4, 1, 2]
    Cp, Rp = C[order], R[np.ix_(order, order)]
    f = KalmanFilter(model(C=Cp, R=Rp, wrap_indices=(order.index(2),)))
    ref = filterpy_kf(X0, P0, Rp)
    ref.H = Cp
    rng = np.random.default_rng(5)
    x, P = X0.copy(), P0.copy()
    for u, y in random_sequence(rng, 20):
        ref.predict(u.reshape(3, 1))
        ref.update(y[order].reshape(5, 1))
        x, P, _ = f.step(x, P, u, y[order])
    np.testing.assert_allclose(x, ref.x.ravel(), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(P, ref.P, rtol=1e-9, atol=1e-13)


@pytest.mark.parametrize(
    ("changes", "name"),
    [
        ({"Phi": np.ones((10, 9))}, "Phi"),
        ({"Phi": np.full((10, 10), np.nan)}, "Phi"),
        ({"Gamma": np.zeros((9, 3))}, "Gamma"),
        ({"Gamma": np.where(np.eye(10, 3) > 0, np.inf, 0.0)}, "Gamma"),
        ({"C": np.eye(5, 10) * 2.0}, "C"),
        ({"C": np.vstack([C[:4], C[:1]])}, "C"),
        ({"C": np.zeros((5, 9))}, "C"),
        ({"Q": np.diag([1.0] * 9 + [-1.0])}, "Q"),
        ({"Q": Q + np.triu(np.ones((10, 10)), 1)}, "Q"),
        ({"Q": np.eye(9)}, "Q"),
        ({"R": np.diag([1e-4, 1e-4, -1e-4, 1e-4, 1e-4])}, "R"),
        ({"R": np.diag([1e-4, 1e-4, 0.0, 1e-4, 1e-4])}, "R"),
        ({"R": np.diag([np.nan] * 5)}, "R"),
        ({"R": np.eye(4)}, "R"),
        ({"wrap_indices": (5,)}, "wrap_indices"),
        ({"wrap_indices": (2, 2)}, "wrap_indices"),
    ],
)
def test_bad_model_raises_config_error_naming_the_argument(changes: dict[str, object], name: str) -> None:
    with pytest.raises(ConfigError, match=rf"^{name} "):
        model(**changes)


@pytest.mark.parametrize(
    ("build", "name"),
    [
        (lambda m: MccKalmanFilter(m, 0.0), "sigma"),
        (lambda m: MccKalmanFilter(m, -1.0), "sigma"),
        (lambda m: MccKalmanFilter(m, math.nan), "sigma"),
        (lambda m: MccKalmanFilter(m, 1.0, "printed"), "denominator"),
        (lambda m: MccKalmanFilter(m, 1.0, "literal", math.inf), "max_log_weight"),
        (lambda m: GatedKalmanFilter(m, 1.0), "gate_probability"),
        (lambda m: GatedKalmanFilter(m, 0.0), "gate_probability"),
    ],
)
def test_bad_tuning_raises_config_error_naming_the_argument(build: object, name: str) -> None:
    with pytest.raises(ConfigError, match=rf"^{name} "):
        build(model())  # type: ignore[operator]


def test_state_validators_name_the_argument() -> None:
    with pytest.raises(ConfigError, match=r"^x0 "):
        as_vector("x0", np.ones(9), 10)
    with pytest.raises(ConfigError, match=r"^x0 "):
        as_vector("x0", [0.0] * 9 + [math.nan], 10)
    with pytest.raises(ConfigError, match=r"^P0 .*positive definite"):
        as_covariance("P0", -np.eye(10), 10)
    with pytest.raises(ConfigError, match=r"^P0 .*symmetric"):
        as_covariance("P0", np.eye(10) + np.triu(np.ones((10, 10)), 1), 10)
    with pytest.raises(ConfigError, match=r"^P0 "):
        as_covariance("P0", np.where(np.eye(10) > 0, math.inf, 0.0), 10)
    np.testing.assert_array_equal(as_covariance("P0", 4.0 * np.eye(10), 10), 4.0 * np.eye(10))
