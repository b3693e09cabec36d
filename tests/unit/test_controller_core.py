"""services.controller.core: LQR with integral action (eqs. 17-18) against python-control and closed forms."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace

import control
import numpy as np
import pytest

from uwbquad.common.config import ControllerConfig
from uwbquad.common.errors import ConfigError
from uwbquad.common.model import N_STATE, PSI, X, Y, discrete_model
from uwbquad.services.controller.core import LqrController, dlqr_gain

H = 0.05
START = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 3.0, 0.0, 3.0, 0.0])  # paper x0
REFERENCE = np.array([2.0, 4.0, 0.0])                                  # paper r


def paper_config(**changes: object) -> ControllerConfig:
    """The paper's controller: no anti-windup (the stack's default has it on)."""
    return ControllerConfig(**{"anti_windup": False, **changes})  # type: ignore[arg-type]


def paper_augmented(psi0: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """[x; i] with i+ = i - [x, y, psi] (17), built here independently of the controller module."""
    Phi, Gamma = discrete_model(H, psi0=psi0)
    A = np.eye(13)
    A[:10, :10] = Phi
    A[10, X] = A[11, Y] = A[12, PSI] = -1.0
    B = np.vstack([Gamma, np.zeros((3, 3))])
    return A, B


def simulate(ctl: LqrController, steps: int, x0: np.ndarray = START, input_bias: np.ndarray | None = None,
             accel_bias: tuple[float, float] = (0.0, 0.0)) -> tuple[np.ndarray, np.ndarray, list[bool]]:
    """The discrete model as the plant, perfect state, optional constant disturbances."""
    Phi, Gamma = discrete_model(H)
    push = np.zeros(N_STATE)  # a constant horizontal acceleration over one period
    push[[X, Y]] = 0.5 * H * H * np.asarray(accel_bias)
    push[[X + 1, Y + 1]] = H * np.asarray(accel_bias)
    bias = np.zeros(3) if input_bias is None else input_bias
    xs, us, sat = [x0.copy()], [], []
    x = x0.copy()
    for k in range(steps):
        out = ctl.step(k * H, x)
        x = Phi @ x + Gamma @ (out.u + bias) + push
        xs.append(x.copy())
        us.append(out.u)
        sat.append(out.saturated)
    return np.array(xs), np.array(us), sat


@pytest.mark.parametrize("psi0", [0.0, 0.8])
def test_gain_equals_python_control_dlqr_on_the_augmented_system(psi0: float) -> None:
    cfg = paper_config(q_integral=(2e-4, 5e-5, 1e-3))
    ctl = LqrController.from_config(cfg, psi0=psi0)
    A, B = paper_augmented(psi0)
    Q = np.diag([*cfg.q_state, *cfg.q_integral])
    R = np.diag(cfg.r_input)
    K, S, E = control.dlqr(A, B, Q, R)
    np.testing.assert_allclose(np.hstack([ctl.gain_state, ctl.gain_integral]), K, rtol=1e-6, atol=1e-10)
    np.testing.assert_allclose(ctl.riccati, S, rtol=1e-6, atol=1e-10)
    K_ours = np.hstack([ctl.gain_state, ctl.gain_integral])
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(A - B @ K_ours)), np.sort_complex(E),
                               rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize(("a", "b", "q", "r"), [(0.9, 0.5, 1.0, 1.0), (1.0, 0.05, 1e-3, 10.0),
                                                (1.3, -2.0, 0.1, 0.01), (1.0, 1.0, 1e-4, 1.0)])
def test_scalar_gain_solves_the_scalar_riccati_equation_in_closed_form(a: float, b: float, q: float,
                                                                        r: float) -> None:
    # p = q + a^2 p - a^2 b^2 p^2 / (r + b^2 p)  <=>  b^2 p^2 + (r - q b^2 - a^2 r) p - q r = 0
    c1 = r - q * b * b - a * a * r
    p = (-c1 + math.sqrt(c1 * c1 + 4 * b * b * q * r)) / (2 * b * b)
    k = a * b * p / (r + b * b * p)
    K, P = dlqr_gain(np.array([[a]]), np.array([[b]]), np.array([[q]]), np.array([[r]]))
    assert P[0, 0] == pytest.approx(p, rel=1e-9)
    assert K[0, 0] == pytest.approx(k, rel=1e-9)
    assert abs(a - b * k) < 1.0


@pytest.mark.parametrize("q_integral", [1e-6, 1e-4, 1e-2])
def test_augmented_closed_loop_eigenvalues_are_inside_the_unit_circle(q_integral: float) -> None:
    ctl = LqrController.from_config(paper_config(q_integral=(q_integral,) * 3))
    A, B = paper_augmented()
    K = np.hstack([ctl.gain_state, ctl.gain_integral])
    assert np.max(np.abs(np.linalg.eigvals(A - B @ K))) < 1.0


def test_deviation_form_reaches_the_reference_with_zero_steady_state_error() -> None:
    ctl = LqrController.from_config(paper_config())
    xs, _, _ = simulate(ctl, 1600)
    final = xs[-1]
    np.testing.assert_allclose(final[[X, Y, PSI]], REFERENCE, atol=1e-4)
    np.testing.assert_allclose(np.delete(final, [X, Y, PSI]), 0.0, atol=1e-4)
    assert np.min(xs[:, Y]) >= 3.0 - 1e-6  # heads for the reference from the first step


def test_integrator_removes_the_offset_of_a_constant_input_bias() -> None:
    bias = np.array([0.02, -0.015, 0.05])
    ctl = LqrController.from_config(paper_config())
    xs, us, _ = simulate(ctl, 2400, input_bias=bias)
    np.testing.assert_allclose(xs[-1][[X, Y, PSI]], REFERENCE, atol=1e-4)
    # At rest u + bias = 0, supplied by the integral term alone: -L_i i = -bias.
    np.testing.assert_allclose(us[-1], -bias, atol=1e-5)
    np.testing.assert_allclose(-ctl.gain_integral @ ctl.integral, -bias, atol=1e-5)


def test_integrator_removes_the_offset_of_a_constant_push() -> None:
    push = (0.15, -0.1)  # m/s^2, like a steady draught
    ctl = LqrController.from_config(paper_config())
    xs, _, _ = simulate(ctl, 2400, accel_bias=push)
    np.testing.assert_allclose(xs[-1][[X, Y, PSI]], REFERENCE, atol=1e-4)
    # The vehicle leans into the push (eq. 5 at psi = 0): g theta + 0.15 = 0, -g phi - 0.1 = 0.
    assert xs[-1][2] == pytest.approx(-0.15 / 9.81, rel=1e-3)
    assert xs[-1][0] == pytest.approx(-0.1 / 9.81, rel=1e-3)


def test_literal_form_first_heads_for_the_origin_then_winds_up_to_the_reference() -> None:
    ctl = LqrController.from_config(paper_config(), form="literal")
    xs, _, _ = simulate(ctl, 3000)
    assert np.min(xs[:, Y]) < 2.0      # pulled toward y = 0 although the reference is y = 4
    assert np.min(xs[:, X]) < 1.0
    np.testing.assert_allclose(xs[-1][[X, Y, PSI]], REFERENCE, atol=1e-3)
    x_ref = np.zeros(N_STATE)
    x_ref[[X, Y, PSI]] = REFERENCE
    # Wound-up integrator: L_i i = -L_x x_ref.
    np.testing.assert_allclose(ctl.gain_integral @ ctl.integral, -ctl.gain_state @ x_ref, atol=1e-4)


def test_forms_differ_only_by_the_reference_term() -> None:
    cfg = paper_config(reference=(0.2, -0.1, 0.05))  # near the origin: neither form saturates
    dev = LqrController.from_config(cfg, form="deviation")
    lit = LqrController.from_config(cfg, form="literal")
    x = 0.01 * np.arange(N_STATE)
    u_dev, u_lit = dev.step(0.0, x), lit.step(0.0, x)
    assert not (u_dev.saturated or u_lit.saturated)
    x_ref = np.zeros(N_STATE)
    x_ref[[X, Y, PSI]] = cfg.reference
    np.testing.assert_allclose(u_lit.u - u_dev.u, -dev.gain_state @ x_ref, atol=1e-12)
    np.testing.assert_array_equal(u_dev.integral, u_lit.integral)


def test_hover_at_the_reference_needs_no_input() -> None:
    ctl = LqrController.from_config(paper_config())
    x = np.zeros(N_STATE)
    x[[X, Y, PSI]] = REFERENCE
    for k in range(10):
        out = ctl.step(k * H, x)
        np.testing.assert_array_equal(out.u, np.zeros(3))
        np.testing.assert_array_equal(out.integral, np.zeros(3))


def test_commands_stay_within_the_input_limits() -> None:
    cfg = paper_config(reference=(25.0, -20.0, 1.5))
    ctl = LqrController.from_config(cfg)
    _, us, sat = simulate(ctl, 1200)
    limits = np.array(cfg.u_max)
    assert np.all(np.abs(us) <= limits)
    assert sat[0]
    clipped = np.isclose(np.abs(us), limits)
    assert all(s == bool(c.any()) for s, c in zip(sat, clipped, strict=True))


def _overshoot_after_long_saturation(anti_windup: bool) -> tuple[float, int]:
    # A 3 m step: long saturation, yet small enough that the wound-up loop still settles.
    cfg = ControllerConfig(reference=(6.0, 3.0, 0.0), anti_windup=anti_windup)
    ctl = LqrController.from_config(cfg)
    xs, _, sat = simulate(ctl, 2400)
    assert np.abs(xs[-1][X] - 6.0) < 1e-6  # both settle eventually
    return float(np.max(xs[:, X]) - 6.0), sum(sat)


def test_anti_windup_reduces_the_overshoot_after_a_long_saturation() -> None:
    plain, sat_plain = _overshoot_after_long_saturation(False)
    held, _ = _overshoot_after_long_saturation(True)
    assert sat_plain > 40  # saturated for more than 2 s
    assert held < 0.5 * plain


def test_conditional_integration_holds_the_integral_while_saturated() -> None:
    ctl = LqrController.from_config(ControllerConfig(reference=(30.0, 3.0, 0.0), anti_windup=True))
    first = ctl.step(0.0, START)
    assert first.saturated
    np.testing.assert_array_equal(first.integral, np.zeros(3))
    ctl_plain = LqrController.from_config(paper_config(reference=(30.0, 3.0, 0.0)))
    np.testing.assert_allclose(ctl_plain.step(0.0, START).integral, [27.0, 0.0, 0.0])  # (17) r - E y


def test_set_reference_moves_the_target_at_run_time() -> None:
    ctl = LqrController.from_config(paper_config())
    ctl.set_reference(np.array([3.0, 3.0, 0.0]))
    out = ctl.step(0.0, START)
    np.testing.assert_array_equal(out.u, np.zeros(3))  # already there
    np.testing.assert_array_equal(ctl.reference, [3.0, 3.0, 0.0])


def test_reset_zeroes_the_integrator() -> None:
    ctl = LqrController.from_config(paper_config())
    first = ctl.step(0.0, START)
    for k in range(1, 5):
        ctl.step(k * H, START)
    assert np.any(ctl.integral != 0.0)
    ctl.reset()
    np.testing.assert_array_equal(ctl.integral, np.zeros(3))
    again = ctl.step(0.0, START)
    np.testing.assert_array_equal(again.u, first.u)


@pytest.mark.parametrize("r", [[math.nan, 4.0, 0.0], [2.0, math.inf, 0.0], [2.0, 4.0]])
def test_bad_reference_raises_config_error_naming_it(r: list[float]) -> None:
    ctl = LqrController.from_config(paper_config())
    with pytest.raises(ConfigError, match="reference"):
        ctl.set_reference(np.array(r))


def test_bad_step_inputs_raise_value_error_naming_them() -> None:
    ctl = LqrController.from_config(paper_config())
    bad = START.copy()
    bad[3] = math.nan
    with pytest.raises(ValueError, match="x_hat must be finite"):
        ctl.step(0.0, bad)
    with pytest.raises(ValueError, match="x_hat must have shape"):
        ctl.step(0.0, START[:9])
    with pytest.raises(ValueError, match="t must be finite"):
        ctl.step(math.nan, START)
    np.testing.assert_array_equal(ctl.integral, np.zeros(3))  # refused steps leave no trace


@pytest.mark.parametrize(("build", "field"), [
    (lambda: LqrController.from_config(paper_config(), form="bogus"), "controller.form"),  # type: ignore[arg-type]
    (lambda: LqrController.from_config(paper_config(q_integral=(1e-4, 0.0, 1e-4))),
     r"controller.q_integral\[1\]"),
    (lambda: LqrController.from_config(paper_config(q_integral=(1e-4, 1e-4))),  # type: ignore[arg-type]
     "controller.q_integral must have 3"),
    (lambda: LqrController(paper_config(), discrete_model(H)[0], np.zeros((10, 3))),
     "controller: the (Riccati equation|LQR closed loop)"),  # no input reaches the marginal modes
    (lambda: LqrController(paper_config(), np.eye(9), np.zeros((9, 3))), "Phi must be 10x10"),
    (lambda: LqrController(paper_config(), np.eye(10), np.zeros((10, 2))), "Gamma must be 10x3"),
    (lambda: LqrController({"rate_hz": 20.0}, *discrete_model(H)), "ControllerConfig"),  # type: ignore[arg-type]
    (lambda: replace(paper_config(), r_input=(0.0, 10.0, 1.0)), r"controller.r_input\[0\]"),
    (lambda: replace(paper_config(), u_max=(0.1, -0.1, 2.0)), r"controller.u_max\[1\]"),
    (lambda: replace(paper_config(), rate_hz=math.nan), "controller.rate_hz"),
])
def test_bad_configs_raise_config_error_naming_the_field(build: Callable[[], object], field: str) -> None:
    with pytest.raises(ConfigError, match=field):
        build()


def test_prior_estimate_runs_the_law_on_the_prediction_of_eq_11() -> None:
    prior = LqrController.from_config(paper_config(prior_estimate=True))
    posterior = LqrController.from_config(paper_config())
    Phi, Gamma = discrete_model(H)
    rng = np.random.default_rng(3)
    estimates = [START + rng.normal(0.0, 0.05, N_STATE) for _ in range(5)]
    # The first step has no previous estimate: the posterior is used.
    first = prior.step(0.0, estimates[0])
    np.testing.assert_array_equal(first.u, posterior.step(0.0, estimates[0]).u)
    previous, u_previous = estimates[0], first.u
    for k, x_hat in enumerate(estimates[1:], start=1):
        out = prior.step(k * H, x_hat)
        expected = posterior.step(k * H, Phi @ previous + Gamma @ u_previous)
        np.testing.assert_allclose(out.u, expected.u, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(out.integral, expected.integral, rtol=1e-12, atol=1e-15)
        previous, u_previous = x_hat, out.u
    # After a reset the next step is on the posterior again.
    prior.reset()
    posterior.reset()
    np.testing.assert_array_equal(prior.step(9.0, estimates[2]).u, posterior.step(9.0, estimates[2]).u)
