"""Statistics over Monte Carlo seeds: t-intervals of means, and the paired percentage decrease of a
metric from one estimator to another (1 - mean(b) / mean(a)) with a bootstrap interval over seeds.

All functions take one value per seed; paired functions take two arrays whose i-th entries come from
the same seed (common random numbers), and resample whole seeds so the pairing is kept.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import scipy.stats

from uwbquad.common.errors import ConfigError

LEVEL = 0.95


@dataclass(frozen=True)
class Interval:
    """A point estimate with a two-sided confidence interval [lo, hi] at `level`, over n seeds."""

    value: float
    lo: float
    hi: float
    n: int
    level: float = LEVEL

    def contains(self, x: float) -> bool:
        return self.lo <= x <= self.hi

    def overlaps(self, other: Interval) -> bool:
        return self.lo <= other.hi and other.lo <= self.hi

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def _check_level(level: float) -> None:
    if not 0.0 < level < 1.0:
        raise ConfigError(f"confidence level must be in (0, 1), got {level!r}")


def _vector(name: str, x: Any) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.ndim != 1:
        raise ConfigError(f"{name} must be one value per seed (1-D), got shape {a.shape}")
    return a


def t_interval(x: Any, level: float = LEVEL) -> Interval:
    """Mean of x with Student's t interval, mean +- t_{n-1} s / sqrt(n). With one value, or with a
    non-finite value among x, the bounds are NaN (the mean is then NaN or inf as numpy gives it)."""
    _check_level(level)
    a = _vector("x", x)
    n = len(a)
    if n == 0:
        return Interval(math.nan, math.nan, math.nan, 0, level)
    mean = float(np.mean(a))
    if n == 1 or not np.all(np.isfinite(a)):
        return Interval(mean, math.nan, math.nan, n, level)
    sem = float(np.std(a, ddof=1)) / math.sqrt(n)
    half = float(scipy.stats.t.ppf(0.5 + level / 2.0, n - 1)) * sem
    return Interval(mean, mean - half, mean + half, n, level)


def decrease(a: Any, b: Any) -> float:
    """Fractional decrease of mean(b) relative to mean(a): 1 - mean(b) / mean(a) (0.136 = 13.6 %)."""
    a_ = _vector("a", a)
    b_ = _vector("b", b)
    return float(1.0 - np.mean(b_) / np.mean(a_))


def paired_decrease(a: Any, b: Any, *, rng: np.random.Generator, n_boot: int = 10_000,
                    level: float = LEVEL) -> Interval:
    """1 - mean(b)/mean(a) with a percentile bootstrap interval: resample seeds with replacement
    (the same indices for a and b), recompute the ratio of means, take the central `level` quantiles."""
    _check_level(level)
    a_ = _vector("a", a)
    b_ = _vector("b", b)
    if len(a_) != len(b_):
        raise ConfigError(f"paired samples must have the same length, got {len(a_)} and {len(b_)}")
    if n_boot < 100:
        raise ConfigError(f"n_boot must be >= 100, got {n_boot}")
    n = len(a_)
    if n == 0:
        return Interval(math.nan, math.nan, math.nan, 0, level)
    point = decrease(a_, b_)
    if n == 1 or not (np.all(np.isfinite(a_)) and np.all(np.isfinite(b_))):
        return Interval(point, math.nan, math.nan, n, level)
    idx = rng.integers(0, n, size=(n_boot, n))
    ratios = 1.0 - b_[idx].mean(axis=1) / a_[idx].mean(axis=1)
    lo, hi = np.quantile(ratios, [0.5 - level / 2.0, 0.5 + level / 2.0])
    return Interval(point, float(lo), float(hi), n, level)


def paired_difference(a: Any, b: Any, level: float = LEVEL) -> Interval:
    """Mean of b - a over seeds with a t-interval (the paired t-test's interval)."""
    a_ = _vector("a", a)
    b_ = _vector("b", b)
    if len(a_) != len(b_):
        raise ConfigError(f"paired samples must have the same length, got {len(a_)} and {len(b_)}")
    return t_interval(b_ - a_, level)
