"""The virtual UWB core: range statistics against scipy's distributions, NLOS switching, the Pozyx
failure behaviours and moving median (against numpy's median), and the fixed random-draw budget
that keeps paired Monte Carlo flights on the same noise."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
import scipy.stats

from uwbquad.common.config import OcclusionEvent, UwbConfig
from uwbquad.common.errors import ConfigError
from uwbquad.services.uwb.core import UwbCore, UwbOutput

TAG = np.array([2.0, 4.0, 1.0])


def make(seed: int = 0, **changes: Any) -> UwbCore:
    base: dict[str, Any] = dict(occlusion_schedule=(), range_dropout=0.0, fix_fail_prob=0.0)
    base.update(changes)
    return UwbCore(UwbConfig(**base), np.random.default_rng(seed))


def true_ranges(core: UwbCore, tag: np.ndarray = TAG) -> np.ndarray:
    return np.linalg.norm(core.positions - tag, axis=1)


def fix_of(out: UwbOutput) -> np.ndarray:
    assert out.fix is not None, out.reason
    return out.fix


def run(core: UwbCore, steps: int, tag: np.ndarray = TAG, t0: float = 0.0) -> list[UwbOutput]:
    return [core.step(t0 + 0.05 * k, tag) for k in range(steps)]


def test_los_ranges_are_the_true_distance_plus_gaussian_noise() -> None:
    core = make(range_noise_std=0.05)
    outs = run(core, 1000)
    err = np.array([o.ranges for o in outs]) - true_ranges(core)
    assert all(o.valid.all() and not o.nlos.any() for o in outs)
    ks = scipy.stats.kstest(err.ravel(), scipy.stats.norm(0.0, 0.05).cdf)
    assert ks.pvalue > 1e-3
    assert abs(err.mean()) < 5 * 0.05 / math.sqrt(err.size)


def test_ranges_drop_out_with_the_configured_probability_and_read_zero() -> None:
    core = make(range_dropout=0.2)
    outs = run(core, 1000)
    valid = np.array([o.valid for o in outs])
    ranges = np.array([o.ranges for o in outs])
    n = valid.size
    assert abs((~valid).mean() - 0.2) < 5 * math.sqrt(0.2 * 0.8 / n)
    assert np.all(ranges[~valid] == 0.0) and np.all(ranges[valid] > 0.0)


def test_occluded_anchor_range_mean_shifts_by_the_bias() -> None:
    core = make(range_noise_std=0.05, occluded=(3,), nlos_bias=0.6, nlos_spread=0.0, nlos_dropout=0.0)
    outs = run(core, 1000)
    err = np.array([o.ranges for o in outs]) - true_ranges(core)
    assert all(o.nlos.tolist() == [False, False, False, True, False, False] for o in outs)
    se = 0.05 / math.sqrt(len(outs))
    assert err[:, 3].mean() == pytest.approx(0.6, abs=5 * se)
    assert np.abs(err[:, [0, 1, 2, 4, 5]].mean(axis=0)).max() < 5 * se


def test_nlos_excess_is_half_normal_or_folded_student_t() -> None:
    # No LOS noise, no bias: the range error is the NLOS excess itself.
    core = make(range_noise_std=0.0, occluded=(0,), nlos_bias=0.0, nlos_spread=0.3, nlos_dropout=0.0)
    excess = np.array([o.ranges[0] for o in run(core, 1500)]) - true_ranges(core)[0]
    assert scipy.stats.kstest(excess, scipy.stats.halfnorm(scale=0.3).cdf).pvalue > 1e-3
    core.set_anchor(0, heavy_tail=True)
    excess = np.array([o.ranges[0] for o in run(core, 1500)]) - true_ranges(core)[0]
    t3 = scipy.stats.t(df=3, scale=0.3)
    assert scipy.stats.kstest(excess, lambda x: 2.0 * t3.cdf(x) - 1.0).pvalue > 1e-3  # |t_3| * spread
    assert excess.min() >= 0.0


def test_occluded_anchor_range_mean_adds_the_mean_of_the_half_normal_spread() -> None:
    core = make(range_noise_std=0.05, occluded=(1,), nlos_bias=0.5, nlos_spread=0.2, nlos_dropout=0.0)
    err = np.array([o.ranges[1] for o in run(core, 1500)]) - true_ranges(core)[1]
    # E|N(0, s)| = s sqrt(2 / pi); std of the sum: sqrt(0.05^2 + s^2 (1 - 2 / pi)).
    se = math.sqrt(0.05**2 + 0.2**2 * (1 - 2 / math.pi)) / math.sqrt(len(err))
    assert err.mean() == pytest.approx(0.5 + 0.2 * math.sqrt(2 / math.pi), abs=5 * se)


def test_occluded_anchor_drops_out_with_the_extra_probability() -> None:
    core = make(range_dropout=0.1, occluded=(2,), nlos_dropout=0.5)
    valid = np.array([o.valid for o in run(core, 1500)])
    p = 1 - 0.9 * 0.5  # independent extra miss on top of the LOS one
    assert abs((~valid[:, 2]).mean() - p) < 5 * math.sqrt(p * (1 - p) / len(valid))
    assert abs((~valid[:, 0]).mean() - 0.1) < 5 * math.sqrt(0.09 / len(valid))


def test_fix_is_the_multilaterated_tag_position() -> None:
    core = make(range_noise_std=0.0)
    out = core.step(0.0, TAG)
    assert out.reason == "ok" and out.n_used == 6 and not out.filtered
    np.testing.assert_allclose(fix_of(out), TAG, atol=1e-9)
    np.testing.assert_array_equal(out.raw_fix, out.fix)
    core = make(range_noise_std=0.0, fix_mode="2.5d", known_altitude=1.0)
    np.testing.assert_allclose(fix_of(core.step(0.0, TAG)), TAG, atol=1e-9)


def test_a_missed_fix_is_published_as_zeros_or_not_at_all() -> None:
    for out in run(make(fix_fail_prob=1.0), 5):
        assert out.reason == "late" and out.n_used == 0 and out.residual_rms == 0.0 and out.raw_fix is None
        np.testing.assert_array_equal(out.fix, np.zeros(3))
    for out in run(make(fix_fail_prob=1.0, zero_on_failure=False), 5):
        assert out.fix is None and out.reason == "late"


def test_missed_fixes_occur_with_the_configured_probability() -> None:
    outs = run(make(fix_fail_prob=0.1), 1500)
    late = np.mean([o.reason == "late" for o in outs])
    assert abs(late - 0.1) < 5 * math.sqrt(0.09 / len(outs))


def test_too_few_ranges_and_a_large_residual_fail_the_fix() -> None:
    core = make(range_noise_std=0.0)
    for aid in (0, 1, 2):
        core.set_anchor(aid, occluded=True, nlos_dropout=1.0)
    out = core.step(0.0, TAG)
    assert out.reason == "too_few_anchors" and out.n_used == 0 and out.valid.sum() == 3
    np.testing.assert_array_equal(out.fix, np.zeros(3))
    # About the tightest limit the configuration allows (3 noise stds), against one anchor 3 m long.
    core = make(range_noise_std=0.05, max_residual=0.2)
    core.set_anchor(0, occluded=True, nlos_dropout=0.0, nlos_bias=3.0, nlos_spread=0.0)
    assert core.step(0.0, TAG).reason == "residual"


def test_median_of_five_removes_an_isolated_zero() -> None:
    core = make(range_noise_std=0.0, median_window=5)
    plain = make(range_noise_std=0.0)
    outs, raws = [], []
    for k in range(10):
        drop = k == 6
        for c in (core, plain):
            c.set_anchor(0, occluded=drop, nlos_dropout=1.0, nlos_bias=0.0, nlos_spread=0.0)
            c.set_anchor(1, occluded=drop, nlos_dropout=1.0, nlos_bias=0.0, nlos_spread=0.0)
            c.set_anchor(2, occluded=drop, nlos_dropout=1.0, nlos_bias=0.0, nlos_spread=0.0)
        outs.append(core.step(0.05 * k, TAG))
        raws.append(plain.step(0.05 * k, TAG))
    np.testing.assert_array_equal(raws[6].fix, np.zeros(3))  # without the filter: a zero shot
    assert outs[6].reason == "too_few_anchors" and outs[6].n_used == 0
    for out in outs:
        assert out.filtered
        np.testing.assert_allclose(fix_of(out), TAG, atol=1e-9)


def test_moving_median_is_numpy_median_of_the_last_k_published_fixes_zeros_included() -> None:
    core = make(range_noise_std=0.1, median_window=5, fix_fail_prob=0.3)
    published = []
    for k in range(200):
        out = core.step(0.05 * k, TAG)
        published.append(out.raw_fix if out.raw_fix is not None else np.zeros(3))
        np.testing.assert_allclose(fix_of(out), np.median(published[-5:], axis=0), rtol=0, atol=1e-15)


def test_median_skips_unpublished_fixes_without_zero_on_failure() -> None:
    core = make(range_noise_std=0.1, median_window=3, fix_fail_prob=0.3, zero_on_failure=False)
    published = []
    for k in range(200):
        out = core.step(0.05 * k, TAG)
        if out.raw_fix is None:
            assert out.fix is None
            continue
        published.append(out.raw_fix)
        np.testing.assert_allclose(fix_of(out), np.median(published[-3:], axis=0), rtol=0, atol=1e-15)


def test_schedule_occludes_anchor_2_at_27_s_by_default() -> None:
    core = UwbCore(UwbConfig(), np.random.default_rng(0))
    assert not core.step(26.95, TAG).nlos[2]
    assert not core.anchor_states().occluded[2]
    assert core.step(27.0, TAG).nlos.tolist() == [False, False, True, False, False, False]
    assert core.anchor_states().occluded[2]


def test_a_later_set_anchor_wins_until_the_next_event() -> None:
    sched = (OcclusionEvent(1.0, 4, True), OcclusionEvent(2.0, 4, False), OcclusionEvent(3.0, 4, True))
    core = make(occlusion_schedule=sched, occluded=(4,))
    assert core.step(0.0, TAG).nlos[4]           # cfg.occluded applies from t = 0
    core.set_anchor(4, occluded=False)
    assert not core.step(0.5, TAG).nlos[4]
    assert core.step(1.0, TAG).nlos[4]           # event at 1 s
    core.set_anchor(4, occluded=False)
    assert not core.step(1.5, TAG).nlos[4]       # set_anchor wins...
    assert not core.step(2.5, TAG).nlos[4]       # the 2 s event clears it anyway
    core.set_anchor(4, occluded=True)
    assert core.step(2.9, TAG).nlos[4]
    out = core.step(10.0, TAG)                   # each event once: the 3 s event occludes
    assert out.nlos[4]
    core.set_anchor(4, occluded=False)
    assert not core.step(11.0, TAG).nlos[4]      # and nothing re-applies later


def test_set_anchor_refuses_unknown_ids_and_impossible_values() -> None:
    core = make()
    with pytest.raises(ConfigError, match="unknown anchor id 9"):
        core.set_anchor(9, occluded=True)
    with pytest.raises(ConfigError, match="nlos_bias"):
        core.set_anchor(1, nlos_bias=-0.1)
    with pytest.raises(ConfigError, match="nlos_spread"):
        core.set_anchor(1, nlos_spread=math.nan)
    with pytest.raises(ConfigError, match="nlos_dropout"):
        core.set_anchor(1, nlos_dropout=1.5)
    with pytest.raises(ConfigError, match="nlos_dropout"):
        core.set_anchor(1, occluded=True, nlos_dropout=-0.5)
    assert not core.anchor_states().occluded[1]  # a refused command changes nothing


def test_anchor_states_report_each_anchors_settings() -> None:
    core = make(occluded=(5,), nlos_bias=0.4, nlos_spread=0.2, nlos_dropout=0.1)
    core.set_anchor(1, occluded=True, nlos_bias=1.0, heavy_tail=True)
    s = core.anchor_states()
    assert s.ids == (0, 1, 2, 3, 4, 5)
    np.testing.assert_array_equal(s.positions, [a.position for a in UwbConfig().anchors])
    assert s.occluded.tolist() == [False, True, False, False, False, True]
    assert s.nlos_bias.tolist() == [0.4, 1.0, 0.4, 0.4, 0.4, 0.4]
    assert s.nlos_spread.tolist() == [0.2] * 6 and s.nlos_dropout.tolist() == [0.1] * 6
    assert s.heavy_tail.tolist() == [False, True, False, False, False, False]


def test_same_seed_gives_identical_outputs() -> None:
    cfg = dict(range_dropout=0.05, fix_fail_prob=0.05, occluded=(2,), median_window=5)
    a, b = run(make(7, **cfg), 300), run(make(7, **cfg), 300)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.ranges, y.ranges)
        np.testing.assert_array_equal(x.valid, y.valid)
        assert (x.fix is None) == (y.fix is None) and x.reason == y.reason
        if x.fix is not None:
            np.testing.assert_array_equal(x.fix, y.fix)
    assert not all(np.array_equal(x.ranges, a[0].ranges) for x in a[1:])  # and the noise does vary


def test_draws_do_not_depend_on_occlusion_or_trajectory() -> None:
    # Same seed; one core has anchors 2 (Gaussian) and 4 (Student-t) occluded and its tag elsewhere.
    los = make(11, range_dropout=0.1, fix_fail_prob=0.1)
    nlos = make(11, range_dropout=0.1, fix_fail_prob=0.1, occluded=(2, 4))
    nlos.set_anchor(4, heavy_tail=True)
    rng = np.random.default_rng(3)
    lates = 0
    for k in range(300):
        tag_b = TAG + rng.uniform(-1.0, 1.0, 3)
        a = los.step(0.05 * k, TAG)
        b = nlos.step(0.05 * k, tag_b)
        noise_a = a.ranges - true_ranges(los, TAG)
        noise_b = b.ranges - true_ranges(nlos, tag_b)
        for i in (0, 1, 3, 5):  # LOS anchors: the same dropouts and the same noise
            assert a.valid[i] == b.valid[i]
            if a.valid[i]:
                assert noise_a[i] == pytest.approx(noise_b[i], abs=1e-12)
        if a.reason == "late" and b.reason != "too_few_anchors":
            assert b.reason == "late"  # the same firmware-miss draw
            lates += 1
    assert lates > 10
    assert los.rng.bit_generator.state == nlos.rng.bit_generator.state


def test_bad_tag_position_raises() -> None:
    with pytest.raises(ConfigError, match="tag_position"):
        make().step(0.0, np.array([1.0, np.nan, 1.0]))
    with pytest.raises(ConfigError, match="tag_position"):
        make().step(0.0, np.zeros(2))
