"""Summaries of learning curves for results tables: time and steps to a threshold, best running mean,
Welch's interval for a difference of means across seeds, and the two measures of Agarwal et al. (2021)
that hold up at few seeds, the interquartile mean and the probability of improvement, with stratified
bootstrap intervals (all from scipy.stats; docs/statistics.md explains each).

A run "reaches" the threshold at the first episode whose trailing ``window``-episode mean return is at
least the threshold; the time and environment steps there count everything the method spent, so for
UPSA they include exploration (the curve's offset).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import NamedTuple, cast

import numpy as np
from numpy.typing import ArrayLike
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


def steps_to_threshold(returns: np.ndarray, env_steps: np.ndarray, threshold: float, window: int = 100,
                       offset: float = 0.0) -> tuple[float, bool]:
    """Environment steps until a run's trailing ``window``-episode mean return first reaches ``threshold``,
    the ``offset`` steps spent before training (UPSA's exploration) counted, and whether it did; a run that
    never does counts all its steps (offset and training: a lower bound of its true cost), flagged False.

    Example:
        >>> steps_to_threshold(np.array([0.0, 1.0, 2.0, 3.0]), np.array([10, 20, 30, 40]), 2.0, window=2, offset=5)
        (45.0, True)
        >>> steps_to_threshold(np.array([0.0, 1.0]), np.array([10, 20]), 5.0, window=2, offset=5)
        (25.0, False)
    """
    steps = np.asarray(env_steps, dtype=float)
    hit = reaching(np.asarray(returns, dtype=float), np.zeros(len(steps)), steps, threshold, window)
    if hit.reached:
        return float(offset + cast(int, hit.env_steps)), True
    return float(offset + (steps[-1] if len(steps) else 0.0)), False


def evaluation_scores(eval_returns: np.ndarray) -> dict[str, float]:
    """A run's scores from its greedy evaluations (each the mean return of its greedy episodes, in
    order): the final one, what the trained agent does, and the best one, the peak a paper reporting
    "best evaluation" quotes (an optimistic choice: the best of many noisy points)."""
    values = np.asarray(eval_returns, dtype=float)
    return {"final_eval": float(values[-1]), "best_eval": float(values.max())}


class Difference(NamedTuple):
    """mean(a) − mean(b) with the half-width of its Welch 95 % interval."""

    difference: float
    half_width: float

    def as_json(self) -> dict:
        """The difference, its half-width and interval and :meth:`verdict`, nan as None (JSON has no nan)."""
        def number(v: float) -> float | None:
            return float(v) if np.isfinite(v) else None

        return {"value": number(self.difference), "half_width": number(self.half_width),
                "low": number(self.difference - self.half_width), "high": number(self.difference + self.half_width),
                "verdict": self.verdict()}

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


# -- the interquartile mean and the probability of improvement (Agarwal et al. 2021) -------------------

RESAMPLES = 10_000
"""Bootstrap resamples per interval (ours): from one generator seed to another the 2.5 % and 97.5 %
quantiles of 10 000 resamples move by about 1 % of the interval's width (docs/statistics.md)."""
BOOTSTRAP_SEED = 0
"""The bootstrap's generator seed: the same scores give the same interval on every run."""


class Estimate(NamedTuple):
    """A point estimate with its 95 % stratified bootstrap interval (percentile); nan bounds where the
    interval is undefined (a side with fewer than two scores)."""

    value: float
    low: float
    high: float

    def text(self, digits: int = 1) -> str:
        """``-167.0 [-190.1, -140.2]``; ``—`` without a value, the value alone without an interval."""
        if not np.isfinite(self.value):
            return "—"
        if not np.isfinite(self.low):
            return f"{self.value:.{digits}f}"
        return f"{self.value:.{digits}f} [{self.low:.{digits}f}, {self.high:.{digits}f}]"

    def as_json(self) -> dict[str, float | None]:
        """The three numbers, nan as None (JSON has no nan)."""
        return {k: (float(v) if np.isfinite(v) else None) for k, v in self._asdict().items()}


def iqm_weights(n: int) -> np.ndarray:
    """The weight of each of ``n`` sorted scores in the interquartile mean: sorted score i stands for the
    slice [i/n, (i+1)/n] of the empirical distribution, and weighs n times the part of its slice that lies
    between the quartiles 0.25 and 0.75. The weights sum to n/2; a boundary score weighs a fraction."""
    edges = np.arange(n + 1) / n
    return n * np.clip(np.minimum(edges[1:], 0.75) - np.maximum(edges[:-1], 0.25), 0.0, None)


def interquartile_mean(scores, axis: int = -1) -> np.ndarray:
    """The mean of the middle 50 % of the scores along ``axis``: the 25 % lowest and the 25 % highest
    left out, a score that straddles a quartile counted by the fraction of it inside (so IQM(1, …, 8) =
    mean(3, 4, 5, 6) = 4.5 and IQM(1, …, 10) = (½·3 + 4 + 5 + 6 + 7 + ½·8) / 5 = 5.5). It equals
    ``scipy.stats.trim_mean(scores, 0.25)`` when the count is a multiple of 4; at other counts trim_mean
    (and so rliable's IQM) drops whole scores only, which at 3 seeds drops none and at 10 keeps 60 %."""
    x = np.sort(np.moveaxis(np.asarray(scores, dtype=float), axis, -1), axis=-1)
    weights = iqm_weights(x.shape[-1])
    return x @ weights / weights.sum()


def p_greater(x, y) -> np.ndarray:
    """P(X > Y) of one score drawn from ``x`` against one from ``y``, ties counting a half, over the last
    axis: the Mann–Whitney U of ``x`` divided by n·m."""
    d = np.asarray(x, dtype=float)[..., :, None] - np.asarray(y, dtype=float)[..., None, :]
    return np.mean((d > 0) + 0.5 * (d == 0), axis=(-2, -1))


def _finite(values) -> np.ndarray:
    values = np.asarray(values, dtype=float).ravel()
    return values[np.isfinite(values)]


def _bootstrap(statistic: Callable[..., np.ndarray], samples: list[np.ndarray], seed: int) -> Estimate:
    """``statistic(*samples)`` with the 95 % percentile interval of a stratified bootstrap: each sample
    (one method's seeds on one task) is resampled with replacement on its own, so every resample keeps
    each task's and each method's number of seeds. Percentile, not BCa: BCa's jackknife acceleration
    is unstable at 3–10 seeds and for a statistic that jumps as ranks swap (and undefined where every
    resample gives the same value); the percentile interval is also rliable's default."""
    if any(len(s) == 0 for s in samples):
        return Estimate(float("nan"), float("nan"), float("nan"))
    value = float(statistic(*samples))
    if any(len(s) < 2 for s in samples):
        return Estimate(value, float("nan"), float("nan"))
    ci = stats.bootstrap(samples, lambda *s, axis: statistic(*s), n_resamples=RESAMPLES, vectorized=True,
                         axis=-1, method="percentile", rng=np.random.default_rng(seed)).confidence_interval
    return Estimate(value, float(ci.low), float(ci.high))


def iqm(*tasks: ArrayLike, seed: int = BOOTSTRAP_SEED) -> Estimate:
    """The interquartile mean of the per-seed scores of one or more tasks taken together (each argument
    one task's scores; missing ones, nan, left out), with its stratified bootstrap 95 % interval. Scores
    of several tasks are pooled as they are, so give them on a common scale."""
    return _bootstrap(lambda *s: interquartile_mean(np.concatenate(s, axis=-1)), [_finite(t) for t in tasks], seed)


def probability_of_improvement(*pairs: tuple[ArrayLike, ArrayLike], seed: int = BOOTSTRAP_SEED) -> Estimate:
    """P(X > Y): the chance that a run of method X scores higher than a run of method Y on the same
    task, ties counting a half, averaged over the tasks; each argument is one task's (X's scores, Y's
    scores). With its stratified bootstrap 95 % interval. 0.5 is no difference; it needs no common scale
    across tasks, since each task only ranks its own scores."""
    samples = [_finite(s) for pair in pairs for s in pair]
    return _bootstrap(lambda *s: np.mean([p_greater(x, y) for x, y in zip(s[::2], s[1::2], strict=True)], axis=0),
                      samples, seed)
