"""The TDoA mode of the virtual UWB system (services/uwb/tdoa.py) and the TDoA fix
(services/uwb/multilateration.py, TdoaMultilaterator), the fix against scipy's least squares."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.optimize

from uwbquad.common.bus.sim_bus import SimLoop
from uwbquad.common.config import OcclusionEvent, StackConfig, UwbConfig
from uwbquad.common.errors import ConfigError, GeometryError
from uwbquad.common.keys import Keys, Topic
from uwbquad.common.messages import TdoaSet, TruthState, UwbFix, validate
from uwbquad.common.vocabulary import UwbMode
from uwbquad.services.uwb.multilateration import TdoaMultilaterator
from uwbquad.services.uwb.service import UwbService
from uwbquad.services.uwb.tdoa import SPEED_OF_LIGHT, TdoaCore


def _geometry(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """n anchors around a random box (corners jittered, mixed heights) and a tag inside it."""
    size = rng.uniform(4.0, 12.0, 2)
    corners = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0], [0.5, 1], [0, 0.5], [1, 0.5]])[:n]
    xy = corners * size + rng.normal(0.0, 0.3, (n, 2))
    z = rng.uniform(0.2, 3.0, n)
    anchors = np.column_stack([xy, z])
    tag = np.array([*(rng.uniform(0.2, 0.8, 2) * size), rng.uniform(0.8, 2.0)])
    return anchors, tag


def _scipy_fix(anchors: np.ndarray, ii: np.ndarray, jj: np.ndarray, z: np.ndarray, tag: np.ndarray) -> np.ndarray:
    """The least-squares minimum by scipy: the lowest of its solutions from the truth and from the
    anchors' centroid at five heights, 1 m below the lowest to 1 m above the highest anchor (a weak
    vertical geometry has a second minimum, which noise can make the lower one)."""
    def residual(p: np.ndarray) -> np.ndarray:
        d = np.linalg.norm(p - anchors, axis=1)
        return z - (d[jj] - d[ii])
    c = anchors.mean(axis=0)
    low, high = anchors[:, 2].min(), anchors[:, 2].max()
    starts = [tag, *(np.array([c[0], c[1], h]) for h in (low - 1.0, low, c[2], high, high + 1.0))]
    sols = [scipy.optimize.least_squares(residual, x0, xtol=1e-14, ftol=1e-14, gtol=1e-14) for x0 in starts]
    return np.asarray(min(sols, key=lambda s: s.cost).x)


@pytest.mark.parametrize("pairs", ["consecutive", "reference"])
def test_tdoa_fix_equals_scipy_least_squares_on_random_geometries(pairs: str) -> None:
    rng = np.random.default_rng(7)
    worst = 0.0
    for _ in range(40):
        n = int(rng.integers(5, 9))
        anchors, tag = _geometry(rng, n)
        if pairs == "consecutive":
            ii, jj = np.array([(k - 1) % n for k in range(n)]), np.arange(n)
        else:
            ii, jj = np.zeros(n - 1, dtype=int), np.arange(1, n)
        d = np.linalg.norm(tag - anchors, axis=1)
        z = d[jj] - d[ii] + rng.normal(0.0, 0.05, len(ii))
        fix = TdoaMultilaterator(anchors, "3d").solve(ii, jj, z, np.ones(len(ii), dtype=bool))
        assert fix.ok, fix.reason
        oracle = _scipy_fix(anchors, ii, jj, z, tag)
        worst = max(worst, float(np.linalg.norm(fix.position - oracle)))
    assert worst < 1e-6


II, JJ = np.array([5, 0, 1, 2, 3, 4]), np.arange(6)  # consecutive pairs of six anchors


def test_tdoa_fix_in_2_5d_equals_scipy_at_the_known_altitude() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        anchors, tag = _geometry(rng, 6)
        anchors[:, 2] = 2.0  # flat layout: only 2.5d is possible
        tag[2] = 1.0
        d = np.linalg.norm(tag - anchors, axis=1)
        z = d[JJ] - d[II] + rng.normal(0.0, 0.03, 6)
        fix = TdoaMultilaterator(anchors, "2.5d", known_altitude=1.0).solve(II, JJ, z, np.ones(6, dtype=bool))
        assert fix.ok

        def residual(p: np.ndarray, z: np.ndarray = z, anchors: np.ndarray = anchors) -> np.ndarray:
            dd = np.linalg.norm(np.array([p[0], p[1], 1.0]) - anchors, axis=1)
            return z - (dd[JJ] - dd[II])
        oracle = scipy.optimize.least_squares(residual, tag[:2], xtol=1e-14, ftol=1e-14, gtol=1e-14).x
        assert np.linalg.norm(fix.position[:2] - oracle) < 1e-6
        assert fix.position[2] == 1.0


def test_tdoa_fix_is_exact_on_noiseless_differences() -> None:
    anchors = np.array([a.position for a in UwbConfig().anchors])
    tag = np.array([2.0, 4.0, 1.0])
    d = np.linalg.norm(tag - anchors, axis=1)
    ii, jj = np.array([5, 0, 1, 2, 3, 4]), np.arange(6)
    fix = TdoaMultilaterator(anchors).solve(ii, jj, d[jj] - d[ii], np.ones(6, dtype=bool))
    assert fix.ok and np.allclose(fix.position, tag, atol=1e-7) and fix.residual_rms < 1e-7
    assert fix.n_used == 6


def test_tdoa_fix_fails_as_the_two_way_fix_does() -> None:
    anchors = np.array([a.position for a in UwbConfig().anchors])
    ml = TdoaMultilaterator(anchors)
    tag = np.array([2.0, 4.0, 1.0])
    d = np.linalg.norm(tag - anchors, axis=1)
    ii, jj = np.array([5, 0, 1, 2, 3, 4]), np.arange(6)
    z = d[jj] - d[ii]
    few = np.array([True, True, True, False, False, False])  # 3 differences, 4 anchors: too few for 3d
    out = ml.solve(ii, jj, z, few)
    assert not out.ok and out.reason == "too_few_anchors" and out.n_used == 3 and math.isnan(out.position[0])
    nan = z.copy()
    nan[0] = math.nan
    assert ml.solve(ii, jj, nan, np.ones(6, dtype=bool)).n_used == 5  # a NaN difference counts as not valid
    with pytest.raises(ConfigError, match="two different indices"):
        ml.solve(np.array([0, 1]), np.array([0, 2]), np.zeros(2), np.ones(2, dtype=bool))
    with pytest.raises(GeometryError, match="coplanar"):
        TdoaMultilaterator(np.array([[0, 0, 1.0], [5, 0, 1], [5, 5, 1], [0, 5, 1], [2, 2, 1]]))
    with pytest.raises(GeometryError, match="TDoA fix needs at least 5 anchors"):
        TdoaMultilaterator(anchors[:4])


def _tdoa_cfg(**kw: object) -> UwbConfig:
    base = {"mode": UwbMode.TDOA, "occlusion_schedule": (), "range_dropout": 0.0, "fix_fail_prob": 0.0}
    base.update(kw)
    return UwbConfig(**base)  # type: ignore[arg-type]


def test_tdoa_slots_take_consecutive_pairs_in_turn_and_a_fix_per_cycle() -> None:
    cfg = _tdoa_cfg(range_noise_std=0.0)
    core = TdoaCore(cfg, np.random.default_rng(1))
    tag = np.array([2.0, 4.0, 1.0])
    d = np.linalg.norm(tag - core.positions, axis=1)
    outs = [core.step_tdoa(s * cfg.slot_period, tag) for s in range(12)]
    assert not outs[0].valid[0]  # nothing was heard before the first slot
    for s, o in enumerate(outs[1:], start=1):
        i, j = (s - 1) % 6, s % 6
        assert (o.anchor_i, o.anchor_j) == ((i,), (j,))
        assert o.differences[0] == pytest.approx(d[j] - d[i], abs=1e-12)
        assert (o.fix is not None) == (j == 5)
    assert outs[5].reason == "ok" and outs[5].n_used == 5  # the first cycle misses the pair (5, 0)
    assert outs[11].reason == "ok" and np.allclose(outs[11].fix, tag, atol=1e-6)


def test_tdoa_occluded_anchor_biases_its_two_differences_only() -> None:
    cfg = _tdoa_cfg(range_noise_std=0.0, nlos_spread=0.0, nlos_dropout=0.0, nlos_bias=0.5, occluded=(2,))
    core = TdoaCore(cfg, np.random.default_rng(1))
    tag = np.array([2.0, 4.0, 1.0])
    d = np.linalg.norm(tag - core.positions, axis=1)
    for s in range(12):
        o = core.step_tdoa(s * cfg.slot_period, tag)
        if s < 6:
            continue
        i, j = o.anchor_i[0], o.anchor_j[0]
        expect = d[j] - d[i] + (0.5 if j == 2 else -0.5 if i == 2 else 0.0)
        assert o.differences[0] == pytest.approx(expect, abs=1e-12)
        assert bool(o.nlos[0]) == (2 in (i, j))


def test_tdoa_clock_errors_add_anchor_offsets_and_a_skew_on_every_difference() -> None:
    cfg = _tdoa_cfg(range_noise_std=0.0, tdoa_clock_offset_std=0.1, tdoa_clock_skew=2.0)
    core = TdoaCore(cfg, np.random.default_rng(4))
    c = core.clock_offsets
    assert c.shape == (6,) and np.std(c) > 0
    skew = 2e-6 * cfg.slot_period * SPEED_OF_LIGHT
    tag = np.array([3.0, 3.0, 1.0])
    d = np.linalg.norm(tag - core.positions, axis=1)
    for s in range(8):
        o = core.step_tdoa(s * cfg.slot_period, tag)
        if s:
            i, j = o.anchor_i[0], o.anchor_j[0]
            assert o.differences[0] == pytest.approx(d[j] - d[i] + c[j] - c[i] + skew, abs=1e-12)


def test_tdoa_clock_offsets_come_from_the_anchors_stream_and_leave_the_tags_noise_alone() -> None:
    cfg = _tdoa_cfg(tdoa_clock_offset_std=0.1)
    a = TdoaCore(cfg, np.random.default_rng(1), np.random.default_rng(9))
    b = TdoaCore(cfg, np.random.default_rng(2), np.random.default_rng(9))
    assert np.array_equal(a.clock_offsets, b.clock_offsets) and np.std(a.clock_offsets) > 0
    # Offset std 0: the anchors' stream changes nothing, draw for draw.
    quiet = _tdoa_cfg()
    alone, shared = TdoaCore(quiet, np.random.default_rng(3)), TdoaCore(quiet, np.random.default_rng(3),
                                                                         np.random.default_rng(9))
    tag = np.array([2.0, 4.0, 1.0])
    for s in range(30):
        oa, ob = alone.step_tdoa(s * quiet.slot_period, tag), shared.step_tdoa(s * quiet.slot_period, tag)
        assert oa.differences[0] == ob.differences[0] and oa.valid[0] == ob.valid[0]


def test_tdoa_difference_after_skipped_slots_is_invalid_and_the_schedule_follows_mission_time() -> None:
    cfg = _tdoa_cfg(range_noise_std=0.0)
    core = TdoaCore(cfg, np.random.default_rng(1))
    tag = np.array([2.0, 4.0, 1.0])
    d = np.linalg.norm(tag - core.positions, axis=1)
    n, sp = len(core.ids), cfg.slot_period
    for s in range(5):
        core.step_tdoa(s * sp, tag)
    after_gap = core.step_tdoa(9 * sp, tag)  # slots 5 to 8 skipped (stale truth)
    assert after_gap.anchor_j == (core.ids[9 % n],) and after_gap.anchor_i == (core.ids[8 % n],)
    assert not after_gap.valid[0] and after_gap.differences[0] == 0.0
    nxt = core.step_tdoa(10 * sp, tag)
    j = 10 % n
    assert nxt.valid[0] and nxt.differences[0] == pytest.approx(d[j] - d[j - 1], abs=1e-12)
    # The cycle completed at slot 11 holds only the differences since the gap: slots 10 and 11.
    last = core.step_tdoa(11 * sp, tag)
    assert last.anchor_j == (core.ids[n - 1],) and last.n_used == 0 and last.reason == "too_few_anchors"
    # A service restarted mid-mission takes up the schedule where the mission is.
    restarted = TdoaCore(cfg, np.random.default_rng(1)).step_tdoa(7 * sp, tag)
    assert restarted.anchor_j == (core.ids[7 % n],)


def test_tdoa_noise_of_a_difference_has_the_two_way_std() -> None:
    cfg = _tdoa_cfg(range_noise_std=0.05)
    core = TdoaCore(cfg, np.random.default_rng(2))
    tag = np.array([3.0, 3.0, 1.0])
    d = np.linalg.norm(tag - core.positions, axis=1)
    err = []
    for s in range(6000):
        o = core.step_tdoa(s * cfg.slot_period, tag)
        if o.valid[0]:
            err.append(o.differences[0] - (d[o.anchor_j[0]] - d[o.anchor_i[0]]))
    assert np.std(err) == pytest.approx(0.05, rel=0.05)


def test_tdoa_draws_the_same_numbers_whatever_is_occluded() -> None:
    tag = np.array([2.0, 4.0, 1.0])
    a = TdoaCore(_tdoa_cfg(), np.random.default_rng(5))
    b = TdoaCore(_tdoa_cfg(occlusion_schedule=(OcclusionEvent(0.1, 2),), nlos_dropout=1.0),
                 np.random.default_rng(5))
    for s in range(60):
        oa, ob = a.step_tdoa(s * a.cfg.slot_period, tag), b.step_tdoa(s * b.cfg.slot_period, tag)
        if oa.anchor_i[0] != 2 and oa.anchor_j[0] != 2:
            assert oa.differences[0] == ob.differences[0]


def test_tdoa_anchor_command_is_applied_at_run_time() -> None:
    core = TdoaCore(_tdoa_cfg(range_noise_std=0.0, nlos_spread=0.0, nlos_dropout=0.0), np.random.default_rng(0))
    tag = np.array([2.0, 4.0, 1.0])
    d = np.linalg.norm(tag - core.positions, axis=1)
    core.set_anchor(3, occluded=True, nlos_bias=1.0)
    for s in range(5):
        o = core.step_tdoa(s * core.cfg.slot_period, tag)
    assert o.anchor_j == (4,) and o.differences[0] == pytest.approx(d[4] - d[3] - 1.0, abs=1e-12)


def test_uwb_service_in_tdoa_mode_publishes_tdoa_sets_and_fixes() -> None:
    cfg = StackConfig(uwb=_tdoa_cfg())
    loop = SimLoop(0)
    keys = Keys("t", "v")
    UwbService(loop.bus("uwb", keys), cfg.uwb, np.random.default_rng(0))
    probe = loop.bus("probe", keys)
    sets: list[TdoaSet] = []
    fixes: list[UwbFix] = []
    probe.subscribe(Topic.TDOA, TdoaSet, sets.append)
    probe.subscribe(Topic.FIX, UwbFix, fixes.append)
    plant = loop.bus("plant", keys)
    plant.every(0.01, lambda t: plant.publish(Topic.TRUTH, TruthState(
        stamp=t, position=[2.0, 4.0, 1.0], velocity=[0.0] * 3, attitude=[0.0] * 3, rates=[0.0] * 3)))
    loop.run_until(2.0)
    assert len(sets) == pytest.approx(2.0 / cfg.uwb.slot_period, abs=3)
    assert len(fixes) == pytest.approx(2.0 * cfg.uwb.rate_hz, abs=2)
    good = [f for f in fixes if f.n_used > 0]
    assert np.allclose(np.mean([f.position for f in good], axis=0)[:2], [2.0, 4.0], atol=0.02)


def test_uwb_service_in_tdoa_mode_publishes_no_valid_difference_across_a_plant_restart() -> None:
    cfg = StackConfig(uwb=_tdoa_cfg(range_dropout=0.0))
    loop = SimLoop(0)
    keys = Keys("t", "v")
    UwbService(loop.bus("uwb", keys), cfg.uwb, np.random.default_rng(0))
    sets: list[TdoaSet] = []
    loop.bus("probe", keys).subscribe(Topic.TDOA, TdoaSet, sets.append)
    plant = loop.bus("plant", keys)
    # The plant is gone from 0.5 s to 1.5 s (truth stale after TRUTH_TIMEOUT: the service skips slots).
    plant.every(0.01, lambda t: None if 0.5 <= t < 1.5 else plant.publish(Topic.TRUTH, TruthState(
        stamp=t, position=[2.0, 4.0, 1.0], velocity=[0.0] * 3, attitude=[0.0] * 3, rates=[0.0] * 3)))
    loop.run_until(2.0)
    stamps = np.array([m.stamp for m in sets])
    resumed = int(np.argmax(np.diff(stamps) > 1.5 * cfg.uwb.slot_period)) + 1
    assert stamps[resumed] >= 1.5
    assert not sets[resumed].valid[0]
    assert all(m.valid[0] for m in sets[resumed + 1:])
    # The anchor of each set is that of its mission slot, across the gap too.
    ids = [a.id for a in cfg.uwb.anchors]
    for m in sets:
        assert m.anchor_j[0] == ids[round(m.stamp / cfg.uwb.slot_period) % len(ids)]


def test_tdoa_set_message_refuses_mismatched_or_self_pairs() -> None:
    ok = TdoaSet(stamp=1.0, anchor_i=[0], anchor_j=[1], differences=[0.3], valid=[True], nlos=[False])
    assert validate(ok) == ok
    from uwbquad.common.errors import MessageError
    with pytest.raises(MessageError, match="differ in length"):
        validate(TdoaSet(stamp=1.0, anchor_i=[0, 1], anchor_j=[1], differences=[0.3], valid=[True], nlos=[False]))
    with pytest.raises(MessageError, match="with itself"):
        validate(TdoaSet(stamp=1.0, anchor_i=[1], anchor_j=[1], differences=[0.0], valid=[True], nlos=[False]))


def test_config_refuses_an_unknown_uwb_mode() -> None:
    from uwbquad.common.config import from_dict
    with pytest.raises(ConfigError, match=r"uwb\.mode must be one of 'twr' or 'tdoa'"):
        from_dict(StackConfig, {"uwb": {"mode": "aoa"}})
    with pytest.raises(ConfigError, match="tdoa_clock_skew"):
        UwbConfig(tdoa_clock_skew=5000.0)
