"""Coverage-aware exploration (``explore.stop = coverage``) against Table 4.1's fixed budget, on Chapter 4's
domains: the exploration alone, no training.

Per domain and rule, mean ± 95 % CI (Student t) over the seeds: episodes explored, abstract states seen,
goal abstract states reached, entries into goal states, the exploration's seconds, and the AMDP's reward
unit (the factor ``shaping.scale = auto`` puts on V). The coverage rule's
cap is Table 4.1's budget, so it can only explore less. Run: `python benchmarks/results/coverage_stop.py --seeds
100-104` (`--quick`: 2 seeds, a tenth of the budgets).
"""

from __future__ import annotations

import argparse

import numpy as np

import _path  # noqa: F401  (benchmarks/ on sys.path, for quick and machine)
from abshape_cli.abstraction.amdp import coverage
from abshape_cli.config import override, parse_seeds
from abshape_cli.pipeline.records import Upstream
from abshape_cli.pipeline.upstream import compute_amdp, compute_explore
from abshape_cli.presets import preset
from chapter4_results import THRESHOLDS, ci
from machine import describe
from quick import add_quick, pick

COLUMNS = {"episodes": "episodes", "states_seen": "abstract states seen", "goal_states_reached": "goal states reached",
           "goal_entries": "entries into goal states", "seconds": "seconds",
           "reward_unit": "reward unit c (scale auto)"}


def measure(env: str, stop: str, seed: int, scale: float) -> dict:
    config = preset(env)
    config = override(config, explore=override(config.explore, stop=stop,
                                               episodes=max(1, int(config.explore.episodes * scale))))
    explored, upstream = compute_explore(config, seed, Upstream(), None, "explore")
    _, upstream = compute_amdp(config, seed, upstream, None, "amdp")
    amdp = upstream.need("amdp").amdp
    entries = int(amdp.goal[upstream.need("explored").exploration.dst].sum())
    return {"episodes": explored.summary["episodes"], "seconds": explored.duration_s, "goal_entries": entries,
            **{k: v for k, v in coverage(amdp).items() if k in COLUMNS}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default=None, help="[100-104] (--quick: 100-101)")
    parser.add_argument("--envs", default=",".join(THRESHOLDS))
    add_quick(parser, "2 seeds, a tenth of the budgets")
    args = parser.parse_args()
    seeds = parse_seeds(None, pick(args.seeds, args.quick, "100-101", "100-104"))
    print(f"{describe()}; seeds {seeds[0]}–{seeds[-1]}; mean ± 95 % CI (Student t)\n")
    print("| domain | stop | " + " | ".join(COLUMNS.values()) + " |")
    print("|---|---|" + "---|" * len(COLUMNS))
    for env in args.envs.split(","):
        for stop in ("episodes", "coverage"):
            rows = [measure(env, stop, seed, 0.1 if args.quick else 1.0) for seed in seeds]
            units = np.array([r["reward_unit"] for r in rows])
            print(f"| {env} | {stop} | " + " | ".join(ci(np.array([r[k] for r in rows], dtype=float))
                                                    for k in COLUMNS if k != "reward_unit")
                  + f" | {units.mean():.3f} ({units.min():.3f} … {units.max():.3f}) |", flush=True)


if __name__ == "__main__":
    main()
