"""The range-domain filter (services/estimator/range_filter.py, generic constant-velocity model, 2D)
on real two-way ranges: 60 s of the LIAS-CUHKSZ planar dataset's fast run (tests/data/lias, tag 0,
8 anchors at 20 Hz, a trolley at about 0.5 m/s), against motion capture, beside the per-epoch 2.5D
least-squares fix (services/uwb/multilateration.py). Truth and clock offset as in
tests/unit/test_uwb_real_data.py: tag 0's lever arm rotated by the heading, motion-capture time = UWB
time + d with d from the ranges alone, z held at the tag's median height.

Tuning: range_std 0.06 m (the links' robust noise against motion capture, 0.054 to 0.072 m),
accel_noise 1.0 m/s^2/sqrt(Hz) (a pushed trolley), bias_prior_std 0.3 m (uncalibrated radios: antenna
delays give 0.1 to 0.3 m per link), everything else the defaults; none was tuned on these errors
(sensitivity below). Started at the first epoch's fix, validated by validate_fix; no
re-initialisation. Horizontal error over all 1200 epochs (m), measured:

| estimator                                     | RMSE  | median | p95   |
|-----------------------------------------------|-------|--------|-------|
| least-squares fix per epoch                   | 0.201 | 0.158  | 0.314 |
| range filter (bias states, robust)            | 0.081 | 0.063  | 0.123 |
| range filter, no bias states                  | 0.300 | 0.278  | 0.416 |
| plain range EKF (weights 1, no gate, R fixed) | 0.095 | 0.062  | 0.130 |
| plain range EKF, no bias states               | 0.190 | 0.156  | 0.313 |

The bias states are what buys the accuracy: every link reads +0.16 to +0.31 m long (medians against
the truth), and without bias states the robust filter is worse than the fix (it rejects 28 % of the
ranges, choosing among mutually inconsistent links, and is lost in 20 % of the epochs). With them it
learns each link's bias to within 0.025 m by the end and rejects 0.3 % of the ranges. Sensitivity
(RMSE): bias_prior_std 0.1 m 0.077, 0.02 m 0.103; accel_noise 0.5 or 2.0: 0.081; range_std 0.05 or
0.1: 0.082, 0.077; bias_walk 0.01 m/sqrt(s): 0.073; adaptive_noise off: 0.081 (no link is that noisy).
Bounds below leave about 25 % margin over these measurements.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from uwbquad.services.estimator.range_filter import RangeFilterParams, RangeTrack, filter_ranges, validate_fix
from uwbquad.services.uwb.multilateration import Multilaterator
from uwbquad.services.uwb.replay import (
    LIAS_ANCHORS,
    LIAS_TAG_OFFSETS,
    estimate_clock_offset,
    lias_heading,
    lias_tag_positions,
    load_lias_mocap,
    load_lias_uwb,
    range_errors,
)

DATA = Path(__file__).resolve().parents[1] / "data" / "lias"
TAG = 0


@pytest.fixture(scope="module")
def recording() -> dict[str, Any]:
    t_uwb, ranges = load_lias_uwb(DATA / "UWB_dynamic_exp_fast.csv")
    t_mc, body, quat = load_lias_mocap(DATA / "motion_capture_dynamic_exp_fast.csv")
    heading = lias_heading(quat)
    r = ranges[:, :, TAG]
    offset, _ = estimate_clock_offset(t_uwb, r, LIAS_ANCHORS, t_mc, body, heading, LIAS_TAG_OFFSETS[TAG],
                                      np.arange(-0.5, 0.5, 0.01))
    truth = lias_tag_positions(t_uwb + offset, t_mc, body, heading, LIAS_TAG_OFFSETS[TAG])
    altitude = float(np.median(body[:, 2]) + LIAS_TAG_OFFSETS[TAG, 2])
    ml = Multilaterator(LIAS_ANCHORS, "2.5d", known_altitude=altitude)
    fixes = np.array([ml.solve(np.nan_to_num(x), ~np.isnan(x)).position for x in r])
    return dict(t=t_uwb, ranges=r, truth=truth, altitude=altitude, fixes=fixes)


def lias_params(altitude: float, **changes: object) -> RangeFilterParams:
    args: dict[str, object] = {"dim": 2, "altitude": altitude, "range_std": 0.06, "accel_noise": 1.0,
                               "bias_prior_std": 0.3}
    args.update(changes)
    return RangeFilterParams(**args)  # type: ignore[arg-type]


def run(rec: dict[str, Any], **changes: object) -> RangeTrack:
    params = lias_params(rec["altitude"], **changes)
    start = rec["fixes"][0, :2]
    return filter_ranges(rec["t"], rec["ranges"], LIAS_ANCHORS, params, start, np.eye(2) * 0.3**2)


@pytest.fixture(scope="module")
def track(recording: dict[str, Any]) -> RangeTrack:
    return run(recording)


def horizontal_error(p: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return np.hypot(p[:, 0] - truth[:, 0], p[:, 1] - truth[:, 1])


def rmse(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(e**2)))


def test_the_start_is_a_validated_fix(recording: dict[str, Any]) -> None:
    rec = recording
    params = lias_params(rec["altitude"])
    z = rec["ranges"][0]
    check = validate_fix(rec["fixes"][0, :2], LIAS_ANCHORS, z, params, bias_var=np.full(8, 0.3**2))
    assert check.ok and check.n_used == 8
    # Without the bias prior's variance the same fix is inconsistent with 0.06 m ranges: the links' biases.
    assert not validate_fix(rec["fixes"][0, :2], LIAS_ANCHORS, z, params).ok


def test_range_filter_beats_the_per_epoch_fix_on_the_recording(recording: dict[str, Any], track: RangeTrack) -> None:
    rec = recording
    err = horizontal_error(track.position, rec["truth"])
    fix_err = horizontal_error(rec["fixes"], rec["truth"])
    assert rmse(err) < 0.10                      # measured 0.081 m
    assert np.median(err) < 0.08                 # measured 0.063 m
    assert np.percentile(err, 95) < 0.155        # measured 0.123 m
    assert rmse(err) < 0.5 * rmse(fix_err)       # measured 0.40 x (fix RMSE 0.201 m); the goal is 0.6 x
    assert track.rejected < 0.01 * track.updates  # measured 26 of 9598
    assert not track.lost.any()


def test_bias_states_learn_each_links_excess_range(recording: dict[str, Any], track: RangeTrack) -> None:
    rec = recording
    link_bias = np.nanmedian(range_errors(rec["ranges"], LIAS_ANCHORS, rec["truth"]), axis=0)
    assert np.all((link_bias > 0.1) & (link_bias < 0.4))  # +0.16 to +0.31 m
    np.testing.assert_allclose(track.bias[-1], link_bias, atol=0.04)  # measured within 0.025 m


def test_without_bias_states_the_range_filter_loses_its_advantage(recording: dict[str, Any],
                                                                  track: RangeTrack) -> None:
    rec = recording
    with_bias = rmse(horizontal_error(track.position, rec["truth"]))
    without = rmse(horizontal_error(run(rec, estimate_biases=False).position, rec["truth"]))
    plain = rmse(horizontal_error(run(rec, kernel_efficiency=1.0, gate_prob=0.0, adaptive_noise=False,
                                      estimate_biases=False).position, rec["truth"]))
    assert without > 2.5 * with_bias   # measured 0.300 against 0.081 m
    assert plain > 2.0 * with_bias     # measured 0.190 m, about the fix's 0.201 m
