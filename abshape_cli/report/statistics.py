"""Summaries of learning curves for results tables: time and steps to a threshold, best running mean,
and Welch's interval for a difference of means across seeds (from scipy.stats).

A run "reaches" the threshold at the first episode whose trailing ``window``-episode mean return is at
least the threshold; the time and environment steps there count everything the method spent, so for
UPSA they include exploration (the curve's offset).
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

import numpy as np
from scipy import stats


class Reaching(NamedTuple):
    reached: bool
    episode: int | None
    """Training episode (1-based) at which the trailing mean first reached the threshold."""
    seconds: float | None
    env_steps: int | None
    best_mean: float
    """The best trailing-window mean return of the run."""


def trailing_means(returns: np.ndarray, window: int) -> np.ndarray:
    """Mean of each full window of episodes, indexed by the window's last episode (length n − window + 1)."""
    window = min(window, len(returns))
    return np.convolve(returns, np.ones(window) / window, mode="valid")


def reaching(returns: np.ndarray, seconds: np.ndarray, env_steps: np.ndarray, threshold: float,
             window: int = 100) -> Reaching:
    means = trailing_means(returns, window)
    hits = np.flatnonzero(means >= threshold)
    best = float(means.max())
    if not len(hits):
        return Reaching(False, None, None, None, best)
    i = int(hits[0]) + min(window, len(returns)) - 1  # the episode that completes the first good window
    return Reaching(True, i + 1, float(seconds[i]), int(env_steps[i]), best)


class Difference(NamedTuple):
    """mean(a) − mean(b) with the half-width of its Welch 95 % interval."""

    difference: float
    half_width: float

    def verdict(self) -> str:
        """'higher' or 'lower' where the interval excludes 0, else 'no clear difference' ('—' without an
        interval)."""
        if not np.isfinite(self.half_width):
            return "—"
        if abs(self.difference) <= self.half_width:
            return "no clear difference"
        return "higher" if self.difference > 0 else "lower"


def difference(a, b, level: float = 0.95) -> Difference:
    """Welch's interval for the difference of two means (unequal variances, Welch–Satterthwaite
    degrees of freedom): how two methods' per-seed numbers compare. Missing (nan) values are left out;
    nan where either side has fewer than two."""
    a, b = (np.asarray(x, dtype=float) for x in (a, b))
    a, b = a[np.isfinite(a)], b[np.isfinite(b)]
    if min(len(a), len(b)) < 2:
        return Difference(float("nan"), float("nan"))
    if a.var(ddof=1) == 0 and b.var(ddof=1) == 0:  # scipy's t statistic would be 0/0
        return Difference(float(a.mean() - b.mean()), 0.0)
    with warnings.catch_warnings():  # near-identical samples: scipy warns of catastrophic cancellation
        warnings.simplefilter("ignore", RuntimeWarning)
        ci = stats.ttest_ind(a, b, equal_var=False).confidence_interval(level)
    return Difference(float(a.mean() - b.mean()), float((ci.high - ci.low) / 2))
