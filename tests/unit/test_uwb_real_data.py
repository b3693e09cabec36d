"""The multilateration on real two-way ranges: 60 s of the LIAS-CUHKSZ planar dataset's fast run
(tests/data/lias, see SUBSET.md there), tag 0, against motion capture.

How the comparison is made:
- anchors are coplanar (z 1.042 to 1.046 m), so only a 2.5D fix exists; z is held at the tag's
  height, the median motion-capture body height plus the tag's 1 mm offset (a constant: on the
  drone the autopilot's altitude plays this part);
- the truth is tag 0's position, not the body origin: the README's body-frame offset
  (-0.069, -0.142) m (0.16 m long) rotated by the heading from the quaternion (services.uwb.replay);
- clocks: motion-capture time = UWB time + d, d estimated from the ranges alone (robust range error
  after each link's median bias is removed), then the motion capture is interpolated at UWB time + d.

Measured on this window (20 Hz, 1200 fixes): d = 0.12 s; median horizontal error 0.159 m, 90th
percentile 0.285 m; 0.27 m against the body origin instead of the tag. The error is dominated by the
ranges' per-link biases (+0.16 to +0.31 m, unequal between links, so they do not cancel): with each
link's median bias removed (estimated in-sample against the motion capture) the median error is
0.055 m, in line with the range noise (robust std 0.06 m) times the horizontal DOP (about 0.7). The
bounds below leave about 25 % margin over these measurements.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from uwbquad.common.errors import GeometryError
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
GRID = np.arange(-0.5, 0.5, 0.01)  # s


@pytest.fixture(scope="module")
def flight() -> dict[str, Any]:
    t_uwb, ranges = load_lias_uwb(DATA / "UWB_dynamic_exp_fast.csv")
    t_mc, body, quat = load_lias_mocap(DATA / "motion_capture_dynamic_exp_fast.csv")
    heading = lias_heading(quat)
    r = ranges[:, :, TAG]
    offset, score = estimate_clock_offset(t_uwb, r, LIAS_ANCHORS, t_mc, body, heading, LIAS_TAG_OFFSETS[TAG], GRID)
    truth = lias_tag_positions(t_uwb + offset, t_mc, body, heading, LIAS_TAG_OFFSETS[TAG])
    altitude = float(np.median(body[:, 2]) + LIAS_TAG_OFFSETS[TAG, 2])
    return dict(t_uwb=t_uwb, ranges=r, t_mc=t_mc, body=body, quat=quat, heading=heading, offset=offset,
                score=score, truth=truth, altitude=altitude)


def fixes(ranges: np.ndarray, altitude: float) -> np.ndarray:
    ml = Multilaterator(LIAS_ANCHORS, "2.5d", known_altitude=altitude)
    out = np.empty((len(ranges), 3))
    for k, r in enumerate(ranges):
        fix = ml.solve(np.nan_to_num(r), ~np.isnan(r))
        assert fix.ok, (k, fix.reason)
        out[k] = fix.position
    return out


def horizontal_error(p: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return np.hypot(p[:, 0] - truth[:, 0], p[:, 1] - truth[:, 1])


def test_lias_anchors_are_coplanar_so_the_3d_fix_is_refused() -> None:
    with pytest.raises(GeometryError, match="coplanar"):
        Multilaterator(LIAS_ANCHORS, "3d")
    Multilaterator(LIAS_ANCHORS, "2.5d", known_altitude=0.97)


def test_loaders_read_the_copied_subset(flight: dict[str, Any]) -> None:
    t_uwb, ranges, t_mc = flight["t_uwb"], flight["ranges"], flight["t_mc"]
    assert ranges.shape == (1200, 8)
    assert np.median(np.diff(t_uwb)) == pytest.approx(0.05, abs=0.005)
    assert np.all(np.diff(t_mc) > 0) and t_mc[0] < t_uwb[0] and t_mc[-1] > t_uwb[-1]
    assert np.nanmin(ranges) > 0 and np.nanmax(ranges) < 12
    np.testing.assert_allclose(np.linalg.norm(flight["quat"], axis=1), 1.0, atol=1e-3)
    # The heading reading of replay.lias_heading: components 0 and 3 carry no rotation.
    assert np.abs(flight["quat"][:, [0, 3]]).max() < 0.05


def test_clock_offset_of_the_fast_run_is_about_a_tenth_of_a_second(flight: dict[str, Any]) -> None:
    assert 0.05 <= flight["offset"] <= 0.2  # measured 0.12 s; SOURCE.md says about 0.15 s


def test_tag_lever_arm_with_the_quaternion_heading_explains_the_ranges_best(flight: dict[str, Any]) -> None:
    f = flight
    args = (f["t_uwb"], f["ranges"], LIAS_ANCHORS, f["t_mc"], f["body"])
    tx, ty, tz = LIAS_TAG_OFFSETS[TAG]
    alternatives = {
        "no lever arm": (f["heading"], None),
        "heading negated": (-f["heading"], LIAS_TAG_OFFSETS[TAG]),
        "offset y mirrored": (f["heading"], np.array([tx, -ty, tz])),
    }
    for name, (heading, offset) in alternatives.items():
        _, score = estimate_clock_offset(*args, heading, offset, GRID)
        assert f["score"] < 0.7 * score, name  # measured 0.042 m against 0.10 to 0.21 m


def test_25d_fix_of_tag_0_matches_motion_capture(flight: dict[str, Any]) -> None:
    err = horizontal_error(fixes(flight["ranges"], flight["altitude"]), flight["truth"])
    assert np.median(err) < 0.20   # measured 0.159 m
    assert np.percentile(err, 90) < 0.35  # measured 0.285 m
    body = lias_tag_positions(flight["t_uwb"] + flight["offset"], flight["t_mc"], flight["body"],
                              flight["heading"], None)
    assert np.median(horizontal_error(fixes(flight["ranges"], flight["altitude"]), body)) > np.median(err)


def test_25d_fix_error_is_mostly_the_per_link_range_bias(flight: dict[str, Any]) -> None:
    e = range_errors(flight["ranges"], LIAS_ANCHORS, flight["truth"])
    bias = np.nanmedian(e, axis=0)
    assert np.all((bias > 0.1) & (bias < 0.4))  # measured +0.16 to +0.31 m
    err = horizontal_error(fixes(flight["ranges"] - bias, flight["altitude"]), flight["truth"])
    assert np.median(err) < 0.08  # measured 0.055 m
