"""The statistics behind the results tables: threshold crossing, Student t, Welch's difference."""

import numpy as np
import pytest

from abshape_cli.report.statistics import difference, reaching, t_quantile


def test_reaching_reports_the_episode_that_completes_the_first_good_window():
    returns = np.array([0.0, 0.0, 10.0, 10.0, 10.0])
    seconds = np.arange(1.0, 6.0)
    steps = np.arange(10, 60, 10)
    r = reaching(returns, seconds, steps, threshold=10.0, window=2)
    assert (r.reached, r.episode, r.seconds, r.env_steps, r.best_mean) == (True, 4, 4.0, 40, 10.0)
    assert not reaching(returns, seconds, steps, threshold=11.0, window=2).reached


@pytest.mark.parametrize("df, expected", [(1, 12.706), (4, 2.776), (9, 2.262), (30, 2.042)])
def test_t_quantiles_match_the_tables(df, expected):
    assert t_quantile(0.975, df) == pytest.approx(expected, abs=1e-3)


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
