"""The interquartile mean and the probability of improvement, with their stratified bootstrap intervals."""

import numpy as np
import pytest
from scipy import stats

from abshape_cli.report.statistics import Estimate, interquartile_mean, iqm, iqm_weights, p_greater
from abshape_cli.report.statistics import probability_of_improvement as improvement


def test_iqm_of_one_to_eight_is_the_mean_of_three_to_six():
    assert interquartile_mean(np.arange(1.0, 9.0)) == pytest.approx(4.5)
    assert interquartile_mean(np.arange(1.0, 9.0)[::-1]) == pytest.approx(4.5)  # the order does not matter


def test_iqm_weighs_the_scores_that_straddle_a_quartile_by_the_fraction_inside():
    # 10 scores: the quartiles fall at 2.5 and 7.5 scores, so the 3rd and 8th smallest count a half each
    assert list(iqm_weights(10)) == pytest.approx([0, 0, 0.5, 1, 1, 1, 1, 0.5, 0, 0])
    scores = [0.0, 0.0, 2.0, 4.0, 4.0, 4.0, 4.0, 10.0, 100.0, 100.0]
    assert interquartile_mean(scores) == pytest.approx((0.5 * 2 + 4 * 4 + 0.5 * 10) / 5)
    # 3 scores: a quarter of the lowest and of the highest, all of the middle one
    assert interquartile_mean([0.0, 3.0, 30.0]) == pytest.approx((0.25 * 0 + 3 + 0.25 * 30) / 1.5)
    # at a multiple of 4 scores it is scipy's 25 % trimmed mean
    x = np.random.default_rng(1).normal(size=12)
    assert interquartile_mean(x) == pytest.approx(stats.trim_mean(x, 0.25))


def test_iqm_ignores_outliers_that_move_the_mean():
    scores = np.arange(1.0, 9.0)
    wild = np.concatenate([[-1e6], scores[1:-1], [1e6]])
    assert interquartile_mean(wild) == pytest.approx(interquartile_mean(scores))


def test_p_greater_is_one_for_disjoint_samples_a_half_for_ties_and_the_mann_whitney_u_over_nm():
    assert p_greater([10.0, 11.0, 12.0], [1.0, 2.0]) == 1.0
    assert p_greater([1.0, 2.0], [10.0, 11.0, 12.0]) == 0.0
    assert p_greater([3.0, 3.0], [3.0, 3.0, 3.0]) == 0.5
    assert p_greater([1.0, 2.0, 3.0], [2.0]) == pytest.approx((0 + 0.5 + 1) / 3)
    rng = np.random.default_rng(2)
    x, y = rng.integers(0, 5, 10).astype(float), rng.integers(0, 5, 7).astype(float)  # with ties
    u = stats.mannwhitneyu(x, y).statistic
    assert p_greater(x, y) == pytest.approx(u / (len(x) * len(y)))


def test_bootstrap_intervals_are_reproducible_and_contain_the_estimate():
    rng = np.random.default_rng(3)
    a, b = rng.normal(1.0, 1.0, 10), rng.normal(0.0, 1.0, 10)
    for estimate in (iqm(a), improvement((a, b))):
        assert estimate.low <= estimate.value <= estimate.high
        assert estimate.low < estimate.high
    assert iqm(a) == iqm(a) and improvement((a, b)) == improvement((a, b))
    assert iqm(a, seed=1) != iqm(a)  # the seed is the generator's, not ignored


def test_disjoint_samples_give_an_interval_of_one_and_constants_a_point():
    assert improvement(([10.0, 11.0, 12.0], [1.0, 2.0, 3.0])) == (1.0, 1.0, 1.0)
    assert iqm([4.0, 4.0, 4.0]) == (4.0, 4.0, 4.0)


def test_the_bootstrap_is_stratified_by_task_and_p_averages_over_tasks():
    # task 1: X always wins; task 2: X always loses. Resampling within each task keeps each at 1 and 0.
    win = ([10.0, 11.0, 12.0], [1.0, 2.0, 3.0])
    lose = ([1.0, 2.0, 3.0], [10.0, 11.0, 12.0])
    assert improvement(win, lose) == (0.5, 0.5, 0.5)
    # pooled IQM of two tasks of 4 seeds: the middle 4 of the 8 scores, and every resample keeps 4 a task
    pooled = iqm([0.0, 1.0, 2.0, 3.0], [10.0, 11.0, 12.0, 13.0])
    assert pooled.value == pytest.approx(np.mean([2.0, 3.0, 10.0, 11.0]))
    assert pooled.low <= pooled.value <= pooled.high


def test_missing_scores_are_left_out_and_one_seed_has_no_interval():
    assert iqm([1.0, 2.0, 3.0, 4.0, np.nan]) == iqm([1.0, 2.0, 3.0, 4.0])
    single = iqm([5.0])
    assert single.value == 5.0 and np.isnan(single.low) and single.text() == "5.0"
    assert np.isnan(iqm([]).value) and iqm([]).text() == "—"
    assert np.isnan(improvement(([1.0, 2.0], [np.nan])).value)


def test_estimate_text_and_json():
    e = Estimate(0.734, 0.5, 0.93)
    assert e.text(2) == "0.73 [0.50, 0.93]"
    assert Estimate(1.0, float("nan"), float("nan")).as_json() == {"value": 1.0, "low": None, "high": None}
