"""Summaries of learning curves for results tables: time and steps to a threshold, best running mean.

A run "reaches" the threshold at the first episode whose trailing ``window``-episode mean return is at
least the threshold; the time and environment steps there count everything the method spent, so for
UPSA they include exploration (the curve's offset).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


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
