import math

import numpy as np
import pytest
import scipy.stats

from uwbquad.bench.stats import Interval, decrease, paired_decrease, paired_difference, t_interval
from uwbquad.common.errors import ConfigError


def _sample(seed: int, n: int) -> np.ndarray:
    return np.random.default_rng(seed).gamma(2.0, 0.03, size=n)


@pytest.mark.parametrize(("n", "level"), [(2, 0.95), (5, 0.9), (30, 0.95), (200, 0.99)])
def test_t_interval_matches_scipy_t_interval(n: int, level: float) -> None:
    x = _sample(n, n)
    lo, hi = scipy.stats.t.interval(level, n - 1, loc=np.mean(x), scale=scipy.stats.sem(x))
    got = t_interval(x, level)
    assert got.n == n
    assert got.value == pytest.approx(np.mean(x), rel=1e-12)
    assert got.lo == pytest.approx(lo, rel=1e-10)
    assert got.hi == pytest.approx(hi, rel=1e-10)


def test_t_interval_of_one_value_or_of_a_non_finite_value_has_nan_bounds() -> None:
    one = t_interval([0.3])
    assert one.value == 0.3 and math.isnan(one.lo) and math.isnan(one.hi)
    bad = t_interval([0.1, math.inf, 0.2])
    assert bad.value == math.inf and math.isnan(bad.lo) and math.isnan(bad.hi)


def test_paired_difference_matches_scipy_paired_t_test_interval() -> None:
    a = _sample(1, 25)
    b = a * 0.8 + np.random.default_rng(2).normal(0.0, 0.005, size=25)
    ci = scipy.stats.ttest_rel(b, a).confidence_interval(0.95)
    got = paired_difference(a, b)
    assert got.value == pytest.approx(np.mean(b - a), rel=1e-12)
    assert got.lo == pytest.approx(ci.low, rel=1e-10)
    assert got.hi == pytest.approx(ci.high, rel=1e-10)


def test_decrease_of_the_paper_table_numbers() -> None:
    # Table II: KF 0.107 -> MCC-KF 0.048 is a 55.1 % decrease.
    assert decrease([0.107], [0.048]) == pytest.approx(0.551, abs=5e-4)


def test_paired_decrease_of_exactly_proportional_pairs_is_a_point() -> None:
    a = _sample(3, 20)
    got = paired_decrease(a, 0.6 * a, rng=np.random.default_rng(0), n_boot=2000)
    assert got.value == pytest.approx(0.4, rel=1e-12)
    assert got.lo == pytest.approx(0.4, rel=1e-9)
    assert got.hi == pytest.approx(0.4, rel=1e-9)


def test_paired_decrease_agrees_with_scipy_percentile_bootstrap() -> None:
    a = _sample(4, 30)
    b = a * 0.7 + np.random.default_rng(5).normal(0.0, 0.01, size=30)

    def stat(x: np.ndarray, y: np.ndarray, axis: int = -1) -> np.ndarray:
        return 1.0 - np.mean(y, axis=axis) / np.mean(x, axis=axis)

    ref = scipy.stats.bootstrap((a, b), stat, paired=True, vectorized=True, method="percentile",
                                n_resamples=40_000, rng=np.random.default_rng(6)).confidence_interval
    got = paired_decrease(a, b, rng=np.random.default_rng(7), n_boot=40_000)
    width = ref.high - ref.low
    assert got.lo == pytest.approx(ref.low, abs=0.05 * width)
    assert got.hi == pytest.approx(ref.high, abs=0.05 * width)
    assert got.contains(got.value)


def test_paired_decrease_is_narrower_than_an_unpaired_bootstrap_when_seeds_are_correlated() -> None:
    a = np.random.default_rng(8).gamma(1.0, 0.1, size=30)  # seeds differ a lot from one another
    b = 0.8 * a + np.random.default_rng(9).normal(0.0, 0.002, size=30)

    def stat(x: np.ndarray, y: np.ndarray, axis: int = -1) -> np.ndarray:
        return 1.0 - np.mean(y, axis=axis) / np.mean(x, axis=axis)

    unpaired = scipy.stats.bootstrap((a, b), stat, paired=False, vectorized=True, method="percentile",
                                     n_resamples=5000, rng=np.random.default_rng(10)).confidence_interval
    got = paired_decrease(a, b, rng=np.random.default_rng(11), n_boot=5000)
    assert (got.hi - got.lo) < 0.5 * (unpaired.high - unpaired.low)


def test_paired_decrease_is_repeatable_with_the_same_generator_seed() -> None:
    a = _sample(12, 10)
    b = _sample(13, 10)
    first = paired_decrease(a, b, rng=np.random.default_rng(42), n_boot=1000)
    second = paired_decrease(a, b, rng=np.random.default_rng(42), n_boot=1000)
    assert first == second


def test_paired_functions_refuse_unpaired_lengths() -> None:
    with pytest.raises(ConfigError, match="same length"):
        paired_decrease([1.0, 2.0], [1.0], rng=np.random.default_rng(0))
    with pytest.raises(ConfigError, match="same length"):
        paired_difference([1.0, 2.0], [1.0])


def test_interval_overlap_and_containment() -> None:
    a = Interval(1.0, 0.5, 1.5, 10)
    assert a.overlaps(Interval(2.0, 1.4, 2.6, 10))
    assert not a.overlaps(Interval(2.0, 1.6, 2.6, 10))
    assert a.contains(0.5) and not a.contains(1.6)


def test_sweep_rule_picks_the_smallest_value_not_measurably_worse_than_the_best() -> None:
    from uwbquad.bench.sigma import choose

    rng = np.random.default_rng(14)
    common = rng.gamma(2.0, 0.02, size=20)  # seed-to-seed spread shared by every grid point (paired)
    grid = [1.0, 3.0, 10.0, 30.0]
    scores = {"1": common + 0.05, "3": common + rng.normal(0.0, 1e-3, 20), "10": common.copy(),
              "30": common + 0.02}
    got = choose(grid, scores, {"1": True, "3": True, "10": True, "30": True})
    assert got.best == 10.0
    assert got.plateau == (3.0, 10.0)  # 1 and 30 are clearly worse, 3 is not measurably worse
    assert got.chosen == 3.0
    # An ineligible point (diverged or locked out) is never chosen, however good its score.
    got = choose(grid, dict(scores, **{"1": common - 0.01}), {"1": False, "3": True, "10": True, "30": True})
    assert got.chosen == 3.0
