"""Statistics of the report against hand-computed values (rliable-style checks)."""

import numpy as np
import pytest

from ncactl.report.stats import CI, bootstrap_band, bootstrap_ci, iqm, percent


@pytest.mark.parametrize(
    ("values", "expected"),
    [
        (np.arange(1, 9), 4.5),  # n=8: drop 2 each end -> mean(3, 4, 5, 6)
        ([1, 2, 3, 4, 5, 6, 7, 8, 9, 100], 5.5),  # n=10: drop 2 -> mean(3..8); outlier gone
        ([8, 1, 7, 2, 6, 3, 5, 4], 4.5),  # order does not matter
        ([1, 2, 30], 11.0),  # n<4: nothing dropped, plain mean
        ([1, 2, 3, 1000, -1000], 2.0),  # n=5: drop 1 each end -> mean(1, 2, 3)
    ],
)
def test_iqm_hand_computed(values, expected):
    assert iqm(values) == pytest.approx(expected)


def test_iqm_reduces_one_axis_or_everything():
    m = np.array([[1.0, 2.0, 3.0, 100.0], [8.0, 1.0, 7.0, 2.0]])  # rows drop one value at each end
    np.testing.assert_allclose(iqm(m, axis=1), [2.5, 4.5])
    np.testing.assert_allclose(iqm(m.T, axis=0), [2.5, 4.5])
    assert iqm(m) == pytest.approx(np.mean([2.0, 2.0, 3.0, 7.0]))  # flattened: drop 2 each end


def test_iqm_empty_is_nan():
    assert np.isnan(iqm([]))


def test_percent():
    assert percent([True, False, True, True]) == 75.0
    assert percent([False] * 3) == 0.0
    assert np.isnan(percent([]))


def test_bootstrap_single_sample_is_degenerate():
    assert bootstrap_ci([42.0], np.mean) == CI(42.0, 42.0, 42.0)


def test_bootstrap_empty_is_nan():
    ci = bootstrap_ci([], np.mean)
    assert all(np.isnan(v) for v in ci)


def test_bootstrap_constant_sample_is_degenerate():
    assert bootstrap_ci([7.0] * 5, iqm, n_boot=50) == CI(7.0, 7.0, 7.0)


def test_bootstrap_fixed_seed_is_reproducible_and_seed_matters():
    x = np.random.default_rng(0).normal(size=12)
    a = bootstrap_ci(x, np.mean, n_boot=500, seed=5)
    b = bootstrap_ci(x, np.mean, n_boot=500, seed=5)
    c = bootstrap_ci(x, np.mean, n_boot=500, seed=6)
    assert a == b
    assert a != c
    gen = bootstrap_ci(x, np.mean, n_boot=500, seed=np.random.default_rng(5))
    assert gen == a


def test_bootstrap_ci_contains_estimate_and_narrows_with_confidence():
    x = np.random.default_rng(1).normal(loc=10.0, scale=2.0, size=40)
    wide = bootstrap_ci(x, np.mean, confidence=0.95)
    narrow = bootstrap_ci(x, np.mean, confidence=0.5)
    assert wide.estimate == pytest.approx(x.mean())
    assert wide.low < wide.estimate < wide.high
    assert wide.low <= narrow.low <= narrow.high <= wide.high
    # Standard error of the mean is 2/sqrt(40) ~ 0.32: a 95% interval spans roughly 4 of them.
    assert 0.6 < wide.high - wide.low < 2.0


def test_bootstrap_two_values_interval_within_range():
    ci = bootstrap_ci([0.0, 10.0], np.mean, n_boot=1000)
    # Resampled means are 0, 5 or 10 with probabilities 1/4, 1/2, 1/4.
    assert ci.low == 0.0 and ci.high == 10.0 and ci.estimate == 5.0


def test_bootstrap_ci_is_the_seeded_percentile_bootstrap_by_hand():
    # The resamples are the rows of rng.integers(0, n, (n_boot, n)); the interval the linear
    # percentiles of their statistics (the numbers the report's tables were rendered with).
    x = np.random.default_rng(2).normal(size=15)
    for statistic in (np.mean, iqm):
        rows = np.random.default_rng(4).integers(0, x.size, size=(300, x.size))
        stats = [statistic(x[row]) for row in rows]
        low, high = np.percentile(stats, [2.5, 97.5])
        ci = bootstrap_ci(x, statistic, n_boot=300, seed=4)
        assert ci.estimate == pytest.approx(statistic(x), rel=1e-12)
        assert (ci.low, ci.high) == pytest.approx((low, high), rel=1e-12)


def test_bootstrap_band_shapes_nan_and_constant_runs():
    curves = np.array([[1.0, 2.0, np.nan], [1.0, 4.0, 6.0], [1.0, 6.0, np.nan]])
    mean, low, high = bootstrap_band(curves, n_boot=300, seed=0)
    assert mean.shape == low.shape == high.shape == (3,)
    np.testing.assert_allclose(mean, [1.0, 4.0, 6.0])
    assert low[0] == high[0] == 1.0  # every run agrees at the first point
    assert 2.0 <= low[1] < 4.0 < high[1] <= 6.0
    assert low[2] == high[2] == 6.0  # only one run has the last point


def test_bootstrap_band_reproducible():
    curves = np.random.default_rng(0).normal(size=(5, 20))
    a = bootstrap_band(curves, n_boot=100, seed=1)
    b = bootstrap_band(curves, n_boot=100, seed=1)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
