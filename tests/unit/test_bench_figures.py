import numpy as np

from uwbquad.bench.figures import BAND, _band
from uwbquad.bench.montecarlo import SERIES


def _runs(n: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    t = np.arange(200) * 0.05
    runs = []
    for _ in range(n):
        a = rng.normal(size=(len(t), len(SERIES))).astype(np.float32)
        a[:, SERIES.index("t")] = t
        runs.append(a)
    return runs


def test_the_band_over_seeds_is_the_pointwise_nan_percentile_with_and_without_nans() -> None:
    grid = np.linspace(0.0, 9.9, 120)
    runs = _runs(7, 1)
    stack = np.stack([np.interp(grid, r[:, 0], r[:, SERIES.index("est_x")]) for r in runs])
    lo, hi = _band(runs, "est_x", grid)
    want_lo, want_hi = np.nanpercentile(stack, BAND, axis=0)
    assert lo.tobytes() == want_lo.tobytes() and hi.tobytes() == want_hi.tobytes()
    runs[2][:, SERIES.index("est_x")] = np.nan  # a flight without estimates: left out pointwise
    lo, hi = _band(runs, "est_x", grid)
    stack[2] = np.nan
    want_lo, want_hi = np.nanpercentile(stack, BAND, axis=0)
    assert np.array_equal(lo, want_lo) and np.array_equal(hi, want_hi)
