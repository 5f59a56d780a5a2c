"""Reward against environment steps, wall-clock time and episodes, mean ± 95 % CI across seeds (thesis
Fig 4.4), and the greedy evaluations against steps and episodes.

Pure plotting: it takes :class:`RunCurve` objects and writes figures; reading the store is the results
layer's job. Three rules keep the axes from being gamed by scheduling:

- **Steps** are every environment step the method spent: UPSA's exploration steps come first (an
  offset; its exploration episodes are drawn over them), then the learner's.
- **Time** is each run's own: its upstream stages' seconds (exploration, AMDP, solve), then its env
  steps × its method's median cost per step (:func:`seconds_per_step`). A seed trained in a batch is
  charged its share of the batch's updates, so a seed left alone in a batch has a clock twice as long;
  the median over the method's seeds is that of the usual batch, and every seed of a method runs on
  the same cost.
- **Episodes** count the same way: the exploration's episodes first, so that a learner whose
  exploration counts in its budget is drawn at the episodes of the budget it plays.
- **The cut**: each method's curve ends at its median seed's finish (seeds done sooner hold their last
  value); the axis ends at the latest of those, so no method is cut short, least of all by one
  configuration that ends early.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy import stats  # noqa: E402

from abshape_cli.report.colours import METHOD_COLOURS, method_of, styles  # noqa: E402

AXES = ("steps", "time")
"""The x axes of a comparison's return panels; the first is the default."""
_EMPTY = np.zeros(0)


@dataclass(frozen=True)
class RunCurve:
    env: str
    label: str
    """The method, or a variant of it (``upsa, ω = 0.1``): one curve per label."""
    seed: int
    returns: np.ndarray
    """Unshaped return of each training episode."""
    steps: np.ndarray
    """Environment steps at each training episode's end, counted from the learner's start."""
    seconds: np.ndarray
    """The run's recorded seconds at each training episode's end, from the learner's start (a batched
    seed's: its own steps and its share of the batch's updates)."""
    explore_returns: np.ndarray = field(default_factory=lambda: _EMPTY)
    explore_steps: np.ndarray = field(default_factory=lambda: _EMPTY)
    """Cumulative environment steps at each exploration episode's end (empty without an exploration)."""
    explore_seconds: np.ndarray = field(default_factory=lambda: _EMPTY)
    """Seconds at each exploration episode's end, from the exploration's start."""
    offset_steps: float = 0.0
    """Environment steps spent before the learner began (UPSA: its exploration's)."""
    offset_seconds: float = 0.0
    """Seconds spent before the learner began (UPSA: exploration, AMDP building and solving)."""
    upstream: bool = False
    """Whether the run has stages before its learner (a dotted line marks their mean end)."""
    eval_episodes: np.ndarray = field(default_factory=lambda: _EMPTY)
    """Training episodes done at each greedy evaluation (1-based; empty without evaluations)."""
    eval_returns: np.ndarray = field(default_factory=lambda: _EMPTY)
    """Mean unshaped return of each evaluation's greedy episodes."""

    @property
    def explore_episodes(self) -> int:
        """Episodes played before the learner began (UPSA: its exploration's; 0 without one)."""
        return len(self.explore_steps)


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
    """The value of the latest episode finished by each grid point (nan before the first)."""
    i = np.searchsorted(times, grid, side="right") - 1
    return np.where(i >= 0, values[np.maximum(i, 0)], np.nan)


def seconds_per_step(runs: list[RunCurve]) -> float:
    """A method's cost per learner step: the median over its runs of recorded seconds over env steps."""
    return float(np.median([c.seconds[-1] / max(c.steps[-1], 1) for c in runs]))


def run_series(curve: RunCurve, axis: str, window: int | None, cost: float) -> tuple[np.ndarray, np.ndarray]:
    """A run's (x, return) points on ``axis``: its exploration episodes (raw), then its training
    episodes (smoothed over ``window`` when given); time at ``cost`` seconds per learner step."""
    returns = smooth(curve.returns, window) if window else curve.returns
    if axis == "steps":
        x, explore = curve.offset_steps + curve.steps, curve.explore_steps
    else:
        x, explore = curve.offset_seconds + cost * curve.steps, curve.explore_seconds
    return np.concatenate([explore, x]), np.concatenate([curve.explore_returns, returns])


class Band(NamedTuple):
    mean: np.ndarray
    half: np.ndarray
    """Half-width of the 95 % t interval (nan where fewer than two seeds)."""


class Panel(NamedTuple):
    """One panel's curves on a common grid: ``bands[label]`` is nan past the method's median finish."""

    grid: np.ndarray
    bands: dict[str, Band]
    finishes: dict[str, float]
    """Each label's median finish (the x of its median seed's last episode)."""
    end: float
    """Where the axis ends: the latest median finish."""


def panel(curves: list[RunCurve], axis: str, window: int | None = None, points: int = 400) -> Panel:
    """Mean ± CI of each label's runs against ``axis`` (``steps`` or ``time``), by :mod:`this module's
    <abshape_cli.report.curves>` rules: own time, each curve to its median finish, the axis to the latest."""
    by_label = _by_label(curves)
    costs = {m: seconds_per_step(runs) for m, runs in by_label.items()}
    ends = {m: [run_series(c, axis, None, costs[m])[0][-1] for c in runs] for m, runs in by_label.items()}
    finishes = {m: float(np.median(e)) for m, e in ends.items()}
    end = max(finishes.values())
    grid = np.linspace(0.0, end, points)
    bands = {}
    for m, runs in by_label.items():
        mean, half = mean_ci(np.stack([step_at(*run_series(c, axis, window, costs[m]), grid) for c in runs]))
        past = grid > finishes[m]
        bands[m] = Band(np.where(past, np.nan, mean), np.where(past, np.nan, half))
    return Panel(grid, bands, finishes, end)


def _by_label(curves: list[RunCurve]) -> dict[str, list[RunCurve]]:
    order = list(METHOD_COLOURS)
    labels = sorted({c.label for c in curves},
                    key=lambda m: (order.index(method_of(m)) if method_of(m) in order else 99, m))
    return {m: sorted((c for c in curves if c.label == m), key=lambda c: c.seed) for m in labels}


def _legend(label: str, runs: list[RunCurve]) -> str:
    method, _, variant = label.partition(", ")
    seeds = ",".join(str(c.seed) for c in runs)
    return f"{method.upper()}{', ' + variant if variant else ''} (n={len(runs)}; seeds {seeds})"


def band_limits(ax, bands: list[Band]) -> None:
    """y limits that show every band whole (a band missing where fewer than two seeds: its mean)."""
    lows = [np.where(np.isnan(b.half), b.mean, b.mean - b.half) for b in bands]
    highs = [np.where(np.isnan(b.half), b.mean, b.mean + b.half) for b in bands]
    values = np.concatenate([*lows, *highs])
    if not np.isfinite(values).any():
        return
    low, high = float(np.nanmin(values)), float(np.nanmax(values))
    pad = 0.05 * (high - low) or 1.0
    ax.set_ylim(low - pad, high + pad)


def _draw_band(ax, x: np.ndarray, band: Band, style, label: str | None) -> None:
    ax.plot(x, band.mean, color=style.colour, linestyle=style.linestyle, label=label)
    ax.fill_between(x, band.mean - band.half, band.mean + band.half, color=style.colour, alpha=0.2, linewidth=0)


AXIS_TEXT = {"steps": "environment steps, exploration included",
             "time": "seconds (each run's own), exploration included"}


def _draw_panel(ax, curves: list[RunCurve], axis: str, window: int | None, points: int) -> Panel:
    by_label = _by_label(curves)
    look = styles(list(by_label))
    drawn = panel(curves, axis, window, points)
    for m, runs in by_label.items():
        _draw_band(ax, drawn.grid, drawn.bands[m], look[m], _legend(m, runs))
        offsets = [c.offset_steps if axis == "steps" else c.offset_seconds for c in runs if c.upstream]
        if offsets:
            ax.axvline(float(np.mean(offsets)), color=look[m].colour, linestyle=":", linewidth=1.2)
    band_limits(ax, list(drawn.bands.values()))
    unit = "steps" if axis == "steps" else "s"
    ax.set_xlabel(f"{AXIS_TEXT[axis]}\naxis ends at the latest median finish, {drawn.end:,.0f} {unit}")
    return drawn


def _draw_row(axes, curves: list[RunCurve], window: int, points: int, axis: str = "steps") -> dict[str, Panel]:
    """One environment's four panels: raw and smoothed return against ``axis``, smoothed against the
    other axis, smoothed against episodes (the learner's after its exploration's). Returns the three x-axis
    panels by name."""
    other = AXES[1] if axis == AXES[0] else AXES[0]
    panels = {"raw": _draw_panel(axes[0], curves, axis, None, points),
              axis: _draw_panel(axes[1], curves, axis, window, points),
              other: _draw_panel(axes[2], curves, other, window, points)}
    by_label = _by_label(curves)
    look = styles(list(by_label))
    bands = []
    for m, runs in by_label.items():
        episodes = min(len(c.returns) for c in runs)
        band = Band(*mean_ci(np.stack([smooth(c.returns[:episodes], window) for c in runs])))
        x = runs[0].explore_episodes + np.arange(1, episodes + 1)  # one exploration budget for a method's seeds
        _draw_band(axes[3], x, band, look[m], _legend(m, runs))
        bands.append(band)
    band_limits(axes[3], bands)
    env = curves[0].env
    axes[0].set_title(f"{env}: raw, against {axis}")
    axes[1].set_title(f"smoothed, against {axis}")
    axes[2].set_title(f"smoothed, against {other}")
    axes[3].set_title("smoothed, against episodes")
    axes[3].set_xlabel(f"{EPISODE_AXIS_TEXT}\n(each method to its fewest seed's episodes)")
    for ax in axes:
        ax.set_ylabel("episode return (unshaped)")
        ax.grid(alpha=0.3)
    axes[3].legend(loc="best", fontsize=8)
    return panels


EPISODE_AXIS_TEXT = "episode, exploration's first (the learner's start after them)"

CAPTION = ("mean ± 95 % CI (Student t) across seeds; smoothed: trailing mean of {window} episodes. Steps: every "
           "environment step, exploration's first (dotted line: exploration, AMDP and solve done). Time: the "
           "upstream stages' own seconds, then env steps × the method's median seconds per step over its seeds "
           "(so batching does not move a seed's clock). Each curve ends at its method's median seed's finish "
           "(seeds done sooner hold their last value); each axis at the latest such finish.")


def plot_comparison(curves: list[RunCurve], out: Path, *, window: int = 25, points: int = 400,
                    axis: str = "steps") -> list[Path]:
    """One row per environment (thesis Fig 4.4 with ``axis="time"``): raw and smoothed reward against
    ``axis`` (environment steps by default), smoothed against the other, and against episodes (the
    exploration's first, as on the steps axis). Saved as ``out.png`` and ``out.pdf``."""
    if axis not in AXES:
        raise ValueError(f"Expect axis in {AXES}, actually: {axis!r}")
    envs = sorted({c.env for c in curves})
    fig, axes = plt.subplots(len(envs), 4, figsize=(21, 4.6 * len(envs)), constrained_layout=True, squeeze=False)
    for row, env in zip(axes, envs):
        _draw_row(row, [c for c in curves if c.env == env], window, points, axis)
    fig.suptitle(CAPTION.format(window=window), fontsize=9, wrap=True)
    return save_figure(fig, out)


# -- greedy evaluations -------------------------------------------------------------------------------

def evaluation_series(curve: RunCurve) -> tuple[np.ndarray, np.ndarray]:
    """A run's evaluations as (environment steps, mean greedy return): the steps its method had spent
    when each ran (exploration included)."""
    steps = curve.offset_steps + curve.steps[curve.eval_episodes.astype(int) - 1]
    return steps, curve.eval_returns


def evaluation_panels(curves: list[RunCurve], points: int = 400) -> tuple[Panel, dict[str, tuple[np.ndarray, Band]]]:
    """The evaluation figure's numbers: against steps (a :class:`Panel`, by :func:`panel`'s cut rule),
    and against episodes, the exploration's counted first (label → episodes done at the evaluations every
    seed made, and their band)."""
    by_label = _by_label([c for c in curves if len(c.eval_episodes)])
    finishes = {m: float(np.median([evaluation_series(c)[0][-1] for c in runs])) for m, runs in by_label.items()}
    end = max(finishes.values())
    grid = np.linspace(0.0, end, points)
    bands, by_episode = {}, {}
    for m, runs in by_label.items():
        mean, half = mean_ci(np.stack([step_at(*evaluation_series(c), grid) for c in runs]))
        past = grid > finishes[m]
        bands[m] = Band(np.where(past, np.nan, mean), np.where(past, np.nan, half))
        common = min(len(c.eval_episodes) for c in runs)
        by_episode[m] = (runs[0].explore_episodes + runs[0].eval_episodes[:common],
                         Band(*mean_ci(np.stack([c.eval_returns[:common] for c in runs]))))
    return Panel(grid, bands, finishes, end), by_episode


def plot_evaluation(curves: list[RunCurve], out: Path, *, points: int = 400) -> list[Path]:
    """Per environment: the mean greedy evaluation return (mean ± 95 % CI across seeds) against
    environment steps and against episodes (the exploration's first). Runs without evaluations are left out."""
    curves = [c for c in curves if len(c.eval_episodes)]
    if not curves:
        raise ValueError("none of these runs has evaluations")
    envs = sorted({c.env for c in curves})
    fig, axes = plt.subplots(len(envs), 2, figsize=(13, 4.6 * len(envs)), constrained_layout=True, squeeze=False)
    for (steps_ax, episodes_ax), env in zip(axes, envs):
        mine = [c for c in curves if c.env == env]
        by_label = _by_label(mine)
        look = styles(list(by_label))
        drawn, by_episode = evaluation_panels(mine, points)
        for m, runs in by_label.items():
            _draw_band(steps_ax, drawn.grid, drawn.bands[m], look[m], _legend(m, runs))
            episodes, band = by_episode[m]
            _draw_band(episodes_ax, episodes, band, look[m], _legend(m, runs))
        band_limits(steps_ax, list(drawn.bands.values()))
        band_limits(episodes_ax, [band for _, band in by_episode.values()])
        steps_ax.set_title(f"{env}: greedy evaluation, against environment steps")
        steps_ax.set_xlabel(f"{AXIS_TEXT['steps']}\naxis ends at the latest median finish, {drawn.end:,.0f} steps")
        episodes_ax.set_title("greedy evaluation, against episodes")
        episodes_ax.set_xlabel(f"{EPISODE_AXIS_TEXT}, done")
        for ax in (steps_ax, episodes_ax):
            ax.set_ylabel("mean greedy return (unshaped)")
            ax.grid(alpha=0.3)
        episodes_ax.legend(loc="best", fontsize=8)
    fig.suptitle("mean ± 95 % CI (Student t) across seeds of each evaluation's mean greedy return (argmax Q, on a "
                 "separate unshaped env); between evaluations a run holds its last; each curve ends at its "
                 "method's median seed's last evaluation", fontsize=9)
    return save_figure(fig, out)


def save_figure(fig, out: Path) -> list[Path]:
    """Write ``out.png`` and ``out.pdf`` and close the figure."""
    out.parent.mkdir(parents=True, exist_ok=True)
    paths = [out.with_suffix(".png"), out.with_suffix(".pdf")]
    for path in paths:
        fig.savefig(path, dpi=130)
    plt.close(fig)
    return paths
