"""How often the results tables' 95 % intervals contain the true value, at the seed counts we run (3, 5, 10).

Three intervals: Student t for the mean, and the stratified percentile bootstrap
(``abshape_cli.report.statistics``) for the interquartile mean and for P(X > Y). Per-seed scores are drawn
from two populations of ours, chosen to look like our runs: ``normal`` (every seed learns alike,
N(0, 1)) and ``two modes`` (30 % of the seeds fail and stay near −200, the rest learn to about −130 ± 20,
as Mountain Car's DQN seeds do). For P(X > Y), X is the same population with the failures at 10 %
(two modes) or shifted by +0.5 (normal). The true values come from 2 000 000 draws.
Writes the markdown table of docs/statistics.md.

    python benchmarks/results/interval_coverage.py             # 1 000 trials per cell, about 2 minutes
    python benchmarks/results/interval_coverage.py --quick     # 20 trials, seconds; numbers mean nothing
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

import numpy as np
from scipy import stats

import _path  # noqa: F401  (benchmarks/ on sys.path, for quick and machine)
from abshape_cli.report.statistics import interquartile_mean, iqm, probability_of_improvement
from quick import add_quick

Population = Callable[[np.random.Generator, int], np.ndarray]


def normal(shift: float) -> Population:
    return lambda rng, n: rng.normal(shift, 1.0, n)


def two_modes(failures: float) -> Population:
    def draw(rng: np.random.Generator, n: int) -> np.ndarray:
        failed = rng.random(n) < failures
        return np.where(failed, rng.normal(-200.0, 2.0, n), rng.normal(-130.0, 20.0, n))
    return draw


POPULATIONS = {"normal": (normal(0.0), normal(0.5)), "two modes": (two_modes(0.3), two_modes(0.1))}
"""Name → (Y's population, X's): the IQM and the mean are of Y; P(X > Y) compares the two."""


def truth(y: Population, x: Population, rng: np.random.Generator, draws: int = 2_000_000) -> dict[str, float]:
    ys, xs = y(rng, draws), x(rng, draws)
    return {"mean": float(ys.mean()), "iqm": float(interquartile_mean(ys)),
            "p": float(np.mean(xs > ys))}  # continuous populations: no ties


def covered(y: Population, x: Population, n: int, trials: int, true: dict[str, float],
            rng: np.random.Generator) -> dict[str, float]:
    """The share of ``trials`` samples of ``n`` seeds whose interval contains each true value."""
    hits = {"mean": 0, "iqm": 0, "p": 0}
    for trial in range(trials):
        ys, xs = y(rng, n), x(rng, n)
        half = stats.t.ppf(0.975, n - 1) * ys.std(ddof=1) / np.sqrt(n)
        hits["mean"] += abs(ys.mean() - true["mean"]) <= half
        a, p = iqm(ys, seed=trial), probability_of_improvement((xs, ys), seed=trial)
        hits["iqm"] += a.low <= true["iqm"] <= a.high
        hits["p"] += p.low <= true["p"] <= p.high
    return {k: v / trials for k, v in hits.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=None, help="samples per cell [1000] (--quick: 20)")
    parser.add_argument("--seed", type=int, default=0)
    add_quick(parser)
    args = parser.parse_args()
    trials = args.trials or (20 if args.quick else 1000)
    rng = np.random.default_rng(args.seed)
    print(f"{trials} trials per cell, generator seed {args.seed}; coverage of nominal 95 % intervals\n")
    print("| population | seeds | t interval of the mean | bootstrap interval of the IQM | "
          "bootstrap interval of P(X > Y) |")
    print("|---|---|---|---|---|")
    for name, (y, x) in POPULATIONS.items():
        true = truth(y, x, rng)
        for n in (3, 5, 10):
            share = covered(y, x, n, trials, true, rng)
            print(f"| {name} (IQM {true['iqm']:.2f}, P {true['p']:.2f}) | {n} | {share['mean']:.0%} | "
                  f"{share['iqm']:.0%} | {share['p']:.0%} |", flush=True)


if __name__ == "__main__":
    main()
