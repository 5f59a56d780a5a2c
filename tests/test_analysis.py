"""The statistics behind the results tables and figures: threshold crossing, Welch's difference, mean ± t CI."""

import numpy as np
import pytest
from scipy import stats

from abshape_cli.report.curves import mean_ci
from abshape_cli.report.statistics import difference, reaching


def test_reaching_reports_the_episode_that_completes_the_first_good_window():
    returns = np.array([0.0, 0.0, 10.0, 10.0, 10.0])
    seconds = np.arange(1.0, 6.0)
    steps = np.arange(10, 60, 10)
    r = reaching(returns, seconds, steps, threshold=10.0, window=2)
    assert (r.reached, r.episode, r.seconds, r.env_steps, r.best_mean) == (True, 4, 4.0, 40, 10.0)
    assert not reaching(returns, seconds, steps, threshold=11.0, window=2).reached


@pytest.mark.parametrize("level, n, expected", [
    (0.99, 2, 63.657), (0.99, 10, 3.2498),  # t(0.995, 1), t(0.995, 9): beyond the old integration's cap of 60
    (0.95, 2, 12.706), (0.95, 5, 2.776), (0.95, 10, 2.262), (0.95, 31, 2.042),
])
def test_half_width_is_the_t_table_quantile_times_the_standard_error(level, n, expected):
    # a constant side adds no variance, so the Welch df is n − 1 of the other side and se = sd / sqrt(n)
    b = np.arange(float(n))
    se = b.std(ddof=1) / np.sqrt(n)
    d = difference([5.0, 5.0], b, level=level)
    assert d.difference == pytest.approx(5.0 - (n - 1) / 2)
    assert d.half_width / se == pytest.approx(expected, abs=1e-3)


def test_welch_degrees_of_freedom_on_unequal_variances():
    # a = 1..5: var 2.5, n 5 → va = 0.5;  b = 10, 20, 30: var 100, n 3 → vb = 100/3
    # df = (va + vb)² / (va²/4 + vb²/2) = (203/6)² / (1/16 + 5000/9) = 2.0602
    va, vb = 0.5, 100 / 3
    df = (va + vb) ** 2 / (va**2 / 4 + vb**2 / 2)
    assert df == pytest.approx(2.0602, abs=1e-4)
    d = difference([1.0, 2.0, 3.0, 4.0, 5.0], [10.0, 20.0, 30.0])
    assert d.difference == pytest.approx(3.0 - 20.0)
    assert d.half_width == pytest.approx(stats.t.ppf(0.975, df) * np.sqrt(va + vb), abs=1e-3)
    # t(0.975, 2.0602) = 4.1844 (checked with mpmath), · √(203/6)
    assert d.half_width == pytest.approx(24.3389, abs=1e-3)
    # neither the pooled df (6) nor the smaller side's n − 1 (2) would give it
    for wrong_df in (6, 2):
        assert abs(d.half_width - stats.t.ppf(0.975, wrong_df) * np.sqrt(va + vb)) > 0.1


def test_welch_with_equal_sizes_and_variances_is_the_pooled_t_interval():
    # n = 3 each, both variances 1: se = sqrt(2/3), Welch df = 4, t(0.975, 4) = 2.776
    d = difference([1.0, 2.0, 3.0], [4.0, 5.0, 6.0])
    assert d.difference == -3.0
    assert d.half_width == pytest.approx(2.776 * np.sqrt(2 / 3), abs=1e-3)
    assert d.verdict() == "lower"
    assert difference([1.0, 2.0, 3.0], [1.5, 2.5, 3.5]).verdict() == "no clear difference"
    assert difference([5.0, 5.0], [1.0, 1.0]) == (4.0, 0.0)


def test_welch_leaves_out_missing_values_and_needs_two_a_side():
    assert difference([1.0, 2.0, 3.0, np.nan], [4.0, 5.0, 6.0]) == difference([1.0, 2.0, 3.0], [4.0, 5.0, 6.0])
    missing = difference([1.0, np.nan], [4.0, 5.0, 6.0])
    assert np.isnan(missing.difference) and missing.verdict() == "—"


def test_mean_ci_is_the_t_interval_over_seeds_ignoring_missing_values():
    nan = np.nan
    values = np.array([[1.0, 10.0, nan, nan],
                       [2.0, nan, 7.0, nan],
                       [3.0, 30.0, nan, nan]])
    mean, half = mean_ci(values)
    assert mean[:3] == pytest.approx([2.0, 20.0, 7.0], abs=1e-12) and np.isnan(mean[3])
    # column 0: sd 1, n 3 → t(0.975, 2)·1/√3 = 4.3027/√3;  column 1: sd 10√2, n 2 → t(0.975, 1)·10 = 127.06
    assert half[:2] == pytest.approx([4.3027 / np.sqrt(3), 127.062], abs=1e-3)
    assert np.isnan(half[2]) and np.isnan(half[3])  # one value or none: no interval
    _, half99 = mean_ci(values[:, :1], level=0.99)
    assert half99 == pytest.approx([9.9248 / np.sqrt(3)], abs=1e-3)  # t(0.995, 2) = 9.9248


def test_mean_ci_of_a_single_run_is_the_run_with_nan_half_widths():
    run = np.array([[1.0, -2.0, 3.5]])
    mean, half = mean_ci(run)
    assert np.array_equal(mean, run[0]) and half.shape == (3,) and np.isnan(half).all()
