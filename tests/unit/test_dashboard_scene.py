"""The dashboard's geometry: attitude quaternions, room bounds, anchor states and rays."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from uwbquad.common.messages import RangeSet, TdoaSet
from uwbquad.dashboard.scene import (
    ANCHOR_COLOURS,
    RAY_INVALID,
    RAY_LOS,
    RAY_NLOS,
    AnchorState,
    classify_anchors,
    euler_to_wxyz,
    polyline_segments,
    ray_segments,
    room_bounds,
)

angle = st.floats(min_value=-np.pi, max_value=np.pi, allow_nan=False)


@given(angle, st.floats(min_value=-1.5, max_value=1.5), angle)
def test_euler_to_wxyz_matches_scipy_intrinsic_zyx(roll: float, pitch: float, yaw: float) -> None:
    q = euler_to_wxyz(roll, pitch, yaw)
    expected = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_quat(scalar_first=True)
    # q and -q are the same rotation.
    assert np.allclose(q, expected, atol=1e-12) or np.allclose(q, -expected, atol=1e-12)


def test_yaw_quarter_turn_points_the_body_x_axis_north() -> None:
    q = euler_to_wxyz(0.0, 0.0, np.pi / 2)
    body_x_in_world = Rotation.from_quat(q, scalar_first=True).apply([1.0, 0.0, 0.0])
    assert np.allclose(body_x_in_world, [0.0, 1.0, 0.0])


def test_room_bounds_are_the_anchor_box_grown_by_the_margin() -> None:
    p = np.array([[0.0, 0.0, 2.5], [6.0, 0.0, 0.4], [6.0, 6.0, 2.5], [3.0, -0.5, 1.6]])
    b = room_bounds(p, margin=0.5)
    assert (b.x_min, b.x_max, b.y_min, b.y_max) == (-0.5, 6.5, -1.0, 6.5)
    assert b.contains(6.5, -1.0)
    assert not b.contains(6.51, 3.0)


def test_room_bounds_refuses_no_anchors() -> None:
    with pytest.raises(ValueError, match="at least one anchor"):
        room_bounds(np.zeros((0, 3)))


def _ranges(valid: list[bool], nlos: list[bool]) -> RangeSet:
    n = len(valid)
    return RangeSet(stamp=0.0, anchor_ids=list(range(n)), ranges=[1.0] * n, valid=valid, nlos=nlos)


def test_anchor_states_dropped_beats_occluded_beats_line_of_sight() -> None:
    ranges = _ranges(valid=[True, True, False, True], nlos=[False, True, True, False])
    states = classify_anchors([0, 1, 2, 3], [False, False, True, True], ranges)
    assert states == {0: AnchorState.LOS, 1: AnchorState.OCCLUDED, 2: AnchorState.DROPPED,
                      3: AnchorState.OCCLUDED}
    assert len({ANCHOR_COLOURS[s] for s in AnchorState}) == len(AnchorState)


def test_anchor_states_without_ranges_follow_the_layout() -> None:
    states = classify_anchors([0, 7], [True, False], None)
    assert states == {0: AnchorState.OCCLUDED, 7: AnchorState.UNKNOWN}


def test_rays_run_from_each_anchor_to_the_tag_coloured_by_range_kind() -> None:
    anchors = {0: np.array([0.0, 0.0, 2.0]), 1: np.array([5.0, 0.0, 2.0]), 2: np.array([5.0, 5.0, 2.0])}
    tag = np.array([1.0, 2.0, 1.0])
    points, colours = ray_segments(anchors, _ranges([True, True, False], [False, True, False]), tag)
    assert points.shape == (3, 2, 3) and colours.shape == (3, 2, 3)
    assert np.allclose(points[:, 0], [anchors[0], anchors[1], anchors[2]])
    assert np.allclose(points[:, 1], tag)
    assert [tuple(c[0]) for c in colours] == [RAY_LOS, RAY_NLOS, RAY_INVALID]


def test_rays_skip_anchors_whose_position_is_unknown() -> None:
    points, colours = ray_segments({1: np.ones(3)}, _ranges([True, True], [False, False]), np.zeros(3))
    assert points.shape == (1, 2, 3) and colours.shape == (1, 2, 3)


def _tdoa(pairs: list[tuple[int, int]], valid: list[bool], nlos: list[bool]) -> TdoaSet:
    return TdoaSet(stamp=0.0, anchor_i=[p[0] for p in pairs], anchor_j=[p[1] for p in pairs],
                   differences=[0.5] * len(pairs), valid=valid, nlos=nlos)


def test_a_tdoa_pair_draws_a_ray_to_each_of_its_anchors() -> None:
    anchors = {4: np.array([0.0, 0.0, 2.0]), 5: np.array([5.0, 0.0, 2.0]), 6: np.array([5.0, 5.0, 2.0])}
    tag = np.array([1.0, 2.0, 1.0])
    points, colours = ray_segments(anchors, _tdoa([(4, 5)], [True], [False]), tag)
    assert np.allclose(points[:, 0], [anchors[4], anchors[5]]) and np.allclose(points[:, 1], tag)
    assert [tuple(c[0]) for c in colours] == [RAY_LOS, RAY_LOS]


def test_tdoa_rays_and_anchors_follow_the_pairs_each_anchor_enters_with_the_two_way_rules() -> None:
    # A cycle 0 -> 1 -> 2 -> 3 -> 0 of consecutive pairs: anchor 0 was missed (both its pairs invalid),
    # anchor 2 is occluded (both its pairs NLOS); 1 and 3 each enter one clean pair.
    tdoa = _tdoa([(0, 1), (1, 2), (2, 3), (3, 0)], valid=[False, True, True, False],
                 nlos=[False, True, True, False])
    anchors = {a: np.array([float(a), 0.0, 2.0]) for a in range(4)}
    tag = np.array([1.0, 2.0, 1.0])
    points, colours = ray_segments(anchors, tdoa, tag)
    assert points.shape == (4, 2, 3)  # one ray per anchor, however many pairs it enters
    assert np.allclose(points[:, 0], [anchors[a] for a in range(4)]) and np.allclose(points[:, 1], tag)
    assert [tuple(c[0]) for c in colours] == [RAY_INVALID, RAY_LOS, RAY_NLOS, RAY_LOS]
    states = classify_anchors([0, 1, 2, 3, 9], [False, True, False, False, False], tdoa)
    assert states == {0: AnchorState.DROPPED, 1: AnchorState.OCCLUDED, 2: AnchorState.OCCLUDED,
                      3: AnchorState.LOS, 9: AnchorState.UNKNOWN}  # 1: held occluded by the layout


def test_polyline_segments_join_consecutive_points() -> None:
    p = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0]])
    s = polyline_segments(p)
    assert s.shape == (2, 2, 3)
    assert np.array_equal(s[1], [[1, 0, 0], [1, 1, 0]])
    assert polyline_segments(p[:1]).shape == (0, 2, 3)
