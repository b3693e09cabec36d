"""The range estimator's hover motion model: eq. 4's acceleration from the IMU attitude against the
linearised eq. 5 of common.model, the held inputs integrated piecewise against a hand integration,
and a late range fused at its own stamp exactly as when it comes on time."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from uwbquad.common.config import EstimatorConfig, UwbConfig
from uwbquad.common.model import GRAVITY, PHI, PSI, THETA, X_DOT, Y_DOT, continuous_model
from uwbquad.common.vocabulary import EstimatorKind, RangeMotion
from uwbquad.services.estimator.range_core import RangeEstimatorCore, hover_acceleration

ANCHORS = np.array([a.position for a in UwbConfig().anchors])
IDS = [a.id for a in UwbConfig().anchors]


@pytest.mark.parametrize("psi", [0.0, 0.7, -2.0])
def test_small_tilts_give_the_linearised_translation_of_eq_5(psi: float) -> None:
    A, _ = continuous_model(psi0=psi)
    att = np.array([0.002, -0.003, psi])
    lin = np.array([A[X_DOT, PHI] * att[0] + A[X_DOT, THETA] * att[1],
                    A[Y_DOT, PHI] * att[0] + A[Y_DOT, THETA] * att[1]])
    np.testing.assert_allclose(hover_acceleration(att), lin, rtol=1e-4)
    assert A[X_DOT, PSI] == 0.0


def test_a_pure_pitch_tilts_the_held_thrust_by_tan_theta() -> None:
    # Altitude held: the vertical thrust m g cancels gravity, the horizontal part is m g tan(theta).
    np.testing.assert_allclose(hover_acceleration(np.array([0.0, 0.3, 0.0])), [GRAVITY * math.tan(0.3), 0.0],
                               atol=1e-12)


def _core() -> RangeEstimatorCore:
    core = RangeEstimatorCore(EstimatorConfig(kind=EstimatorKind.RANGE_MCC, range_motion=RangeMotion.HOVER))
    core.set_layout(IDS, ANCHORS)
    return core


def _start(core: RangeEstimatorCore, tag: np.ndarray, t: float) -> None:
    r = np.linalg.norm(ANCHORS - tag, axis=1)
    core.on_ranges(t, IDS, r.tolist(), [True] * len(IDS))
    assert core.on_fix(t, tag.tolist(), len(IDS))


def test_held_inputs_are_integrated_piecewise_from_stamp_to_stamp() -> None:
    core = _core()
    tag = np.array([3.0, 3.0, 1.0])
    _start(core, tag, 0.0)
    a1, a2 = np.array([0.0, 0.1, 0.0]), np.array([-0.05, 0.0, 0.0])
    core.on_imu(0.0, a1)
    core.on_imu(0.01, a2)
    f = core.filter
    assert f is not None
    p0, v0 = f.estimate().position.copy(), f.estimate().velocity.copy()
    core.on_ranges(0.03, [], [], [])  # no range: a pure prediction to 0.03 s
    g1, g2 = hover_acceleration(a1), hover_acceleration(a2)
    v1 = v0 + g1 * 0.01
    p1 = p0 + v0 * 0.01 + 0.5 * g1 * 0.01**2
    p2 = p1 + v1 * 0.02 + 0.5 * g2 * 0.02**2
    np.testing.assert_allclose(f.estimate().position, p2, atol=1e-12)
    np.testing.assert_allclose(f.estimate().velocity, v1 + g2 * 0.02, atol=1e-12)


def test_a_late_range_is_fused_at_its_own_stamp() -> None:
    tag = np.array([3.0, 3.0, 1.0])
    on_time, late = _core(), _core()
    for core in (on_time, late):
        _start(core, tag, 0.0)
    rng = np.random.default_rng(1)
    atts = [np.array([0.01 * rng.standard_normal(), 0.01 * rng.standard_normal(), 0.1]) for _ in range(30)]
    r = (np.linalg.norm(ANCHORS - tag, axis=1) + 0.03 * rng.standard_normal(len(IDS))).tolist()
    for k, att in enumerate(atts[:10]):
        on_time.on_imu(0.01 * k, att)
    on_time.on_ranges(0.095, IDS, r, [True] * len(IDS))
    for k, att in enumerate(atts):  # the IMU runs 0.2 s ahead of the range
        late.on_imu(0.01 * k, att)
    late.on_ranges(0.095, IDS, r, [True] * len(IDS))
    assert on_time.filter is not None and late.filter is not None
    np.testing.assert_array_equal(on_time.filter.state, late.filter.state)
    np.testing.assert_array_equal(on_time.filter.covariance, late.filter.covariance)
    # Predicted ahead to the IMU's time, the late filter's estimate moves on; its belief does not.
    before = late.filter.state.copy()
    state, _ = late.estimate(atts[-1], np.zeros(3), ahead_to=0.29)
    np.testing.assert_array_equal(late.filter.state, before)
    assert not np.allclose(state[[6, 8]], before[:2])


def test_an_estimate_ahead_equals_a_predicted_copy_and_leaves_the_filter_as_it_was() -> None:
    tag = np.array([3.0, 3.0, 1.0])
    peeked, plain = _core(), _core()
    rng = np.random.default_rng(2)
    atts = [np.array([0.01 * rng.standard_normal(), 0.01 * rng.standard_normal(), 0.1]) for _ in range(40)]
    for core in (peeked, plain):
        _start(core, tag, 0.0)
        for k, att in enumerate(atts[:30]):
            core.on_imu(0.01 * k, att)
    r = (np.linalg.norm(ANCHORS - tag, axis=1) + 0.03 * rng.standard_normal(len(IDS))).tolist()
    for core in (peeked, plain):
        core.on_ranges(0.095, IDS, r, [True] * len(IDS))
    assert peeked.filter is not None and plain.filter is not None
    # The estimate ahead is the belief of a copy predicted there under the held inputs.
    copy_core = copy.deepcopy(peeked)
    assert copy_core.filter is not None
    copy_core._advance(copy_core.filter, 0.095, 0.29)
    state, cov = peeked.estimate(atts[29], np.zeros(3), ahead_to=0.29)
    motion = copy_core.filter.estimate()
    np.testing.assert_array_equal(state[[6, 8, 7, 9]], np.concatenate([motion.position, motion.velocity]))
    np.testing.assert_array_equal(cov[np.ix_([6, 8], [6, 8])], motion.covariance[:2, :2])
    # ... and the filter that peeked goes on exactly as one that did not (state, covariance, timing).
    for core in (peeked, plain):
        for k, att in enumerate(atts[30:], start=30):
            core.on_imu(0.01 * k, att)
        core.on_ranges(0.345, IDS, r, [True] * len(IDS))
    np.testing.assert_array_equal(peeked.filter.state, plain.filter.state)
    np.testing.assert_array_equal(peeked.filter.covariance, plain.filter.covariance)
    assert peeked.filter._elapsed == plain.filter._elapsed and peeked.filter._unsettled == plain.filter._unsettled
