"""EstimatorCore against filterpy and closed forms: model wiring, missed fixes, switching, reset."""

from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter as FilterpyKF

from tests.unit.paper_estimator import GAMMA, HOVER_Y, P0, PHI, X0, C, H, Q, R
from uwbquad.common.config import EstimatorConfig, with_overrides
from uwbquad.common.errors import ConfigError
from uwbquad.common.model import MEASURED, VehicleParams, discrete_model
from uwbquad.common.model import X as XI
from uwbquad.common.model import Y as YI
from uwbquad.services.estimator.core import MAX_COAST_STEPS, EstimatorCore
from uwbquad.services.estimator.filters import GatedKalmanFilter

# Filtering from x0 on the first step, as the paper does, so the filter can be compared step by step.
CFG = EstimatorConfig(init_from_first_fix=False)


def filterpy_kf(x: np.ndarray = X0, P: np.ndarray = P0, R_used: np.ndarray = R) -> FilterpyKF:
    f = FilterpyKF(dim_x=10, dim_z=5, dim_u=3)
    f.F, f.B, f.H, f.Q, f.R = PHI.copy(), GAMMA.copy(), C.copy(), Q.copy(), R_used.copy()
    f.x = x.reshape(10, 1).copy()
    f.P = P.copy()
    return f


def inputs(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    u = rng.uniform(-1.0, 1.0, 3) * np.array([0.1, 0.1, 2.0])
    y = HOVER_Y + rng.normal(0.0, [0.01, 0.01, 0.01, 0.03, 0.03])
    return u, y


def test_core_builds_the_paper_model_from_the_config() -> None:
    core = EstimatorCore(CFG)
    np.testing.assert_array_equal(core.model.Phi, PHI)
    np.testing.assert_array_equal(core.model.Gamma, GAMMA)
    np.testing.assert_array_equal(core.model.C, C)
    np.testing.assert_array_equal(core.model.Q, Q)
    np.testing.assert_array_equal(core.model.R, R)
    np.testing.assert_array_equal(core.state, X0)
    np.testing.assert_array_equal(core.covariance, P0)
    assert core.model.wrap_indices == (2,)
    assert core.kind == CFG.kind and core.sigma == CFG.sigma
    assert core.period == pytest.approx(0.05)


def test_core_uses_the_vehicle_it_is_given() -> None:
    heavy = VehicleParams(g=9.0)
    core = EstimatorCore(CFG, heavy)
    np.testing.assert_allclose(core.model.Phi, discrete_model(H, heavy)[0])
    assert not np.allclose(core.model.Phi, PHI)


def test_kf_core_matches_filterpy_over_a_flight() -> None:
    core = EstimatorCore(with_overrides(CFG, kind="kf"))
    ref = filterpy_kf()
    rng = np.random.default_rng(10)
    for k in range(100):
        u, y = inputs(rng)
        out = core.step(k * H, u, y)
        ref.predict(u.reshape(3, 1))
        ref.update(y.reshape(5, 1))
        assert out.kind == "kf" and out.coasted == 0 and out.t == k * H
        np.testing.assert_allclose(out.state, ref.x.ravel(), rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(out.covariance, ref.P, rtol=1e-9, atol=1e-13)


def test_missed_fixes_are_predicted_through() -> None:
    core = EstimatorCore(with_overrides(CFG, kind="kf"))
    ref = filterpy_kf()
    u = np.array([0.02, -0.01, 0.3])
    core.step(0.0, u, HOVER_Y)
    ref.predict(u.reshape(3, 1))
    ref.update(HOVER_Y.reshape(5, 1))
    # Next fix four periods later (three lost, a little stamp jitter): three extra predictions first.
    out = core.step(4 * H + 0.004, u, HOVER_Y + 0.01)
    for _ in range(4):
        ref.predict(u.reshape(3, 1))
    ref.update((HOVER_Y + 0.01).reshape(5, 1))
    assert out.coasted == 3
    np.testing.assert_allclose(out.state, ref.x.ravel(), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(out.covariance, ref.P, rtol=1e-9)


def test_a_long_gap_is_capped_and_restarts_the_time_base() -> None:
    core = EstimatorCore(with_overrides(CFG, kind="kf"))
    u = np.zeros(3)
    core.step(0.0, u, HOVER_Y)
    out = core.step(1000 * H, u, HOVER_Y)
    assert out.coasted == MAX_COAST_STEPS
    assert core.last_time == 1000 * H
    assert core.step(1001 * H, u, HOVER_Y).coasted == 0
    assert np.isfinite(out.covariance).all()


def test_predict_only_advances_without_a_fix() -> None:
    core = EstimatorCore(with_overrides(CFG, kind="mcc_kf"))
    ref = filterpy_kf()
    u = np.array([0.05, 0.0, -0.5])
    out = core.predict_only(0.0, u)
    ref.predict(u.reshape(3, 1))
    np.testing.assert_allclose(out.state, ref.x.ravel(), rtol=1e-12)
    np.testing.assert_allclose(out.covariance, ref.P, rtol=1e-12)
    assert not out.diagnostics.accepted
    assert out.diagnostics.trace_p == pytest.approx(np.trace(ref.P))
    out = core.predict_only(3 * H, u)  # two periods skipped
    for _ in range(3):
        ref.predict(u.reshape(3, 1))
    assert out.coasted == 2
    np.testing.assert_allclose(out.state, ref.x.ravel(), rtol=1e-12)


def test_set_kind_keeps_the_belief_and_the_next_step_uses_the_new_filter() -> None:
    core = EstimatorCore(with_overrides(CFG, kind="kf"))
    rng = np.random.default_rng(11)
    for k in range(10):
        core.step(k * H, *inputs(rng))
    x, P = core.state, core.covariance
    sigma = 40.0
    core.set_kind("mcc_kf", sigma)
    assert core.kind == "mcc_kf" and core.sigma == sigma
    np.testing.assert_array_equal(core.state, x)
    np.testing.assert_array_equal(core.covariance, P)
    u, y = inputs(rng)
    out = core.step(10 * H, u, y)
    # The MCC-KF state is that of a KF with R / L, L from the closed form of (13).
    nu = y - C @ (PHI @ x + GAMMA @ u)
    L = math.exp(-float(nu @ np.linalg.solve(R, nu)) / (2.0 * sigma**2))
    assert 0.0 < L < 1.0
    assert out.diagnostics.mcc_weight == pytest.approx(L, rel=1e-10)
    ref = filterpy_kf(x, P, R / L)
    ref.predict(u.reshape(3, 1))
    ref.update(y.reshape(5, 1))
    np.testing.assert_allclose(out.state, ref.x.ravel(), rtol=1e-10, atol=1e-12)
    core.set_kind("gated_kf")
    assert core.kind == "gated_kf" and core.sigma == sigma


def test_reset_returns_to_the_initial_belief_and_keeps_the_kind() -> None:
    core = EstimatorCore(CFG)
    rng = np.random.default_rng(12)
    for k in range(5):
        core.step(k * H, *inputs(rng))
    core.set_kind("gated_kf")
    core.reset()
    np.testing.assert_array_equal(core.state, X0)
    np.testing.assert_array_equal(core.covariance, P0)
    assert core.last_time is None and core.kind == "gated_kf"
    # Time may start again from anywhere, earlier included.
    assert core.step(0.0, np.zeros(3), HOVER_Y).coasted == 0


def test_config_selects_denominator_and_gate() -> None:
    literal = EstimatorCore(with_overrides(CFG, kind="mcc_kf", mcc_denominator="literal", sigma=0.5))
    izanloo = EstimatorCore(with_overrides(CFG, kind="mcc_kf", mcc_denominator="izanloo", sigma=0.5))
    u = np.array([0.1, -0.1, 2.0])
    y = C @ (PHI @ X0 + GAMMA @ u) + 0.001
    assert literal.step(0.0, u, y).diagnostics.mcc_weight > izanloo.step(0.0, u, y).diagnostics.mcc_weight
    gated = EstimatorCore(with_overrides(CFG, kind="gated_kf", gate_probability=0.5))
    assert gated.step(0.0, np.zeros(3), HOVER_Y + 100.0).diagnostics.accepted is False


def test_the_gated_kf_runs_on_its_own_process_noise_and_the_others_on_the_papers() -> None:
    q_gated = tuple(1e-3 * (k + 1) for k in range(10))
    core = EstimatorCore(with_overrides(CFG, kind="gated_kf", gated_process_noise=q_gated))
    np.testing.assert_array_equal(core.gated_model.Q, np.diag(q_gated))
    np.testing.assert_array_equal(core.model.Q, Q)
    u = np.array([0.02, -0.01, 0.3])
    expected_x, expected_P, _ = GatedKalmanFilter(core.gated_model, CFG.gate_probability).step(X0, P0, u, HOVER_Y)
    out = core.step(0.0, u, HOVER_Y)
    np.testing.assert_array_equal(out.state, expected_x)
    np.testing.assert_array_equal(out.covariance, expected_P)
    # Switched to the KF at run time, the next step predicts with the paper's Q.
    core.set_kind("kf")
    P = core.covariance
    np.testing.assert_array_equal(core.predict_only(H, u).covariance, PHI @ P @ PHI.T + Q)


def test_config_selects_the_product_reading_of_the_eq_13_norm() -> None:
    product = EstimatorCore(with_overrides(CFG, kind="mcc_kf", mcc_product_norm=True))
    mahalanobis = EstimatorCore(with_overrides(CFG, kind="mcc_kf"))
    y = C @ (PHI @ X0) + np.array([0.0, 0.0, 0.0, 0.01, 0.0])  # 1 cm off in x
    e2 = {name: core.step(0.0, np.zeros(3), y).diagnostics.nis
          for name, core in (("product", product), ("mahalanobis", mahalanobis))}
    r_xy = CFG.measurement_noise[3]
    assert e2["product"] == pytest.approx(0.01**2 / r_xy**2, rel=1e-9)
    assert e2["mahalanobis"] == pytest.approx(0.01**2 / r_xy, rel=1e-9)


def test_returned_arrays_are_copies() -> None:
    core = EstimatorCore(CFG)
    out = core.step(0.0, np.zeros(3), HOVER_Y)
    out.state[:] = 99.0
    out.covariance[:] = 99.0
    assert not np.any(core.state == 99.0)
    assert not np.any(core.covariance == 99.0)


@pytest.mark.parametrize(
    ("call", "name"),
    [
        (lambda c: c.step(0.0, np.zeros(3), np.zeros(4)), "y"),
        (lambda c: c.step(0.0, np.zeros(3), np.array([0.0, 0.0, np.nan, 0.0, 0.0])), "y"),
        (lambda c: c.step(0.0, np.zeros(2), HOVER_Y), "u"),
        (lambda c: c.step(0.0, np.array([0.0, np.inf, 0.0]), HOVER_Y), "u"),
        (lambda c: c.step(math.nan, np.zeros(3), HOVER_Y), "t"),
        (lambda c: c.predict_only(math.inf, np.zeros(3)), "t"),
        (lambda c: c.set_kind("ekf"), "kind"),
        (lambda c: c.set_kind("mcc_kf", -1.0), "sigma"),
        (lambda c: c.set_kind("mcc_kf", 0.0), "sigma"),
        (lambda c: c.set_kind("kf", -1.0), "sigma"),
    ],
)
def test_bad_inputs_raise_config_error_naming_the_argument(call: object, name: str) -> None:
    core = EstimatorCore(CFG)
    with pytest.raises(ConfigError, match=rf"^{name} "):
        call(core)  # type: ignore[operator]


def test_time_running_backwards_is_refused() -> None:
    core = EstimatorCore(CFG)
    core.step(1.0, np.zeros(3), HOVER_Y)
    with pytest.raises(ConfigError, match=r"^t = 0\.5 s is earlier"):
        core.step(0.5, np.zeros(3), HOVER_Y)


def test_negative_max_coast_steps_is_refused() -> None:
    with pytest.raises(ConfigError, match=r"^max_coast_steps "):
        EstimatorCore(CFG, max_coast_steps=-1)


def test_failed_set_kind_keeps_the_running_filter() -> None:
    core = EstimatorCore(with_overrides(CFG, kind="kf"))
    with pytest.raises(ConfigError):
        core.set_kind("mcc_kf", math.nan)
    assert core.kind == "kf" and core.sigma == CFG.sigma


def fix(x: float, y: float) -> np.ndarray:
    """y = [phi, theta, psi, x, y] of a level vehicle at heading 0 with its fix at (x, y) m."""
    return np.array([0.0, 0.0, 0.0, x, y])


def test_a_validated_fix_initialises_the_measured_channels_instead_of_filtering() -> None:
    core = EstimatorCore(EstimatorConfig(kind="mcc_kf"))
    assert not core.initialised
    y = np.array([0.01, -0.02, 0.3, 2.0, 4.0])
    assert core.step(0.0, np.zeros(3), y) is None  # one fix alone does not start the filter
    out = core.step(H, np.zeros(3), y)
    assert out is not None and out.initialised and core.initialised
    np.testing.assert_array_equal(out.state[list(MEASURED)], y)
    np.testing.assert_array_equal(out.covariance, CFG.p0 * np.eye(10))
    # The next step filters as usual.
    nxt = core.step(2 * H, np.zeros(3), y)
    assert nxt is not None and not nxt.initialised


@pytest.mark.parametrize(
    "fixes",
    [
        [(fix(0.0, 0.0), True), (fix(3.0, 3.0), False)],                       # a failed fix, then one real
        [(fix(3.0, 3.0), True), (fix(3.0, 3.0), False)],                       # failed fixes never count
        [(fix(3.0, 3.0), False), (fix(3.0, 3.0), True)],
        [(fix(1.5, 1.5), False), (fix(3.0, 3.0), False)],                      # 2.1 m apart
        [(fix(3.0, 3.0), False), (fix(0.0, 0.0), True), (fix(3.0, 3.0), False)],  # a failure between
    ],
)
def test_the_start_waits_for_two_agreeing_real_fixes(fixes: list[tuple[np.ndarray, bool]]) -> None:
    core = EstimatorCore(EstimatorConfig(kind="mcc_kf"))
    for k, (y, failed) in enumerate(fixes):
        assert core.step(k * H, np.zeros(3), y, failed=failed) is None
    assert not core.initialised
    # Then two real fixes that agree (0.1 m), far from all of the above: the second starts the filter.
    n = len(fixes)
    assert core.step(n * H, np.zeros(3), fix(2.0, 4.0)) is None
    out = core.step((n + 1) * H, np.zeros(3), fix(2.1, 4.0))
    assert out is not None and out.initialised
    assert (out.state[XI], out.state[YI]) == (2.1, 4.0)


def test_agreement_is_within_half_a_metre() -> None:
    core = EstimatorCore(EstimatorConfig(kind="mcc_kf"))
    core.step(0.0, np.zeros(3), fix(3.0, 3.0))
    assert core.step(H, np.zeros(3), fix(3.0, 3.51)) is None
    assert core.step(2 * H, np.zeros(3), fix(3.0, 3.01)) is not None  # 0.5 m from (3, 3.51)


def test_reset_waits_again_for_a_validated_fix() -> None:
    core = EstimatorCore(EstimatorConfig(kind="mcc_kf"))
    core.step(0.0, np.zeros(3), fix(3.0, 3.0))
    assert core.step(H, np.zeros(3), fix(3.0, 3.0)) is not None
    core.reset()
    # The fix before the reset does not count: a new pair is needed.
    assert core.step(1.0, np.zeros(3), fix(3.0, 3.0)) is None
    out = core.step(1.0 + H, np.zeros(3), fix(3.0, 2.7))
    assert out is not None and out.initialised
    assert (out.state[XI], out.state[YI]) == (3.0, 2.7)


def test_a_locked_out_mcc_kf_reinitialises_at_the_fix_after_relock_after_steps() -> None:
    # Started at (3, 3) while every fix says (2, 4): the innovation is ~60 in R^-1 units, so L_k ~ 0.
    cfg = EstimatorConfig(kind="mcc_kf", sigma=3.0, init_from_first_fix=False, relock_after=5,
                          process_noise=(1e-6,) * 10)
    core = EstimatorCore(cfg)
    y = np.array([0.0, 0.0, 0.0, 2.0, 4.0])
    weights = []
    for k in range(5):
        out = core.step(k * H, np.zeros(3), y)
        weights.append(out.diagnostics.mcc_weight)
    assert max(weights[:4]) < 1e-3
    assert out.initialised and core.relocks == 1
    assert abs(out.state[XI] - 2.0) < 1e-12 and abs(out.state[YI] - 4.0) < 1e-12


def test_relock_is_off_with_zero() -> None:
    # weight_timeout 0: the position failsafe would otherwise take the locked-out filter back too.
    cfg = EstimatorConfig(kind="mcc_kf", sigma=3.0, init_from_first_fix=False, relock_after=0,
                          process_noise=(1e-6,) * 10, weight_timeout=0.0)
    core = EstimatorCore(cfg)
    for k in range(50):
        out = core.step(k * H, np.zeros(3), np.array([0.0, 0.0, 0.0, 2.0, 4.0]))
    assert core.relocks == 0 and abs(out.state[XI] - 3.0) < 0.05


def locked_out_core(relock_after: int) -> EstimatorCore:
    """An MCC-KF started at (3, 3) with the vehicle at (2, 4): L_k ~ 0 at every fix (innovation ~60 in
    R^-1 units), so it locks out."""
    cfg = EstimatorConfig(kind="mcc_kf", sigma=3.0, init_from_first_fix=False, relock_after=relock_after,
                          process_noise=(1e-6,) * 10)
    return EstimatorCore(cfg)


def test_a_failed_fix_after_the_lock_out_does_not_reinitialise() -> None:
    core = locked_out_core(relock_after=5)
    for k in range(4):
        out = core.step(k * H, np.zeros(3), fix(2.0, 4.0))
    # The fifth locked step is a failed fix published as zeros: no re-initialisation at (0, 0).
    out = core.step(4 * H, np.zeros(3), fix(0.0, 0.0), failed=True)
    assert out is not None and not out.initialised and core.relocks == 0
    assert math.hypot(out.state[XI], out.state[YI]) > 4.0
    # The next real fix agrees with none before it (a failure came between): still no re-initialisation.
    out = core.step(5 * H, np.zeros(3), fix(2.0, 4.0))
    assert out is not None and not out.initialised and core.relocks == 0
    # The one after validates: re-initialised there.
    out = core.step(6 * H, np.zeros(3), fix(2.01, 3.99))
    assert out is not None and out.initialised and core.relocks == 1
    assert (out.state[XI], out.state[YI]) == (2.01, 3.99)


def test_a_fix_that_disagrees_with_the_one_before_does_not_reinitialise() -> None:
    core = locked_out_core(relock_after=3)
    for k, y in enumerate([fix(2.0, 4.0), fix(2.0, 4.0), fix(5.0, 1.0), fix(5.0, 1.1)]):
        out = core.step(k * H, np.zeros(3), y)
    # The third locked step (5, 1) is 4.2 m from the fix before it; (5, 1.1) then agrees with it.
    assert out is not None and out.initialised and core.relocks == 1
    assert (out.state[XI], out.state[YI]) == (5.0, 1.1)
