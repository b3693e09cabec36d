"""services.plant.core: truth dynamics (eqs. 4, 6) and IMU against closed forms and scipy oracles."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import scipy.integrate
from scipy.spatial.transform import Rotation

from uwbquad.common.config import ImuConfig, PlantConfig
from uwbquad.common.errors import ConfigError
from uwbquad.common.model import PSI, X_DOT, Y_DOT, SecondOrderLoop, X, Y, discrete_model
from uwbquad.services.plant.core import (
    AUTOPILOT_MAX_TILT,
    AUTOPILOT_MAX_YAW_RATE,
    DRAWS_PER_IMU,
    DRAWS_PER_SUBSTEP,
    PlantCore,
)

G = 9.81
QUIET = PlantConfig(accel_noise_std=0.0, attitude_noise_std=0.0)


def fly(plant: PlantCore, u: np.ndarray, duration: float, period: float = 0.01) -> None:
    start = plant.t
    for k in range(1, round(duration / period) + 1):
        plant.step(start + k * period, u)


def nonlinear_rhs(u: np.ndarray, cfg: PlantConfig):  # type: ignore[no-untyped-def]
    """Eq. 6 inner loops and eq. 4 translation with f_T = m g / (c phi c theta), written through
    scipy's ZYX rotation: xi_ddot = g (R e3)_xy / (R e3)_z."""
    v = cfg.vehicle

    def rhs(_t: float, s: np.ndarray) -> np.ndarray:
        phi, dphi, theta, dtheta, psi, dpsi, _x, _y, vx, vy = s
        thrust_dir = Rotation.from_euler("ZYX", [psi, theta, phi]).as_matrix()[:, 2]
        acc = G * thrust_dir[:2] / thrust_dir[2]
        return np.array([
            dphi, -v.roll.a0 * phi - v.roll.a1 * dphi + v.roll.b0 * u[0],
            dtheta, -v.pitch.a0 * theta - v.pitch.a1 * dtheta + v.pitch.b0 * u[1],
            dpsi, -v.yaw_rate.a0 * dpsi + v.yaw_rate.b0 * u[2],
            vx, vy, acc[0], acc[1],
        ])
    return rhs


def test_starts_at_rest_level_at_the_configured_position_and_heading() -> None:
    cfg = replace(QUIET, initial_position=(1.5, -2.0, 0.8), initial_yaw=0.4)
    truth = PlantCore(cfg, np.random.default_rng(0)).truth()
    np.testing.assert_array_equal(truth.position, [1.5, -2.0, 0.8])
    np.testing.assert_array_equal(truth.velocity, np.zeros(3))
    np.testing.assert_array_equal(truth.attitude, [0.0, 0.0, 0.4])
    np.testing.assert_array_equal(truth.rates, np.zeros(3))


def test_hover_equilibrium_stays_put_without_noise() -> None:
    cfg = replace(QUIET, initial_position=(3.0, 3.0, 1.0), initial_yaw=1.2)
    plant = PlantCore(cfg, np.random.default_rng(0))
    fly(plant, np.zeros(3), 20.0)
    truth = plant.truth()
    assert plant.t == pytest.approx(20.0)
    np.testing.assert_allclose(truth.position, [3.0, 3.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(truth.attitude, [0.0, 0.0, 1.2], atol=1e-12)
    np.testing.assert_allclose(truth.velocity, np.zeros(3), atol=1e-12)


def test_matches_a_tight_ode_solution_of_the_nonlinear_model() -> None:
    plant = PlantCore(replace(QUIET, initial_yaw=0.3), np.random.default_rng(0))
    s = np.array([0.0, 0.0, 0.0, 0.0, 0.3, 0.0, 3.0, 3.0, 0.0, 0.0])
    commands = [np.array([0.3, -0.2, 0.8]), np.array([-0.4, 0.35, -1.5]), np.array([0.1, 0.1, 0.0])]
    for u in commands:
        sol = scipy.integrate.solve_ivp(nonlinear_rhs(u, QUIET), (0.0, 1.0), s, method="DOP853",
                                        rtol=1e-11, atol=1e-12)
        s = sol.y[:, -1]
        fly(plant, u, 1.0)
    truth = plant.truth()
    np.testing.assert_allclose(truth.attitude, s[[0, 2, 4]], atol=1e-9)
    np.testing.assert_allclose(truth.rates, s[[1, 3, 5]], atol=1e-9)
    # Trapezoid on a smooth acceleration at 1 kHz: errors of order dt^2.
    np.testing.assert_allclose(truth.position[:2], s[6:8], atol=2e-6)
    np.testing.assert_allclose(truth.velocity[:2], s[8:10], atol=2e-6)


def _linear_mismatch(amplitude: float) -> tuple[float, float]:
    """Largest |plant - linear model| and largest |linear response| of (x, y, psi) over 3 s."""
    u = amplitude * np.array([1.0, -0.6, 0.5])
    plant = PlantCore(QUIET, np.random.default_rng(0))
    Phi, Gamma = discrete_model(0.01)
    x = plant.model_state()
    x0 = x.copy()
    worst, size = 0.0, 0.0
    for k in range(1, 301):
        plant.step(k * 0.01, u)
        x = Phi @ x + Gamma @ u
        idx = [X, Y, PSI]
        worst = max(worst, float(np.max(np.abs(plant.model_state()[idx] - x[idx]))))
        size = max(size, float(np.max(np.abs(x[idx] - x0[idx]))))
    return worst, size


def test_small_step_response_matches_the_linear_model_to_first_order() -> None:
    err_small, size_small = _linear_mismatch(1e-3)
    err_large, size_large = _linear_mismatch(1e-2)
    assert err_small / size_small < 1e-3
    # The mismatch is second order in the amplitude: 10x the command, about 100x the error.
    assert 50.0 < err_large / err_small < 200.0
    assert size_large / size_small == pytest.approx(10.0)


@pytest.mark.parametrize("u_phi", [0.1, 0.3, -0.5])
def test_steady_roll_accelerates_sideways_at_minus_g_tan_roll(u_phi: float) -> None:
    plant = PlantCore(QUIET, np.random.default_rng(0))
    u = np.array([u_phi, 0.0, 0.0])
    fly(plant, u, 6.0)
    phi = plant.truth().attitude[0]
    assert phi == pytest.approx(37.70 / 40.00 * u_phi, rel=1e-6)  # settled inner loop
    v0 = plant.model_state()[Y_DOT]
    fly(plant, u, 0.1)
    y_ddot = (plant.model_state()[Y_DOT] - v0) / 0.1
    assert y_ddot == pytest.approx(-G * math.tan(phi), rel=1e-6)
    # The linear model's -g phi is off by the factor tan(phi) / phi.
    assert abs(-G * phi - y_ddot) == pytest.approx(G * abs(math.tan(phi) - phi), rel=1e-5)


@pytest.mark.parametrize("yaw", [0.0, 0.9, -2.4])
def test_steady_tilt_acceleration_matches_the_rotated_thrust_direction(yaw: float) -> None:
    plant = PlantCore(replace(QUIET, initial_yaw=yaw), np.random.default_rng(0))
    u = np.array([0.25, -0.35, 0.0])
    fly(plant, u, 6.0)
    phi, theta, psi = plant.truth().attitude
    v0 = plant.truth().velocity[:2]
    fly(plant, u, 0.1)
    acc = (plant.truth().velocity[:2] - v0) / 0.1
    thrust_dir = Rotation.from_euler("ZYX", [psi, theta, phi]).as_matrix()[:, 2]
    np.testing.assert_allclose(acc, G * thrust_dir[:2] / thrust_dir[2], rtol=1e-6)


def test_altitude_is_held_at_the_initial_height() -> None:
    plant = PlantCore(replace(PlantConfig(), initial_position=(0.0, 0.0, 1.7)), np.random.default_rng(3))
    fly(plant, np.array([0.1, -0.1, 0.5]), 2.0)
    assert plant.truth().position[2] == 1.7
    assert plant.truth().velocity[2] == 0.0


def test_yaw_integrates_the_first_order_yaw_rate_loop() -> None:
    plant = PlantCore(QUIET, np.random.default_rng(0))
    fly(plant, np.array([0.0, 0.0, 1.0]), 2.0)
    a0, b0 = 2.338, 2.339
    t = 2.0
    rate = b0 / a0 * (1 - math.exp(-a0 * t))
    yaw = b0 / a0 * (t - (1 - math.exp(-a0 * t)) / a0)
    assert plant.truth().rates[2] == pytest.approx(rate, rel=1e-9)
    assert plant.truth().attitude[2] == pytest.approx(yaw, rel=1e-9)  # continuous, not wrapped


def test_same_seed_same_flight_other_seed_other_flight() -> None:
    u = np.array([0.05, -0.02, 0.1])

    def run(seed: int) -> np.ndarray:
        plant = PlantCore(PlantConfig(), np.random.default_rng(seed), np.random.default_rng(seed + 100))
        fly(plant, u, 1.0)
        return np.concatenate([plant.model_state(), plant.imu().attitude])

    np.testing.assert_array_equal(run(7), run(7))
    assert not np.allclose(run(7), run(8))


@pytest.mark.parametrize("cfg", [PlantConfig(), QUIET, replace(PlantConfig(), substeps=3)])
def test_process_noise_draws_a_fixed_count_per_substep(cfg: PlantConfig) -> None:
    rng = np.random.default_rng(11)
    plant = PlantCore(cfg, rng, np.random.default_rng(12))
    for t in (0.01, 0.03, 0.035, 0.2):  # whole and partial publication periods
        plant.step(t, np.array([0.01, 0.0, 0.0]))
    substeps = round(0.2 * cfg.rate_hz * cfg.substeps)
    reference = np.random.default_rng(11)
    reference.standard_normal(DRAWS_PER_SUBSTEP * substeps)
    assert rng.standard_normal() == reference.standard_normal()


def test_imu_draws_a_fixed_count_per_call_from_its_own_generator() -> None:
    cfg = replace(PlantConfig(), imu=ImuConfig(attitude_noise_std=0.0, rate_noise_std=0.0))
    imu_rng = np.random.default_rng(5)
    plant = PlantCore(cfg, np.random.default_rng(4), imu_rng)
    for _ in range(3):
        plant.imu()
    reference = np.random.default_rng(5)
    reference.standard_normal(3 * DRAWS_PER_IMU)
    assert imu_rng.standard_normal() == reference.standard_normal()


def test_reading_the_imu_does_not_change_the_truth() -> None:
    u = np.array([0.02, 0.01, 0.0])
    a = PlantCore(PlantConfig(), np.random.default_rng(1), np.random.default_rng(2))
    b = PlantCore(PlantConfig(), np.random.default_rng(1), np.random.default_rng(2))
    for k in range(1, 51):
        a.step(k * 0.01, u)
        b.step(k * 0.01, u)
        b.imu()
    np.testing.assert_array_equal(a.model_state(), b.model_state())


def test_noise_realisation_does_not_depend_on_how_time_is_chunked() -> None:
    u = np.array([0.03, -0.04, 0.2])
    a = PlantCore(PlantConfig(), np.random.default_rng(9))
    b = PlantCore(PlantConfig(), np.random.default_rng(9))
    fly(a, u, 1.0, period=0.01)
    for t in np.concatenate([np.arange(0.007, 1.0, 0.013), [1.0]]):
        b.step(float(t), u)
    assert a.t == pytest.approx(b.t)
    np.testing.assert_allclose(a.model_state(), b.model_state(), rtol=1e-11, atol=1e-12)


@pytest.mark.parametrize("substeps", [2, 10])
def test_horizontal_velocity_is_a_random_walk_of_the_noise_density(substeps: int) -> None:
    # White acceleration of density q: var v(T) = q^2 T, whatever the substep.
    q, T, n = 0.2, 0.5, 400
    cfg = replace(PlantConfig(), accel_noise_std=q, attitude_noise_std=0.0, substeps=substeps)
    rng = np.random.default_rng(21)
    v = np.empty((n, 2))
    for i in range(n):
        plant = PlantCore(cfg, rng)
        fly(plant, np.zeros(3), T, period=0.05)
        v[i] = plant.model_state()[[X_DOT, Y_DOT]]
    assert np.var(v, axis=0) == pytest.approx([q * q * T] * 2, rel=0.25)  # about 3 standard errors


def test_attitude_noise_gives_the_stationary_variance_of_the_inner_loops() -> None:
    # White angular acceleration of density q into x_ddot = -a0 x - a1 x_dot: var x = q^2 / (2 a0 a1);
    # into the yaw-rate loop r_dot = -a0 r: var r = q^2 / (2 a0).
    q = 0.5
    cfg = replace(PlantConfig(), accel_noise_std=0.0, attitude_noise_std=q)
    plant = PlantCore(cfg, np.random.default_rng(8))
    fly(plant, np.zeros(3), 3.0, period=0.1)
    samples = []
    for _ in range(400):
        fly(plant, np.zeros(3), 1.0, period=0.5)  # 1 s apart: correlations e^-3.3 (roll, pitch), e^-2.3 (yaw rate)
        truth = plant.truth()
        samples.append([truth.attitude[0], truth.attitude[1], truth.rates[2]])
    var = np.var(np.array(samples), axis=0)
    expected = [q * q / (2 * 40.00 * 6.90), q * q / (2 * 38.24 * 6.51), q * q / (2 * 2.338)]
    assert var == pytest.approx(expected, rel=0.25)  # about 3 standard errors of a 400-sample variance


def test_imu_adds_bias_and_white_noise_of_the_configured_std() -> None:
    imu = ImuConfig(attitude_noise_std=0.01, rate_noise_std=0.03, attitude_bias=(0.02, -0.01, 0.05))
    plant = PlantCore(replace(QUIET, imu=imu, initial_yaw=0.5), np.random.default_rng(0),
                      np.random.default_rng(1))
    readings = [plant.imu() for _ in range(4000)]
    att = np.array([r.attitude for r in readings]) - [0.0, 0.0, 0.5]
    rates = np.array([r.rates for r in readings])
    np.testing.assert_allclose(att.mean(axis=0), [0.02, -0.01, 0.05], atol=5 * 0.01 / math.sqrt(4000))
    np.testing.assert_allclose(rates.mean(axis=0), np.zeros(3), atol=5 * 0.03 / math.sqrt(4000))
    np.testing.assert_allclose(att.std(axis=0), [0.01] * 3, rtol=0.1)
    np.testing.assert_allclose(rates.std(axis=0), [0.03] * 3, rtol=0.1)


def test_model_state_orders_the_truth_like_common_model() -> None:
    plant = PlantCore(PlantConfig(), np.random.default_rng(2))
    fly(plant, np.array([0.05, 0.05, 0.3]), 0.5)
    truth, x = plant.truth(), plant.model_state()
    np.testing.assert_array_equal(x[[0, 2, 4]], truth.attitude)
    np.testing.assert_array_equal(x[[1, 3, 5]], truth.rates)
    np.testing.assert_array_equal(x[[X, Y]], truth.position[:2])
    np.testing.assert_array_equal(x[[X_DOT, Y_DOT]], truth.velocity[:2])


def test_step_advances_in_whole_substeps_and_not_backwards() -> None:
    plant = PlantCore(QUIET, np.random.default_rng(0))
    plant.step(0.0105, np.zeros(3))
    assert plant.t == pytest.approx(0.010)
    plant.step(0.0105, np.zeros(3))  # same request: nothing to do
    assert plant.t == pytest.approx(0.010)
    with pytest.raises(ValueError, match="before the plant time"):
        plant.step(0.005, np.zeros(3))


def test_time_starts_at_t0_and_reset_returns_to_the_start() -> None:
    plant = PlantCore(QUIET, np.random.default_rng(0), t0=1234.5)
    assert plant.t == 1234.5
    fly(plant, np.array([0.1, 0.0, 0.0]), 0.5)
    assert plant.t == pytest.approx(1235.0)
    assert plant.truth().attitude[0] > 0.0
    with pytest.raises(ValueError, match="before the plant time"):
        plant.step(1.0, np.zeros(3))
    plant.reset()
    assert plant.t == 1234.5
    np.testing.assert_array_equal(plant.truth().attitude, np.zeros(3))
    with pytest.raises(ConfigError, match="t0"):
        PlantCore(QUIET, np.random.default_rng(0), t0=math.nan)


@pytest.mark.parametrize(("t_next", "u", "word"), [
    (math.nan, [0.0, 0.0, 0.0], "t_next"),
    (math.inf, [0.0, 0.0, 0.0], "t_next"),
    (0.01, [0.0, math.nan, 0.0], "u must be finite"),
    (0.01, [0.0, 0.0, math.inf], "u must be finite"),
    (0.01, [0.0, 0.0], "u must have shape"),
])
def test_bad_step_inputs_raise_value_error_naming_them(t_next: float, u: list[float], word: str) -> None:
    plant = PlantCore(QUIET, np.random.default_rng(0))
    with pytest.raises(ValueError, match=word):
        plant.step(t_next, np.array(u))
    assert plant.t == 0.0


def test_commands_beyond_the_autopilot_limits_are_clamped() -> None:
    wild = PlantCore(QUIET, np.random.default_rng(0))
    limit = PlantCore(QUIET, np.random.default_rng(0))
    fly(wild, np.array([5.0, -3.0, 40.0]), 1.0)
    fly(limit, np.array([AUTOPILOT_MAX_TILT, -AUTOPILOT_MAX_TILT, AUTOPILOT_MAX_YAW_RATE]), 1.0)
    np.testing.assert_array_equal(wild.model_state(), limit.model_state())
    assert math.degrees(AUTOPILOT_MAX_TILT) == pytest.approx(35.0)


def test_tilt_where_altitude_hold_is_impossible_raises() -> None:
    # An inner loop with a static gain of 5 turns the 35 deg set-point limit into a 175 deg tilt.
    vehicle = replace(QUIET.vehicle, roll=SecondOrderLoop(40.0, 6.9, 200.0))
    plant = PlantCore(replace(QUIET, vehicle=vehicle), np.random.default_rng(0))
    with pytest.raises(ValueError, match="tilt"):
        fly(plant, np.array([0.6, 0.0, 0.0]), 3.0)


@pytest.mark.parametrize(("changes", "field"), [
    ({"substeps": 0}, "plant.substeps"),
    ({"rate_hz": 0.0}, "plant.rate_hz"),
    ({"accel_noise_std": -0.1}, "plant.accel_noise_std"),
    ({"attitude_noise_std": math.nan}, "plant.attitude_noise_std"),
    ({"initial_position": (0.0, math.inf, 1.0)}, "plant.initial_position"),
    ({"initial_yaw": math.nan}, "plant.initial_yaw"),
])
def test_bad_plant_config_raises_config_error_naming_the_field(changes: dict[str, object], field: str) -> None:
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        replace(PlantConfig(), **changes)  # type: ignore[arg-type]


def test_bad_generators_raise_config_error_naming_them() -> None:
    with pytest.raises(ConfigError, match="rng"):
        PlantCore(PlantConfig(), np.random.RandomState(0))  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="imu_rng"):
        PlantCore(PlantConfig(), np.random.default_rng(0), 3)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="PlantConfig"):
        PlantCore({"rate_hz": 100.0}, np.random.default_rng(0))  # type: ignore[arg-type]


def tick(plant: PlantCore, until: float, period: float = 0.01) -> list[np.ndarray]:
    """advance() at every period up to `until` (s): the u applied at each tick."""
    applied = []
    k = round(plant.t / period)
    while (k + 1) * period <= until + 1e-9:
        k += 1
        applied.append(plant.advance(k * period))
    return applied


def test_advance_holds_the_latest_command() -> None:
    held, stepped = PlantCore(QUIET, np.random.default_rng(0)), PlantCore(QUIET, np.random.default_rng(0))
    u = np.array([0.05, -0.03, 0.5])
    held.command(0.0, u)
    applied = tick(held, 0.5)
    fly(stepped, u, 0.5)
    assert all(np.array_equal(a, u) for a in applied) and not held.failsafe
    np.testing.assert_array_equal(held.model_state(), stepped.model_state())


def test_without_commands_for_cmd_timeout_the_autopilot_levels_off_until_they_resume() -> None:
    plant = PlantCore(replace(QUIET, cmd_timeout=0.2), np.random.default_rng(0))
    u = np.array([0.05, 0.05, 0.5])
    plant.command(0.0, u)
    applied = tick(plant, 0.2)  # the command is exactly cmd_timeout old at 0.2 s: still held
    assert all(np.array_equal(a, u) for a in applied) and not plant.failsafe
    applied = tick(plant, 1.0)
    assert plant.failsafe and all(np.array_equal(a, np.zeros(3)) for a in applied)
    np.testing.assert_array_equal(plant.held_command, u)  # held, not applied
    # Levelled off: the roll and pitch loops settle back to 0 (eq. 6 under u = 0).
    assert abs(plant.truth().attitude[0]) < 0.01 and abs(plant.truth().rates[2]) < 0.2
    plant.command(1.0, -u)
    assert not plant.failsafe
    assert all(np.array_equal(a, -u) for a in tick(plant, 1.1))


def test_the_failsafe_also_acts_when_no_command_ever_came() -> None:
    plant = PlantCore(replace(QUIET, cmd_timeout=0.1), np.random.default_rng(0), t0=5.0)
    tick(plant, 5.05)
    assert not plant.failsafe
    tick(plant, 5.2)
    assert plant.failsafe


def test_reset_clears_the_held_command_and_the_failsafe() -> None:
    plant = PlantCore(replace(QUIET, cmd_timeout=0.1), np.random.default_rng(0))
    plant.command(0.0, np.array([0.05, 0.0, 0.0]))
    tick(plant, 0.5)
    assert plant.failsafe
    plant.reset()
    assert not plant.failsafe and not plant.held_command.any()


@pytest.mark.parametrize(("t", "u", "word"), [(math.nan, [0.0, 0.0, 0.0], "t"), (0.0, [0.0, 0.0], "shape"),
                                              (0.0, [0.0, math.inf, 0.0], "finite")])
def test_a_bad_command_raises_value_error_and_keeps_the_held_one(t: float, u: list[float], word: str) -> None:
    plant = PlantCore(QUIET, np.random.default_rng(0))
    plant.command(0.0, np.array([0.01, 0.0, 0.0]))
    with pytest.raises(ValueError, match=word):
        plant.command(t, np.array(u))
    np.testing.assert_array_equal(plant.held_command, [0.01, 0.0, 0.0])


def test_the_held_command_is_the_plants_own_copy_checked_once() -> None:
    """advance() applies the held command without checking it again: the array command() was given,
    changed by its caller afterwards (to a non-finite value here), must not reach the truth."""
    plant, twin = PlantCore(QUIET, np.random.default_rng(0)), PlantCore(QUIET, np.random.default_rng(0))
    u = np.array([0.01, 0.0, 0.0])
    plant.command(0.0, u)
    twin.command(0.0, u.copy())
    u[0] = math.nan
    np.testing.assert_array_equal(plant.advance(0.1), [0.01, 0.0, 0.0])
    twin.advance(0.1)
    np.testing.assert_array_equal(plant.model_state(), twin.model_state())
