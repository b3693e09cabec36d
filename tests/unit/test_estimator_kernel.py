"""The compiled estimator kernel (services/estimator/_kalman.c) against the numpy path of filters.py,
which is the reference (itself checked against filterpy and closed forms in test_estimator_filters.py).

Agreement is per step from the same belief, with errors measured against the scale of the arithmetic
(x: the largest magnitude among x, y and the result; P_ij: sqrt(P_pred,ii P_pred,jj); the MCC weight
in log space, where the kernel's exp amplifies the innovation's rounding by |log L|).
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest

from common.model import PSI
from services.estimator import filters
from services.estimator.filters import (
    KERNEL_AVAILABLE,
    NO_C_KERNEL_ENV,
    GatedKalmanFilter,
    KalmanFilter,
    LinearModel,
    MccKalmanFilter,
    StepDiagnostics,
    make_filter,
)
from tests.unit.paper_estimator import GAMMA, HOVER_Y, P0, PHI, X0, C, Q, R

needs_kernel = pytest.mark.skipif(
    not KERNEL_AVAILABLE,
    reason="services/estimator/_kalman.c is not built (`pip install -e .` needs a C compiler); "
    "the filters run their numpy path",
)
_kalman: Any = filters._kalman

TOL = 1e-12
MCC_CASES = [(d, s) for d in ("izanloo", "literal") for s in (1e-3, 0.1, 1.0, 3.0, 30.0, 1e3, 1e8)]


def model(**changes: object) -> LinearModel:
    args: dict[str, object] = {"Phi": PHI, "Gamma": GAMMA, "C": C, "Q": Q, "R": R}
    args.update(changes)
    return LinearModel(**args)  # type: ignore[arg-type]


def pair(monkeypatch: pytest.MonkeyPatch, factory: Callable[[], KalmanFilter]) -> tuple[KalmanFilter, KalmanFilter]:
    """(compiled, numpy) filters from one factory; the environment is read when a filter is built."""
    monkeypatch.delenv(NO_C_KERNEL_ENV, raising=False)
    compiled = factory()
    monkeypatch.setenv(NO_C_KERNEL_ENV, "1")
    reference = factory()
    monkeypatch.delenv(NO_C_KERNEL_ENV)
    assert (compiled.backend, reference.backend) == ("compiled", "numpy")
    return compiled, reference


def flight(rng: np.random.Generator, n: int, *, outliers: bool = True) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """(u, y) near hover: psi measured near +-pi a third of the time (its innovation wraps when the
    estimate sits on the other side), 5% zero fixes and 10% position outliers of 1 m to 1e6 m."""
    for _ in range(n):
        u = rng.uniform(-1.0, 1.0, 3) * np.array([0.1, 0.1, 2.0])
        y = HOVER_Y + rng.normal(0.0, [0.02, 0.02, 0.02, 0.05, 0.05])
        if rng.uniform() < 1.0 / 3.0:
            y[2] = rng.choice([-1.0, 1.0]) * (math.pi - abs(rng.normal(0.0, 0.05)))
        kind = rng.uniform()
        if outliers and kind < 0.05:
            y[3:] = 0.0
        elif outliers and kind < 0.15:
            y[3:] += 10.0 ** rng.uniform(0.0, 6.0) * rng.choice([-1.0, 1.0], 2)
        yield u, y


def scaled_error_x(actual: np.ndarray, desired: np.ndarray, *inputs: np.ndarray) -> float:
    scale = max(float(np.max(np.abs(a))) for a in (desired, *inputs))
    return float(np.max(np.abs(actual - desired))) / max(scale, 1e-300)


def scaled_error_p(actual: np.ndarray, desired: np.ndarray, P_pred: np.ndarray) -> float:
    d = np.sqrt(np.diag(P_pred))
    return float(np.max(np.abs(actual - desired) / np.outer(d, d)))


def log_weight_error(actual: float, desired: float) -> float:
    if desired < 1e-300 or actual < 1e-300:  # underflowed (or subnormal) on either path: both must have
        assert actual < 1e-300 and desired < 1e-300, (actual, desired)
        return 0.0
    return abs(math.log(actual) - math.log(desired)) / max(1.0, abs(math.log(desired)))


def compare_step(
    compiled: KalmanFilter, reference: KalmanFilter, x: np.ndarray, P: np.ndarray, u: np.ndarray, y: np.ndarray
) -> tuple[np.ndarray, np.ndarray, StepDiagnostics]:
    """One step of both from (x, P); asserts agreement and returns the numpy path's result."""
    xc, Pc, dc = compiled.step(x, P, u, y)
    xr, Pr, dr = reference.step(x, P, u, y)
    _, P_pred = reference.predict(x, P, u)
    assert dc.accepted == dr.accepted
    assert scaled_error_x(xc, xr, x, y) <= TOL
    assert scaled_error_p(Pc, Pr, P_pred) <= TOL
    assert np.array_equal(Pc, Pc.T)  # the kernel mirrors its upper triangle
    assert scaled_error_x(dc.innovation, dr.innovation, y, x) <= TOL
    assert dc.nis == pytest.approx(dr.nis, rel=TOL, abs=1e-300)
    assert log_weight_error(dc.mcc_weight, dr.mcc_weight) <= TOL
    assert abs(dc.trace_p - dr.trace_p) <= TOL * float(np.trace(P_pred))
    return xr, Pr, dr


def factory_for(kind: str, denominator: str = "izanloo", sigma: float = 3.0) -> Callable[[], KalmanFilter]:
    return lambda: make_filter(kind, model(), sigma=sigma, denominator=denominator)


@needs_kernel
@pytest.mark.parametrize(
    ("kind", "denominator", "sigma"),
    [("kf", "izanloo", 3.0), ("gated_kf", "izanloo", 3.0)] + [("mcc_kf", d, s) for d, s in MCC_CASES],
)
def test_paths_agree_step_by_step_over_a_long_flight_with_outliers(
    monkeypatch: pytest.MonkeyPatch, kind: str, denominator: str, sigma: float
) -> None:
    compiled, reference = pair(monkeypatch, factory_for(kind, denominator, sigma))
    rng = np.random.default_rng(zlib.crc32(f"{kind} {denominator} {sigma}".encode()))
    x, P = X0.copy(), P0.copy()
    wrapped = rejected = 0
    weights = []
    for u, y in flight(rng, 1000):
        x_pred, _ = reference.predict(x, P, u)
        wrapped += abs(y[2] - x_pred[PSI]) > math.pi
        x, P, diag = compare_step(compiled, reference, x, P, u, y)
        rejected += not diag.accepted
        weights.append(diag.mcc_weight)
    assert wrapped > 10  # the data did exercise the psi wrap
    if kind == "gated_kf":
        assert 10 < rejected < 900
    if kind == "mcc_kf" and 3.0 <= sigma <= 1e3:
        assert min(weights) < 1e-6 and max(weights) > 0.5  # the kernel both trusted and rejected


@needs_kernel
@pytest.mark.parametrize(
    ("kind", "denominator", "sigma"),
    [("kf", "izanloo", 3.0), ("gated_kf", "izanloo", 3.0), ("mcc_kf", "izanloo", 3.0), ("mcc_kf", "literal", 1.0)],
)
def test_separately_evolved_paths_stay_together(
    monkeypatch: pytest.MonkeyPatch, kind: str, denominator: str, sigma: float
) -> None:
    compiled, reference = pair(monkeypatch, factory_for(kind, denominator, sigma))
    rng = np.random.default_rng(7)
    xc, Pc, xr, Pr = X0.copy(), P0.copy(), X0.copy(), P0.copy()
    for u, y in flight(rng, 1000):
        xc, Pc, dc = compiled.step(xc, Pc, u, y)
        xr, Pr, dr = reference.step(xr, Pr, u, y)
        assert dc.accepted == dr.accepted
        # Rounding of one path is not that of the other, and the weight feeds back through x: looser.
        assert scaled_error_x(xc, xr, np.ones(1)) <= 1e-10
        assert scaled_error_p(Pc, Pr, Pr) <= 1e-10


@needs_kernel
def test_paths_agree_on_a_general_model(monkeypatch: pytest.MonkeyPatch) -> None:
    # 7 states, 2 inputs, 3 measurements in irregular order, full R, an angle channel, Phi dense.
    rng = np.random.default_rng(11)
    n, m = 7, 2
    Phi = np.eye(n) + 0.05 * rng.normal(size=(n, n))
    Phi /= 1.01 * np.max(np.abs(np.linalg.eigvals(Phi)))  # stable: P stays bounded through gated-out fixes
    Gamma = rng.normal(size=(n, m))
    Cg = np.eye(n)[[5, 0, 3]]
    A = rng.normal(size=(n, n))
    Qg = 0.01 * A @ A.T
    B = rng.normal(size=(3, 3))
    Rg = 0.01 * (B @ B.T + 0.5 * np.eye(3))
    general = LinearModel(Phi, Gamma, Cg, Qg, Rg, wrap_indices=(1,))
    for build in (
        lambda: KalmanFilter(general),
        lambda: GatedKalmanFilter(general, 0.9),
        lambda: MccKalmanFilter(general, 2.0, "izanloo"),
        lambda: MccKalmanFilter(general, 2.0, "literal"),
    ):
        compiled, reference = pair(monkeypatch, build)
        x, P = np.zeros(n), np.eye(n)
        for _ in range(300):
            u = rng.normal(size=m)
            y = Cg @ x + rng.normal(0.0, 0.3, 3)
            y[1] = rng.uniform(-math.pi, math.pi)
            if rng.uniform() < 0.1:
                y[0] += 1e4
            x, P, _ = compare_step(compiled, reference, x, P, u, y)


@needs_kernel
def test_largest_model_runs_compiled_and_a_larger_one_falls_back_to_numpy(monkeypatch: pytest.MonkeyPatch) -> None:
    def big(n: int) -> LinearModel:
        return LinearModel(np.eye(n), np.ones((n, 1)), np.eye(n)[:3], np.eye(n), np.eye(3), wrap_indices=())

    limit = _kalman.MAX_DIM
    compiled, reference = pair(monkeypatch, lambda: MccKalmanFilter(big(limit), 2.0))
    compare_step(compiled, reference, np.zeros(limit), np.eye(limit), np.ones(1), np.ones(3))
    monkeypatch.delenv(NO_C_KERNEL_ENV, raising=False)
    assert KalmanFilter(big(limit + 1)).backend == "numpy"


@needs_kernel
@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")  # numpy's ||nu||^2 of a 1e200 offset
@pytest.mark.parametrize(
    ("denominator", "sigma", "u", "y_offset", "P_scale", "expected"),
    [
        ("izanloo", 1e-300, (0.02, 0.0, 0.1), 0.1, 1.0, 0.0),  # the kernel underflows: K = 0
        ("literal", 1e-300, (0.1, 0.1, 2.0), 0.1, 1.0, None),  # both terms of the log ratio overflow
        ("literal", 1e-3, (0.1, 0.1, 2.0), 0.0, 1e-4, 1e6),  # zero innovation: the cap
        ("izanloo", 1.0, (0.0, 0.0, 0.0), 1e200, 1.0, 0.0),  # ||nu||_{R^-1} overflows to inf: L = 0
        ("literal", 1.0, (0.1, 0.1, 2.0), 1e200, 1.0, 0.0),
        ("izanloo", 1e200, (0.1, 0.1, 2.0), 0.1, 1.0, 1.0),  # (e / sigma)^2 underflows: L == 1
    ],
)
def test_edge_weights_are_the_same_on_both_paths(
    monkeypatch: pytest.MonkeyPatch,
    denominator: str,
    sigma: float,
    u: tuple[float, ...],
    y_offset: float,
    P_scale: float,
    expected: float | None,
) -> None:
    compiled, reference = pair(monkeypatch, lambda: MccKalmanFilter(model(), sigma, denominator))
    u_arr = np.array(u)
    P = P0 * P_scale
    x_pred, _ = reference.predict(X0, P, u_arr)
    y = C @ x_pred + y_offset
    xc, Pc, dc = compiled.step(X0, P, u_arr, y)
    xr, Pr, dr = reference.step(X0, P, u_arr, y)
    assert dc.mcc_weight == dr.mcc_weight
    if expected is not None:
        assert dr.mcc_weight == pytest.approx(expected, rel=1e-12)
    assert np.isfinite(xc).all() and np.isfinite(Pc).all()
    np.testing.assert_allclose(xc, xr, rtol=TOL, atol=TOL * float(np.max(np.abs(xr))))
    np.testing.assert_allclose(Pc, Pr, rtol=TOL, atol=TOL * float(np.max(np.abs(Pr))))


@needs_kernel
def test_compiled_mcc_with_weight_one_is_the_compiled_kf_bit_for_bit(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(NO_C_KERNEL_ENV, raising=False)
    kf, mcc = KalmanFilter(model()), MccKalmanFilter(model(), 1e200)
    assert kf.backend == mcc.backend == "compiled"
    xk, Pk, xm, Pm = X0.copy(), P0.copy(), X0.copy(), P0.copy()
    for u, y in flight(np.random.default_rng(3), 50, outliers=False):
        xk, Pk, _ = kf.step(xk, Pk, u, y)
        xm, Pm, diag = mcc.step(xm, Pm, u, y)
        assert diag.mcc_weight == 1.0
    np.testing.assert_array_equal(xm, xk)
    np.testing.assert_array_equal(Pm, Pk)


@needs_kernel
def test_predict_paths_agree_and_a_rejected_gated_step_is_the_prediction(monkeypatch: pytest.MonkeyPatch) -> None:
    compiled, reference = pair(monkeypatch, lambda: GatedKalmanFilter(model(), 0.99))
    u = np.array([0.05, -0.03, 1.0])
    xc, Pc = compiled.predict(X0, P0, u)
    xr, Pr = reference.predict(X0, P0, u)
    np.testing.assert_allclose(xc, xr, rtol=TOL)
    np.testing.assert_allclose(Pc, Pr, rtol=TOL, atol=TOL * float(np.max(Pr)))
    x_new, P_new, diag = compiled.step(X0, P0 * 1e-4, u, HOVER_Y + 1e3)
    assert not diag.accepted
    x_pred, P_pred = compiled.predict(X0, P0 * 1e-4, u)
    np.testing.assert_array_equal(x_new, x_pred)
    np.testing.assert_array_equal(P_new, P_pred)


@needs_kernel
def test_a_nan_measurement_is_gated_out_on_both_paths(monkeypatch: pytest.MonkeyPatch) -> None:
    compiled, reference = pair(monkeypatch, lambda: GatedKalmanFilter(model()))
    y = HOVER_Y.copy()
    y[3] = math.nan
    u = np.array([0.05, 0.0, 0.5])
    for f in (compiled, reference):
        x, P, diag = f.step(X0, P0, u, y)
        assert not diag.accepted and math.isnan(diag.nis)
        x_pred, P_pred = f.predict(X0, P0, u)
        np.testing.assert_array_equal(x, x_pred)
        np.testing.assert_array_equal(P, P_pred)


@needs_kernel
@pytest.mark.parametrize(
    ("build", "P_change", "message"),
    [
        (lambda: KalmanFilter(model()), -10.0, "innovation covariance S"),
        (lambda: GatedKalmanFilter(model()), -10.0, "innovation covariance S"),
        (lambda: MccKalmanFilter(model(), 3.0), -10.0, "innovation covariance S"),
        (lambda: MccKalmanFilter(model(), 3.0, "literal"), -100.0, "P_pred"),  # S stays definite
    ],
)
def test_indefinite_covariance_raises_linalg_error_on_both_paths(
    monkeypatch: pytest.MonkeyPatch, build: Callable[[], KalmanFilter], P_change: float, message: str
) -> None:
    compiled, reference = pair(monkeypatch, build)
    P = P0.copy()
    if message == "P_pred":
        P[1, 1] = P_change  # phi_dot, not measured
    else:
        P *= P_change
    u, y = np.array([0.1, 0.1, 1.0]), HOVER_Y
    for f in (compiled, reference):
        with pytest.raises(np.linalg.LinAlgError, match=rf"^{message} is not positive definite"):
            f.step(X0, P, u, y)


@needs_kernel
def test_compiled_step_converts_lists_views_and_integers_like_numpy(monkeypatch: pytest.MonkeyPatch) -> None:
    compiled: Any
    compiled, reference = pair(monkeypatch, lambda: MccKalmanFilter(model(), 3.0))
    P = np.asfortranarray(P0 + 0.01)
    y = [0, 0, 0, 3, 2]  # integers in a list
    xc, Pc, dc = compiled.step(np.repeat(X0, 2)[::2], P, [0.1, 0.0, 0.5], y)  # a strided view
    xr, Pr, dr = reference.step(X0, np.ascontiguousarray(P), np.array([0.1, 0.0, 0.5]), np.array(y, dtype=float))
    np.testing.assert_allclose(xc, xr, rtol=TOL)
    np.testing.assert_allclose(Pc, Pr, rtol=TOL, atol=TOL * float(np.max(Pr)))
    assert log_weight_error(dc.mcc_weight, dr.mcc_weight) <= TOL
    xp, _ = compiled.predict(X0.tolist(), P, [0, 0, 1])
    np.testing.assert_allclose(xp, reference.predict(X0, P0 + 0.01, np.array([0.0, 0.0, 1.0]))[0], rtol=TOL)


def test_environment_is_read_when_a_filter_is_built(monkeypatch: pytest.MonkeyPatch) -> None:
    expected = "compiled" if KERNEL_AVAILABLE else "numpy"
    monkeypatch.setenv(NO_C_KERNEL_ENV, "1")
    forced = MccKalmanFilter(model(), 3.0)
    monkeypatch.setenv(NO_C_KERNEL_ENV, "0")
    assert GatedKalmanFilter(model()).backend == expected
    monkeypatch.delenv(NO_C_KERNEL_ENV)
    assert KalmanFilter(model()).backend == expected
    assert forced.backend == "numpy"  # unchanged by the later environment


def test_without_the_kernel_every_filter_uses_numpy(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(filters, "KERNEL_AVAILABLE", False)
    monkeypatch.setattr(filters, "_kalman", None)
    monkeypatch.delenv(NO_C_KERNEL_ENV, raising=False)
    for f in (KalmanFilter(model()), MccKalmanFilter(model(), 3.0, "literal"), GatedKalmanFilter(model())):
        assert f.backend == "numpy"
        x, P, diag = f.step(X0, P0, np.zeros(3), HOVER_Y)
        assert diag.accepted and np.isfinite(x).all()
        np.linalg.cholesky(P)


# The raw kernel: argument checking and buffers.

N, NU, NY = 10, 3, 5


def raw_args(**changes: object) -> list[object]:
    """Valid arguments of _kalman.step for an MCC-KF step, with `changes` by name."""
    args: dict[str, object] = {
        "Phi": np.ascontiguousarray(PHI),
        "Gamma": np.ascontiguousarray(GAMMA),
        "Q": Q.copy(),
        "R": R.copy(),
        "measured": np.array([0, 2, 4, 6, 8], dtype=np.int64),
        "wrap": np.array([2], dtype=np.int64),
        "kind": "mcc_kf",
        "sigma": 3.0,
        "denominator": "literal",
        "max_log_weight": math.log(1e6),
        "gate_threshold": math.inf,
        "x": X0.copy(),
        "P": P0.copy(),
        "u": np.array([0.1, -0.1, 0.5]),
        "y": HOVER_Y + 0.1,
        "x_out": np.empty(N),
        "P_out": np.empty((N, N)),
        "innovation_out": np.empty(NY),
    }
    for name, value in changes.items():
        assert name in args, name
        args[name] = value
    return list(args.values())


@needs_kernel
def test_raw_kernel_writes_what_the_filter_returns(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(NO_C_KERNEL_ENV, raising=False)
    args = raw_args()
    nis, weight, trace_p, accepted = _kalman.step(*args)
    u, y = np.asarray(args[13]), np.asarray(args[14])
    x, P, diag = MccKalmanFilter(model(), 3.0, "literal").step(X0, P0, u, y)
    np.testing.assert_array_equal(args[15], x)
    np.testing.assert_array_equal(args[16], P)
    np.testing.assert_array_equal(args[17], diag.innovation)
    assert (nis, weight, trace_p, accepted) == (diag.nis, diag.mcc_weight, diag.trace_p, diag.accepted)


@needs_kernel
def test_raw_kernel_outputs_may_alias_its_inputs_and_stay_untouched_on_error() -> None:
    separate = raw_args()
    _kalman.step(*separate)
    x, P = X0.copy(), P0.copy()
    _kalman.step(*raw_args(x=x, P=P, x_out=x, P_out=P))
    np.testing.assert_array_equal(x, separate[15])
    np.testing.assert_array_equal(P, separate[16])
    bad = raw_args(P=-P0, kind="kf")
    out = bad[15]
    out[...] = 7.0  # type: ignore[index]
    with pytest.raises(_kalman.NotPositiveDefiniteError, match="innovation covariance S"):
        _kalman.step(*bad)
    np.testing.assert_array_equal(out, 7.0)


@needs_kernel
@pytest.mark.parametrize(
    ("name", "value"),
    [
        ("Phi", np.eye(N)[:9]),
        ("Gamma", np.zeros((N, 2))),
        ("Q", np.eye(N + 1)),
        ("R", np.eye(NY - 1)),
        ("P", np.eye(N)[:, :9].copy()),
        ("x_out", np.empty(N - 1)),
        ("P_out", np.empty((N, N + 1))),
        ("innovation_out", np.empty(NY + 1)),
        ("measured", np.array([0, 2, 4, 6], dtype=np.int64)),
        ("measured", np.array([0, 2, 4, 6, 10], dtype=np.int64)),
        ("measured", np.array([0, 2, 4, 6, 6], dtype=np.int64)),
        ("wrap", np.array([5], dtype=np.int64)),
        ("wrap", np.arange(6, dtype=np.int64)),
        ("x", np.empty(0)),
        ("y", np.empty(0)),
        ("u", np.empty(17)),
        ("kind", "ukf"),
        ("denominator", "printed"),
    ],
)
def test_raw_kernel_rejects_wrong_sizes_and_values_naming_the_argument(name: str, value: object) -> None:
    with pytest.raises(ValueError, match=rf"^{name} "):
        _kalman.step(*raw_args(**{name: value}))


@needs_kernel
@pytest.mark.parametrize(
    ("name", "value"),
    [
        ("P", P0.astype(np.float32)),
        ("P", np.asfortranarray(P0 + np.triu(np.ones((N, N))))),
        ("x", X0.astype(np.int64)),
        ("y", HOVER_Y.tolist()),
        ("measured", np.array([0, 2, 4, 6, 8], dtype=np.int32)),
        ("x_out", np.empty(N)[::-1]),
        ("sigma", "3"),
    ],
)
def test_raw_kernel_rejects_wrong_types_naming_the_argument(name: str, value: object) -> None:
    with pytest.raises(TypeError, match=rf"^{name} "):
        _kalman.step(*raw_args(**{name: value}))


@needs_kernel
def test_raw_kernel_refuses_read_only_outputs_and_a_wrong_argument_count() -> None:
    frozen = np.empty(N)
    frozen.flags.writeable = False
    with pytest.raises(TypeError, match=r"^x_out must be a C-contiguous, writable float64 buffer"):
        _kalman.step(*raw_args(x_out=frozen))
    with pytest.raises(TypeError, match="18 positional arguments"):
        _kalman.step(*raw_args()[:-1])
    with pytest.raises(ValueError, match=r"^P_out "):
        _kalman.predict(PHI.copy(), GAMMA.copy(), Q, X0, P0, np.zeros(3), np.empty(N), np.empty(N))
