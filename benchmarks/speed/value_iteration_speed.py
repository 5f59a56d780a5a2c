"""Value-iteration time on AMDPs of 2 500 to 10^6 abstract states.

- Mountain Car, the preset's 50×50 AMDP from a real 500-episode exploration (thesis: < 10 s; target 5 ms),
  also solved by a plain Python sweep over states for reference;
- Mountain Car at 400×400 (160 000 abstract states) from a 2 000-episode exploration;
- synthetic 4-neighbour grids of 320×320 (102 400) and 1000×1000 (10^6) states, step penalty, goal in one
  corner: the longest shortest paths (640 and 2 000 transitions), the hardest case for sweep counts.
Each is the median of several solves. Run: `python benchmarks/speed/value_iteration_speed.py` (`--quick`: the same
cases at toy sizes, a few seconds, for CI).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

import _path  # noqa: F401  (benchmarks/ on sys.path, for quick and machine)
from abshape_cli.abstraction.amdp import AMDP, build_amdp
from abshape_cli.abstraction.exploration import explore
from abshape_cli.abstraction.goal import goal_mask
from abshape_cli.abstraction.partition import UniformPartition
from abshape_cli.abstraction.value_iteration import value_iteration
from abshape_cli.envs.make import make_env
from machine import describe
from quick import add_quick

GAMMA = 0.995


def mountain_car_amdp(bins: int, episodes: int) -> AMDP:
    fine = UniformPartition((-1.2, -0.07), (0.6, 0.07), (bins, bins), ("position", "velocity"))
    coarse = UniformPartition((-1.2, -0.07), (0.6, 0.07), (5, 5), ("position", "velocity"))
    e = explore(make_env("MountainCar-v0"), fine, coarse, episodes=episodes, epsilon=0.1, action_repeat=64, seed=0)
    goal = goal_mask("position > 0.5", fine.names, fine.centres())
    return build_amdp(fine.n_states, e.src, e.dst, e.reward, e.starts, goal, "mean-return")


def grid_amdp(side: int) -> AMDP:
    z = np.arange(side * side).reshape(side, side)
    pairs = [(z[:, :-1], z[:, 1:]), (z[:, 1:], z[:, :-1]), (z[:-1, :], z[1:, :]), (z[1:, :], z[:-1, :])]
    src = np.concatenate([a.ravel() for a, _ in pairs])
    dst = np.concatenate([b.ravel() for _, b in pairs])
    order = np.argsort(src, kind="stable")
    goal = np.zeros(side * side, dtype=bool)
    goal[-1] = True
    return AMDP(side * side, src[order], dst[order], -np.ones(len(src)), goal, np.ones(side * side, dtype=bool))


def plain_sweeps(amdp: AMDP, gamma: float, tol: float = 1e-6) -> float:
    """Reference: textbook value iteration, a Python loop over states and their successors per sweep."""
    successors = [[] for _ in range(amdp.n_states)]
    for s, d, r in zip(amdp.src.tolist(), amdp.dst.tolist(), amdp.reward.tolist()):
        successors[s].append((d, r))
    goal = amdp.goal.tolist()
    t0 = time.perf_counter()
    v = [0.0] * amdp.n_states
    while True:
        delta = 0.0
        for s, succ in enumerate(successors):
            if goal[s] or not succ:
                continue
            best = max(r + gamma * v[d] for d, r in succ)
            delta = max(delta, abs(best - v[s]))
            v[s] = best
        if delta < tol:
            return time.perf_counter() - t0


def timed(amdp: AMDP, repeats: int) -> tuple[float, int, int]:
    times, result = [], None
    for _ in range(repeats):
        result = value_iteration(amdp, GAMMA)
        times.append(result.seconds)
    return statistics.median(times), result.iterations, int((result.reaches_goal & amdp.seen).sum())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip-million", action="store_true", help="Leave out the 10^6-state grid.")
    add_quick(parser, "the same cases at toy sizes")
    args = parser.parse_args()
    print(f"machine: {describe()}, numpy {np.__version__}, gamma {GAMMA}")
    if args.quick:
        print("quick mode: toy sizes, timings are not comparable to the full run")
        cases = [("MountainCar 50x50, 200 episodes (quick)", mountain_car_amdp(50, 200), 3),
                 ("MountainCar 100x100, 200 episodes (quick)", mountain_car_amdp(100, 200), 1),
                 ("grid 32x32 (quick)", grid_amdp(32), 1)]
        if not args.skip_million:
            cases.append(("grid 100x100 (quick)", grid_amdp(100), 1))
    else:
        cases = [("MountainCar 50x50 (preset)", mountain_car_amdp(50, 500), 50),
                 ("MountainCar 400x400, 2000 episodes", mountain_car_amdp(400, 2000), 5),
                 ("grid 320x320", grid_amdp(320), 3)]
        if not args.skip_million:
            cases.append(("grid 1000x1000", grid_amdp(1000), 1))
    print("| AMDP | abstract states | abstract transitions | sweeps | seen states with a path to a goal | time |")
    print("|---|---|---|---|---|---|")
    for name, amdp, repeats in cases:
        seconds, iterations, reaching = timed(amdp, repeats)
        print(f"| {name} | {amdp.n_states:,} | {len(amdp.src):,} | {iterations} | {reaching:,} | "
              f"{seconds * 1e3:.2f} ms |")
    plain_ms = plain_sweeps(cases[0][1], GAMMA) * 1e3
    print(f"plain Python Gauss-Seidel sweeps from V = 0 on the 50x50 AMDP: {plain_ms:.0f} ms")


if __name__ == "__main__":
    main()
