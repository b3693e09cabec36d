"""Multilateration against closed forms: exact fixes on noiseless ranges, the error on noisy ranges
against sigma * PDOP (PDOP from a finite-difference Jacobian, or in closed form for symmetric
layouts), and clean failures and refusals."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.optimize

from uwbquad.common.config import UwbConfig
from uwbquad.common.errors import ConfigError, GeometryError
from uwbquad.services.uwb.multilateration import Multilaterator, position_dop

ROOM = np.array([a.position for a in UwbConfig().anchors])  # the default six, at mixed heights
ALL = np.ones(len(ROOM), dtype=bool)


def true_ranges(anchors: np.ndarray, p: np.ndarray) -> np.ndarray:
    return np.sqrt(((anchors - p) ** 2).sum(axis=1))


def fd_pdop(anchors: np.ndarray, p: np.ndarray, dims: int = 3, h: float = 1e-6) -> float:
    """sqrt(trace((J^T J)^-1)) with J the central-difference Jacobian of the ranges over the first
    `dims` coordinates: an oracle independent of the module's own line-of-sight formula."""
    J = np.empty((len(anchors), dims))
    for j in range(dims):
        e = np.zeros(3)
        e[j] = h
        J[:, j] = (true_ranges(anchors, p + e) - true_ranges(anchors, p - e)) / (2 * h)
    return math.sqrt(np.trace(np.linalg.inv(J.T @ J)))


def test_noiseless_3d_fix_is_exact_at_points_across_the_room() -> None:
    ml = Multilaterator(ROOM, "3d")
    rng = np.random.default_rng(1)
    for p in rng.uniform([0.5, 0.5, 0.3], [5.5, 5.5, 2.2], size=(50, 3)):
        ml.reset()
        fix = ml.solve(true_ranges(ROOM, p), ALL)
        assert fix.ok and fix.reason == "ok" and fix.n_used == 6
        np.testing.assert_allclose(fix.position, p, atol=1e-9, rtol=0)
        assert fix.residual_rms < 1e-9


@pytest.mark.parametrize("offset", [(3.0, -2.0, 1.5), (-40.0, 25.0, 30.0), (1e3, 1e3, -1e3)])
def test_noiseless_3d_fix_is_exact_from_a_poor_initial_guess(offset: tuple[float, float, float]) -> None:
    p = np.array([2.0, 4.0, 1.0])
    fix = Multilaterator(ROOM, "3d").solve(true_ranges(ROOM, p), ALL, guess=p + np.array(offset))
    assert fix.ok
    np.testing.assert_allclose(fix.position, p, atol=1e-9, rtol=0)


@pytest.mark.parametrize("guess", [None, (5.0, 1.0, 0.0), (-60.0, 80.0, 1.0)])
def test_noiseless_25d_fix_is_exact_with_z_at_the_known_altitude(guess: tuple[float, ...] | None) -> None:
    p = np.array([1.3, 4.7, 1.2])
    ml = Multilaterator(ROOM, "2.5d", known_altitude=1.2)
    fix = ml.solve(true_ranges(ROOM, p), ALL, guess=None if guess is None else np.array(guess))
    assert fix.ok and fix.n_used == 6
    np.testing.assert_allclose(fix.position, p, atol=1e-9, rtol=0)


def test_25d_fix_works_on_coplanar_anchors_with_the_tag_below_them() -> None:
    flat = np.array([[0, 0, 2.5], [6, 0, 2.5], [6, 6, 2.5], [0, 6, 2.5], [3, -1, 2.5]], dtype=float)
    p = np.array([2.2, 3.1, 1.0])
    fix = Multilaterator(flat, "2.5d", known_altitude=1.0).solve(true_ranges(flat, p), np.ones(5, bool))
    np.testing.assert_allclose(fix.position, p, atol=1e-9, rtol=0)


@pytest.mark.parametrize("mode", ["3d", "2.5d"])
@pytest.mark.parametrize("bias", [0.0, 0.8])
def test_fix_on_noisy_biased_ranges_is_scipys_least_squares_minimiser(mode: str, bias: float) -> None:
    # Includes 5-anchor subsets, where plain Gauss-Newton converges slowly in 3d, and NLOS-like
    # biases on 20 % of the ranges, where the full Hessian is not always positive definite. Each
    # solve starts as in tracking: from a previous fix 10 cm off, given to scipy too. The default
    # stopping rule leaves an error of about rtol (1e-3) times the residual RMS; a tight rtol reaches
    # scipy's minimiser.
    rng = np.random.default_rng(5)
    fast = Multilaterator(ROOM, mode, known_altitude=1.1)
    tight = Multilaterator(ROOM, mode, known_altitude=1.1, rtol=1e-9, max_iter=50)
    dims = 3 if mode == "3d" else 2
    for _ in range(30):
        p = rng.uniform([1.0, 1.0, 0.5], [5.0, 5.0, 2.0])
        if mode == "2.5d":
            p[2] = 1.1
        guess = p + rng.normal(0.0, 0.1, 3)
        valid = np.ones(6, dtype=bool)
        valid[rng.integers(6)] = rng.random() < 0.5
        r = true_ranges(ROOM, p) + 0.05 * rng.standard_normal(6) + np.where(rng.random(6) < 0.2, bias, 0.0)

        def residual(q: np.ndarray, r: np.ndarray = r, valid: np.ndarray = valid) -> np.ndarray:
            full = np.append(q, 1.1) if dims == 2 else q
            return (r - true_ranges(ROOM, full))[valid]

        ref = scipy.optimize.least_squares(residual, guess[:dims], xtol=1e-15, ftol=1e-15, gtol=1e-15)
        rms = math.sqrt(np.mean(ref.fun**2))
        fix = fast.solve(r, valid, guess=guess)
        assert fix.ok
        assert np.abs(fix.position[:dims] - ref.x).max() < 3e-3 * rms
        assert fix.residual_rms == pytest.approx(rms, rel=1e-3)
        fix = tight.solve(r, valid, guess=guess)
        np.testing.assert_allclose(fix.position[:dims], ref.x, atol=1e-7, rtol=0)  # scipy's own precision


def test_invalid_nan_and_negative_ranges_are_left_out_of_the_fix() -> None:
    p = np.array([2.5, 2.0, 1.4])
    r = true_ranges(ROOM, p)
    r[1], r[3] = 99.0, np.nan
    r[4] = -1.0  # negative: not a range
    valid = np.array([True, False, True, True, True, True])  # 99 m flagged invalid
    fix = Multilaterator(ROOM, "2.5d", known_altitude=1.4).solve(r, valid)
    assert fix.ok and fix.n_used == 3
    np.testing.assert_allclose(fix.position, p, atol=1e-9, rtol=0)


def test_warm_start_is_the_last_fix_and_reset_forgets_it() -> None:
    ml = Multilaterator(ROOM, "3d")
    assert ml.last_position is None
    p = np.array([2.0, 4.0, 1.0])
    fix = ml.solve(true_ranges(ROOM, p), ALL)
    np.testing.assert_array_equal(ml.last_position, fix.position)
    # From the last fix the next one (the tag 2 cm away) needs few iterations.
    assert ml.solve(true_ranges(ROOM, p + 0.02), ALL).iterations <= 4
    ml.reset()
    assert ml.last_position is None
    with pytest.raises(ValueError, match="read-only"):
        fix.position[0] = 1.0


def test_symmetric_octahedron_pdop_has_the_closed_form_sqrt_3_over_2() -> None:
    c = np.array([1.0, 2.0, 3.0])
    octa = c + 4.0 * np.vstack([np.eye(3), -np.eye(3)])
    # Unit vectors +-e_x, +-e_y, +-e_z: H^T H = 2 I, PDOP = sqrt(3 / 2); horizontally, HDOP = 1.
    assert position_dop(octa, c) == pytest.approx(math.sqrt(1.5), rel=1e-12)
    assert position_dop(octa, c, "2.5d") == pytest.approx(1.0, rel=1e-12)


def test_pdop_matches_a_finite_difference_jacobian() -> None:
    rng = np.random.default_rng(7)
    for p in rng.uniform([0.5, 0.5, 0.3], [5.5, 5.5, 2.2], size=(10, 3)):
        assert position_dop(ROOM, p) == pytest.approx(fd_pdop(ROOM, p), rel=1e-6)
        assert position_dop(ROOM, p, "2.5d") == pytest.approx(fd_pdop(ROOM, p, dims=2), rel=1e-6)
    assert position_dop(ROOM[:2], np.array([1.0, 1.0, 1.0])) == math.inf  # 2 anchors: no 3d fix


def _mc_rms(ml: Multilaterator, anchors: np.ndarray, p: np.ndarray, sigma: float, trials: int,
            dims: int) -> float:
    rng = np.random.default_rng(2024)
    r0 = true_ranges(anchors, p)
    valid = np.ones(len(anchors), dtype=bool)
    err2 = np.empty(trials)
    for k in range(trials):
        fix = ml.solve(r0 + sigma * rng.standard_normal(len(anchors)), valid)
        assert fix.ok
        err2[k] = ((fix.position - p)[:dims] ** 2).sum()
    return math.sqrt(err2.mean())


@pytest.mark.parametrize("mode,dims", [("3d", 3), ("2.5d", 2)])
def test_noisy_fix_rms_error_is_sigma_times_pdop(mode: str, dims: int) -> None:
    # First-order theory: cov = sigma^2 (H^T H)^-1, so RMS error = sigma * DOP. 2000 trials estimate
    # the RMS to about 1 %; 10 % leaves room for the second-order terms at sigma = 3 cm.
    sigma = 0.03
    p = np.array([2.0, 4.0, 1.0])
    rms = _mc_rms(Multilaterator(ROOM, mode, known_altitude=1.0), ROOM, p, sigma, 2000, dims)
    assert rms == pytest.approx(sigma * fd_pdop(ROOM, p, dims=dims), rel=0.10)


def test_noisy_fix_rms_error_on_the_octahedron_is_sigma_sqrt_3_over_2() -> None:
    c = np.array([1.0, 2.0, 3.0])
    octa = c + 4.0 * np.vstack([np.eye(3), -np.eye(3)])
    rms = _mc_rms(Multilaterator(octa, "3d"), octa, c, 0.05, 2000, 3)
    assert rms == pytest.approx(0.05 * math.sqrt(1.5), rel=0.10)


def test_too_few_valid_ranges_fail_cleanly_with_a_reason() -> None:
    p = np.array([2.0, 4.0, 1.0])
    r = true_ranges(ROOM, p)
    three = np.array([True, True, True, False, False, False])
    fix = Multilaterator(ROOM, "3d").solve(r, three)
    assert not fix.ok and fix.reason == "too_few_anchors" and fix.n_used == 3
    assert np.all(np.isnan(fix.position))
    fix = Multilaterator(ROOM, "2.5d").solve(r, np.array([True, False, True, False, False, False]))
    assert not fix.ok and fix.reason == "too_few_anchors" and fix.n_used == 2
    assert Multilaterator(ROOM, "2.5d").solve(r, three).ok


def test_singular_geometry_of_the_valid_anchors_fails_cleanly() -> None:
    # Four anchors on the floor plus two high ones: a 3d layout, but the floor four alone are coplanar.
    anchors = np.array([[0, 0, 0], [6, 0, 0], [6, 6, 0], [0, 6, 0], [0, 3, 3], [6, 3, 2]], dtype=float)
    floor = np.array([True, True, True, True, False, False])
    p = np.array([3.0, 3.0, 0.0])  # in their plane: H^T H is singular there
    fix = Multilaterator(anchors, "3d").solve(true_ranges(anchors, p), floor)
    assert not fix.ok and fix.reason == "degenerate"
    # Three collinear anchors for 2.5d, the tag on their line.
    line = np.array([True, False, False, True, True, False])  # x = 0
    q = np.array([0.0, 4.0, 1.0])
    fix = Multilaterator(anchors, "2.5d", known_altitude=1.0).solve(true_ranges(anchors, q), line)
    assert not fix.ok and fix.reason == "degenerate"


def test_coplanar_anchors_are_refused_for_a_3d_fix_with_a_clear_message() -> None:
    flat = ROOM.copy()
    flat[:, 2] = 1.5
    with pytest.raises(GeometryError, match=r"coplanar for a 3d fix.*2\.5d"):
        Multilaterator(flat, "3d")
    tilted = flat @ np.array([[1, 0, 0], [0, 0.8, 0.6], [0, -0.6, 0.8]])  # coplanar, not horizontal
    with pytest.raises(GeometryError, match="coplanar"):
        Multilaterator(tilted, "3d")
    Multilaterator(flat, "2.5d")  # fine for 2.5d


def test_collinear_anchors_are_refused_for_a_25d_fix() -> None:
    line = np.array([[0, 0, 1], [1, 1, 2], [2, 2, 0.5], [4, 4, 2.2]], dtype=float)
    with pytest.raises(GeometryError, match="collinear"):
        Multilaterator(line, "2.5d")


@pytest.mark.parametrize("anchors,exc,match", [
    (np.zeros((5, 2)), ConfigError, r"shape \(n, 3\)"),
    (np.zeros(3), ConfigError, r"shape \(n, 3\)"),
    ([[0, 0, 0], [1, "a", 0]], ConfigError, "numbers"),
    (np.where(np.arange(18).reshape(6, 3) == 7, np.nan, ROOM), ConfigError, r"rows \[2\] are not finite"),
    (np.vstack([ROOM, ROOM[2]]), GeometryError, "anchors 2 and 6 have the same position"),
    (ROOM[:3], GeometryError, "at least 4 anchors"),
])
def test_malformed_anchor_layouts_are_refused_at_construction(anchors: object, exc: type, match: str) -> None:
    with pytest.raises(exc, match=match):
        Multilaterator(anchors, "3d")  # type: ignore[arg-type]


def test_bad_mode_and_input_shapes_raise() -> None:
    with pytest.raises(ConfigError, match="mode"):
        Multilaterator(ROOM, "2d")
    with pytest.raises(ConfigError, match="known_altitude"):
        Multilaterator(ROOM, "2.5d", known_altitude=math.nan)
    ml = Multilaterator(ROOM)
    with pytest.raises(ConfigError, match=r"shape \(6,\)"):
        ml.solve(np.ones(5), np.ones(5, dtype=bool))
    with pytest.raises(ConfigError, match="guess"):
        ml.solve(np.ones(6), ALL, guess=np.array([np.nan, 0.0, 0.0]))
