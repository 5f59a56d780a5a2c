"""Reward against wall-clock time and against episodes, mean ± 95 % CI across seeds (thesis Fig 4.4).

Pure plotting: it takes :class:`RunCurve` objects and writes figures; reading the store is the stages
layer's job. On the time axis UPSA's curve includes its exploration phase (raw returns of the exploration
episodes, a dotted line at its mean end) and every curve is cut at the fastest method's finish.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy import stats  # noqa: E402

COLOURS = {"dqn": "tab:blue", "upsa": "tab:grey", "mrl": "tab:green"}
VARIANT_COLOURS = ("tab:orange", "tab:red", "tab:purple", "tab:brown")
"""For labels that are not a method alone (a variant such as ``upsa, ω = 0.1``), in order."""


@dataclass(frozen=True)
class RunCurve:
    env: str
    label: str
    """The method, or a variant of it (``upsa, ω = 0.1``): one curve per label."""
    seed: int
    returns: np.ndarray
    """Unshaped return of each training episode."""
    times: np.ndarray
    """Wall-clock seconds at each training episode's end, counted from the start of the method
    (for UPSA: from the start of exploration, so including exploration, AMDP building and solving)."""
    explore_returns: np.ndarray
    explore_times: np.ndarray
    """The exploration episodes (empty for methods without one)."""
    explore_end: float | None = None
    """Seconds at which the learner began (UPSA: exploration + AMDP + solve), or None."""


def mean_ci(values: np.ndarray, level: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """Mean over axis 0 and the half-width of its t confidence interval (nan entries ignored; nan where
    fewer than two values)."""
    n = np.sum(~np.isnan(values), axis=0)
    with warnings.catch_warnings():  # columns with no or one value: nan, by design
        warnings.simplefilter("ignore", RuntimeWarning)
        mean = np.nanmean(values, axis=0)
        sd = np.nanstd(values, axis=0, ddof=1)
    quantiles = stats.t.ppf(0.5 + level / 2, np.where(n > 1, n - 1, np.nan))
    return mean, quantiles * sd / np.sqrt(np.maximum(n, 1))


def smooth(x: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving mean over ``window`` episodes (shorter at the start)."""
    cumulative = np.concatenate([[0.0], np.cumsum(x, dtype=np.float64)])
    i = np.arange(1, len(x) + 1)
    lo = np.maximum(i - window, 0)
    return (cumulative[i] - cumulative[lo]) / (i - lo)


def step_at(times: np.ndarray, values: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """The value of the latest episode finished by each grid time (nan before the first)."""
    i = np.searchsorted(times, grid, side="right") - 1
    return np.where(i >= 0, values[np.maximum(i, 0)], np.nan)


def time_series(curve: RunCurve, window: int | None) -> tuple[np.ndarray, np.ndarray]:
    returns = smooth(curve.returns, window) if window else curve.returns
    return (np.concatenate([curve.explore_times, curve.times]),
            np.concatenate([curve.explore_returns, returns]))


def _draw_row(axes, curves: list[RunCurve], window: int, points: int) -> float:
    """One environment's three panels; returns the time at which its axis was cut. The y axes span the
    mean curves, their lowest 2 % of points left out, so that a few costly episodes (a Puddle World run
    wading through a puddle scores −3 000) do not flatten everything else."""
    labels = sorted({c.label for c in curves}, key=lambda m: (list(COLOURS).index(m) if m in COLOURS else 99, m))
    by_label = {m: [c for c in curves if c.label == m] for m in labels}
    t_end = min(min(c.times[-1] for c in runs) for runs in by_label.values())  # the fastest method's finish
    grid = np.linspace(0.0, t_end, points)
    variant_colours = iter(VARIANT_COLOURS)
    means = []
    for name, runs in by_label.items():
        colour = COLOURS[name] if name in COLOURS else next(variant_colours, None)
        seeds = ",".join(str(c.seed) for c in sorted(runs, key=lambda c: c.seed))
        method, _, variant = name.partition(", ")
        label = f"{method.upper()}{', ' + variant if variant else ''} (n={len(runs)}; seeds {seeds})"
        for ax, w in ((axes[0], None), (axes[1], window)):
            mean, half = mean_ci(np.stack([step_at(*time_series(c, w), grid) for c in runs]))
            ax.plot(grid, mean, color=colour, label=label)
            means.append(mean)
            ax.fill_between(grid, mean - half, mean + half, color=colour, alpha=0.25, linewidth=0)
        episodes = min(len(c.returns) for c in runs)
        mean, half = mean_ci(np.stack([smooth(c.returns[:episodes], window) for c in runs]))
        x = np.arange(1, episodes + 1)
        axes[2].plot(x, mean, color=colour, label=label)
        means.append(mean)
        axes[2].fill_between(x, mean - half, mean + half, color=colour, alpha=0.25, linewidth=0)
        ends = [c.explore_end for c in runs if c.explore_end is not None]
        if ends:
            for ax in axes[:2]:
                ax.axvline(float(np.mean(ends)), color="black", linestyle=":", linewidth=1.2)
    values = np.concatenate(means)
    low, high = np.nanpercentile(values, 2), np.nanmax(values)
    pad = 0.1 * (high - low) or 1.0
    for ax in axes:
        ax.set_ylim(low - pad, high + pad)
    axes[0].set_title(f"{curves[0].env}: raw, against time")
    axes[1].set_title("smoothed, against time")
    axes[2].set_title("smoothed, against training episodes")
    for ax in axes[:2]:
        ax.set_xlabel(f"wall-clock time (s), exploration included; cut at {t_end:.0f} s")
    axes[2].set_xlabel("training episode")
    for ax in axes:
        ax.set_ylabel("episode return (unshaped)")
        ax.grid(alpha=0.3)
    axes[2].legend(loc="best", fontsize=8)
    return t_end


def plot_comparison(curves: list[RunCurve], out: Path, *, window: int = 25, points: int = 400) -> list[Path]:
    """One row per environment (thesis Fig 4.4): raw and smoothed reward against time, and smoothed reward
    against training episodes. Saved as ``out.png`` and ``out.pdf``."""
    envs = sorted({c.env for c in curves})
    fig, axes = plt.subplots(len(envs), 3, figsize=(16, 4.6 * len(envs)), constrained_layout=True, squeeze=False)
    for row, env in zip(axes, envs):
        _draw_row(row, [c for c in curves if c.env == env], window, points)
    fig.suptitle(f"mean ± 95 % CI (Student t) across seeds; smoothed: trailing mean of {window} episodes; dotted "
                 "line: end of UPSA's exploration (AMDP built and solved); time axes cut at the fastest method's "
                 "finish", fontsize=10)
    return save_figure(fig, out)


def save_figure(fig, out: Path) -> list[Path]:
    """Write ``out.png`` and ``out.pdf`` and close the figure."""
    out.parent.mkdir(parents=True, exist_ok=True)
    paths = [out.with_suffix(".png"), out.with_suffix(".pdf")]
    for path in paths:
        fig.savefig(path, dpi=130)
    plt.close(fig)
    return paths
