"""World Models' CMA-ES, generation by generation (thesis §5.13.1): the best member's, the members' mean
and the CMA mean's score, mean ± 95 % CI across seeds. Pure plotting, as :mod:`abshape_cli.report.curves`."""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from abshape_cli.report.curves import mean_ci, plt, save_figure

SERIES = (("best", "best member", "tab:green"), ("mean", "members' mean", "tab:blue"),
          ("cma_mean", "CMA mean", "tab:red"))


class GenerationCurve(NamedTuple):
    seed: int
    best: np.ndarray
    mean: np.ndarray
    cma_mean: np.ndarray
    """One score per generation: a member's is its mean return over its episodes."""


def plot_generations(curves: list[GenerationCurve], out: Path, title: str) -> list[Path]:
    """Score against generation, each series over the seeds' common generations."""
    fig, ax = plt.subplots(figsize=(8, 4.4), constrained_layout=True)
    generations = min(len(c.best) for c in curves)
    x = np.arange(generations)
    seeds = ",".join(str(c.seed) for c in sorted(curves, key=lambda c: c.seed))
    for field, label, colour in SERIES:
        mean, half = mean_ci(np.stack([getattr(c, field)[:generations] for c in curves]))
        ax.plot(x, mean, color=colour, label=label)
        ax.fill_between(x, mean - half, mean + half, color=colour, alpha=0.2, linewidth=0)
    ax.set_title(f"{title} (n={len(curves)}; seeds {seeds}; mean ± 95 % CI, unsmoothed)")
    ax.set_xlabel("CMA-ES generation")
    ax.set_ylabel("score (mean episode return)")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    return save_figure(fig, out)
