"""common.model: the linear hover model (eqs. 5-6, Table I) and its zero-order-hold discretisation."""

from __future__ import annotations

import math
from collections.abc import Callable

import control
import numpy as np
import pytest
import scipy.signal

from uwbquad.common.errors import ConfigError
from uwbquad.common.model import (
    MEASURED,
    N_INPUT,
    N_STATE,
    PHI,
    PHI_DOT,
    PSI,
    PSI_DOT,
    THETA,
    THETA_DOT,
    TRACKED,
    X_DOT,
    Y_DOT,
    FirstOrderLoop,
    SecondOrderLoop,
    VehicleParams,
    X,
    Y,
    continuous_model,
    discrete_model,
    discretize,
    measurement_matrix,
    tracked_matrix,
)

PERIODS = (0.001, 0.01, 0.05, 0.2)
HEADINGS = (0.0, 0.7, -2.0, math.pi)


@pytest.mark.parametrize("h", PERIODS)
@pytest.mark.parametrize("psi0", HEADINGS)
def test_discretisation_matches_scipy_cont2discrete_zoh(h: float, psi0: float) -> None:
    A, B = continuous_model(psi0=psi0)
    Phi, Gamma = discrete_model(h, psi0=psi0)
    Ad, Bd, *_ = scipy.signal.cont2discrete((A, B, np.eye(N_STATE), np.zeros((N_STATE, N_INPUT))), h,
                                            method="zoh")
    np.testing.assert_allclose(Phi, Ad, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(Gamma, Bd, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("h", PERIODS)
@pytest.mark.parametrize("psi0", HEADINGS)
def test_discretisation_matches_python_control_c2d_zoh(h: float, psi0: float) -> None:
    A, B = continuous_model(psi0=psi0)
    Phi, Gamma = discrete_model(h, psi0=psi0)
    sysd = control.c2d(control.ss(A, B, np.eye(N_STATE), np.zeros((N_STATE, N_INPUT))), h, method="zoh")
    np.testing.assert_allclose(Phi, sysd.A, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(Gamma, sysd.B, rtol=1e-10, atol=1e-12)


def test_discretisation_with_other_vehicle_params_matches_scipy() -> None:
    params = VehicleParams(SecondOrderLoop(20.0, 3.0, 25.0), SecondOrderLoop(30.0, 9.0, 28.0),
                           FirstOrderLoop(1.5, 4.0), g=9.80665)
    A, B = continuous_model(params, psi0=0.3)
    Phi, Gamma = discrete_model(0.05, params, psi0=0.3)
    Ad, Bd, *_ = scipy.signal.cont2discrete((A, B, np.eye(N_STATE), np.zeros((N_STATE, N_INPUT))), 0.05)
    np.testing.assert_allclose(Phi, Ad, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(Gamma, Bd, rtol=1e-10, atol=1e-12)


def test_continuous_model_has_the_inner_loops_of_eq6_with_table_one() -> None:
    A, B = continuous_model()
    expected_A = {
        (PHI, PHI_DOT): 1.0, (PHI_DOT, PHI): -40.00, (PHI_DOT, PHI_DOT): -6.90,
        (THETA, THETA_DOT): 1.0, (THETA_DOT, THETA): -38.24, (THETA_DOT, THETA_DOT): -6.51,
        (PSI, PSI_DOT): 1.0, (PSI_DOT, PSI_DOT): -2.338,
        (X, X_DOT): 1.0, (X_DOT, THETA): 9.81,      # (5) at psi0 = 0: x_ddot = g theta
        (Y, Y_DOT): 1.0, (Y_DOT, PHI): -9.81,       # (5) at psi0 = 0: y_ddot = -g phi
    }
    want = np.zeros((N_STATE, N_STATE))
    for (r, c), v in expected_A.items():
        want[r, c] = v
    np.testing.assert_array_equal(A, want)
    want_B = np.zeros((N_STATE, N_INPUT))
    want_B[PHI_DOT, 0], want_B[THETA_DOT, 1], want_B[PSI_DOT, 2] = 37.70, 36.14, 2.339
    np.testing.assert_array_equal(B, want_B)


@pytest.mark.parametrize("psi0", HEADINGS)
def test_translation_rows_follow_eq5_at_heading(psi0: float) -> None:
    A, _ = continuous_model(psi0=psi0)
    g = 9.81
    # (5) x_ddot = g (cos psi0 theta + sin psi0 phi), y_ddot = g (sin psi0 theta - cos psi0 phi)
    assert A[X_DOT, THETA] == pytest.approx(g * math.cos(psi0))
    assert A[X_DOT, PHI] == pytest.approx(g * math.sin(psi0))
    assert A[Y_DOT, THETA] == pytest.approx(g * math.sin(psi0))
    assert A[Y_DOT, PHI] == pytest.approx(-g * math.cos(psi0))
    others = np.delete(A[X_DOT], [THETA, PHI]).tolist() + np.delete(A[Y_DOT], [THETA, PHI]).tolist()
    assert others == [0.0] * (2 * (N_STATE - 2))


def test_inner_loop_static_gains_are_b0_over_a0() -> None:
    # Steady state of eq. 6 under a constant set-point: angle = b0 / a0 u; yaw rate = b0 / a0 u.
    A, B = continuous_model()
    inner = [PHI, PHI_DOT, THETA, THETA_DOT, PSI_DOT]
    Ai = A[np.ix_(inner, inner)]
    Bi = B[inner]
    steady = -np.linalg.solve(Ai, Bi)
    assert steady[0, 0] == pytest.approx(37.70 / 40.00)
    assert steady[2, 1] == pytest.approx(36.14 / 38.24)
    assert steady[4, 2] == pytest.approx(2.339 / 2.338)


def test_selection_matrices_pick_the_named_states() -> None:
    x = np.arange(N_STATE, dtype=float) * 1.5 + 0.25
    np.testing.assert_array_equal(measurement_matrix() @ x, x[list(MEASURED)])
    np.testing.assert_array_equal(tracked_matrix() @ x, [x[X], x[Y], x[PSI]])
    assert tuple(TRACKED) == (X, Y, PSI)


@pytest.mark.parametrize("h", [0.0, -0.05, math.nan, math.inf])
def test_bad_sample_period_raises_config_error_naming_h(h: float) -> None:
    with pytest.raises(ConfigError, match="sample period h"):
        discrete_model(h)


@pytest.mark.parametrize("psi0", [math.nan, math.inf, -math.inf])
def test_non_finite_heading_raises_config_error_naming_psi0(psi0: float) -> None:
    with pytest.raises(ConfigError, match="psi0"):
        continuous_model(psi0=psi0)


def test_mismatched_shapes_raise_config_error() -> None:
    with pytest.raises(ConfigError, match="A must be"):
        discretize(np.zeros((3, 3)), np.zeros((4, 1)), 0.1)


@pytest.mark.parametrize(("params", "field"), [
    (lambda: VehicleParams(roll=SecondOrderLoop(math.nan, 6.9, 37.7)), "vehicle.roll.a0"),
    (lambda: VehicleParams(pitch=SecondOrderLoop(38.24, -1.0, 36.14)), "vehicle.pitch.a1"),
    (lambda: VehicleParams(roll=SecondOrderLoop(40.0, 6.9, 0.0)), "vehicle.roll.b0"),
    (lambda: VehicleParams(yaw_rate=FirstOrderLoop(2.338, math.inf)), "vehicle.yaw_rate.b0"),
    (lambda: VehicleParams(g=0.0), "vehicle.g"),
])
def test_bad_vehicle_params_raise_config_error_naming_the_field(
        params: Callable[[], VehicleParams], field: str) -> None:
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        params()
