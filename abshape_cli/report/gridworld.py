"""Chapter 3's figures: the maps (Fig 3.1), a tiling drawn over a map (Fig 3.2), reward per episode for
each abstraction (Fig 3.3) and the time each abstraction costs (Fig 3.4); reward per episode is also
Chapter 5's Fig 5.10.

Pure plotting, as :mod:`abshape_cli.report.curves`: layouts, partitions and per-run arrays in, files out.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from abshape_cli.abstraction.knowledge_amdp import RegionPartition
from abshape_cli.envs.layout import Layout
from abshape_cli.report.colours import styles
from abshape_cli.report.curves import Band, band_limits, mean_ci, plt, save_figure, smooth


@dataclass(frozen=True)
class EpisodeCurve:
    env: str
    label: str
    """The abstraction: ``Q(λ)`` (no shaping), ``rooms`` or ``k×k tiles``."""
    seed: int
    returns: np.ndarray
    seconds: float
    """Wall time of the run: building and solving its AMDP plus all its episodes (Fig 3.4)."""
    window: int | None = None
    """Its own smoothing where the thesis fixes it (Fig 5.10: World Models over 20); None: the figure's."""


def _draw_map(ax, layout: Layout, title: str) -> None:
    ax.imshow(~layout.walls, cmap="gray", vmin=-0.3, vmax=1, interpolation="nearest")
    for (x, y), text, colour in ([(layout.start, "S", "tab:red"), (layout.goal, "G", "tab:green")]
                                 + [(f, "F", "gold") for f in layout.flags]):
        ax.add_patch(plt.Rectangle((x - 0.5, y - 0.5), 1, 1, color=colour))
        ax.text(x, y, text, ha="center", va="center", fontsize=7, fontweight="bold")
    ax.set_title(title, fontsize=10)
    ax.set_xticks([])
    ax.set_yticks([])


def plot_maps(layouts: dict[str, Layout], out: Path) -> list[Path]:
    """Fig 3.1: every map, S red, G green, flags yellow."""
    fig, axes = plt.subplots(2, -(-len(layouts) // 2), figsize=(15, 7), constrained_layout=True, squeeze=False)
    for ax, (name, layout) in zip(axes.ravel(), layouts.items()):
        _draw_map(ax, layout, f"{name} ({layout.width}×{layout.height})")
    for ax in axes.ravel()[len(layouts):]:
        ax.axis("off")
    return save_figure(fig, out)


def plot_partition(layout: Layout, partition: RegionPartition, title: str, out: Path) -> list[Path]:
    """Fig 3.2: the map with each region of ``partition`` in its own colour."""
    labels = np.array(partition.labels, dtype=float)
    labels[labels < 0] = np.nan
    fig, ax = plt.subplots(figsize=(8, 8 * layout.height / layout.width + 0.6), constrained_layout=True)
    _draw_map(ax, layout, title)
    ax.imshow(labels % 10, cmap="tab10", alpha=0.45, interpolation="nearest", vmin=0, vmax=9)
    return save_figure(fig, out)


def _label_order(label: str) -> tuple:
    if "×" in label:
        return (2, int(label.split("×")[0]))
    return (0, 0) if label in ("Q(λ)", "dqn") else (1, 0) if label in ("rooms", "abstract") else (3, label)


def plot_episodes(curves: list[EpisodeCurve], out: Path, window: int | None = None) -> list[Path]:
    """Figs 3.3 and 5.10: per environment, reward per episode smoothed over ``window`` episodes
    (default: episodes/10, as Fig 3.3; a curve's own ``window`` where it has one) with a 95 % CI band, and
    unsmoothed. Each curve runs over its own episodes (the fewest of its seeds'): Fig 5.10 plots reward
    against elapsed episodes, and World Models plays many more than the DQN agents."""
    envs = sorted({c.env for c in curves})
    fig, axes = plt.subplots(len(envs), 2, figsize=(15, 4.4 * len(envs)), constrained_layout=True, squeeze=False)
    for (smoothed_ax, raw_ax), env in zip(axes, envs):
        runs = [c for c in curves if c.env == env]
        window = window or max(min(len(c.returns) for c in runs) // 10, 1)
        bands: list[Band] = []
        labels = sorted({c.label for c in runs}, key=_label_order)
        look = styles(labels)
        for label in labels:
            group = [c for c in runs if c.label == label]
            episodes = min(len(c.returns) for c in group)
            x = np.arange(1, episodes + 1)
            own = group[0].window or window
            seeds = ",".join(str(c.seed) for c in sorted(group, key=lambda c: c.seed))
            name = f"{label} (n={len(group)}; seeds {seeds}{f'; smoothed over {own}' if own != window else ''})"
            colour, linestyle = look[label]
            mean, half = mean_ci(np.stack([smooth(c.returns[:episodes], own) for c in group]))
            smoothed_ax.plot(x, mean, color=colour, linestyle=linestyle, label=name)
            smoothed_ax.fill_between(x, mean - half, mean + half, color=colour, alpha=0.2, linewidth=0)
            bands.append(Band(mean, half))
            raw_ax.plot(x, np.mean([c.returns[:episodes] for c in group], axis=0), color=colour,
                        linestyle=linestyle, linewidth=0.5)
        band_limits(smoothed_ax, bands)
        windows = {c.window or window for c in runs}
        smoothing = f"{window} episodes" if windows == {window} else f"{window} episodes, or as the legend says"
        smoothed_ax.set_title(f"{env}\nsmoothed (trailing mean of {smoothing}), mean ± 95 % CI (Student t)")
        raw_ax.set_title(f"{env}\nunsmoothed, mean across seeds")
        for ax in (smoothed_ax, raw_ax):
            ax.set_xlabel("episode")
            ax.set_ylabel("episode return (unshaped)")
            ax.grid(alpha=0.3)
        smoothed_ax.legend(loc="lower right", fontsize=7)
    return save_figure(fig, out)


def plot_timing(curves: list[EpisodeCurve], out: Path) -> list[Path]:
    """Fig 3.4: wall time of a run per abstraction (AMDP built and solved, then every episode), mean ± 95 % CI."""
    envs = sorted({c.env for c in curves})
    fig, axes = plt.subplots(len(envs), 1, figsize=(9, 4 * len(envs)), constrained_layout=True, squeeze=False)
    for ax, env in zip(axes[:, 0], envs):
        runs = [c for c in curves if c.env == env]
        labels = sorted({c.label for c in runs}, key=_label_order)
        groups = [[c.seconds for c in runs if c.label == label] for label in labels]
        means, halves = zip(*(mean_ci(np.array(g)[:, None]) for g in groups))
        spread = [h[0] for h in halves]
        ax.bar(labels, [m[0] for m in means], yerr=None if np.isnan(spread).all() else np.nan_to_num(spread),
               capsize=4, color="tab:blue", alpha=0.8)
        episodes = min(len(c.returns) for c in runs)
        ax.set_title(f"{env}: time to solve the AMDP and run {episodes} episodes (n={len(groups[0])} per bar)")
        ax.set_ylabel("seconds")
        ax.grid(alpha=0.3, axis="y")
    return save_figure(fig, out)
