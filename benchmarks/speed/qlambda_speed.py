"""Chapter 3's speed numbers: Q(λ) steps/s, value-iteration time per tiling size, and the wall time of a
10 000-episode run on Standard (the thesis's Fig 3.4 run length).

- steps/s: Q(λ) through the full Gymnasium wrapper stack (gym.make's checkers, RecordEpisodeStatistics,
  and the shaping wrapper when shaped), best of 3 runs of 300 episodes;
- value iteration: the domain-knowledge AMDP of every tiling 3…10 and of the rooms, median of 20 solves;
- one 10 000-episode run, unshaped and shaped by 5×5 tiles at ω = 1 and 20.
Run on a quiet machine: `python benchmarks/speed/qlambda_speed.py` (`--long` adds the 10 000-episode runs;
`--quick`, for CI: every part, the long runs included, at a few episodes and solves).
"""

from __future__ import annotations

import argparse
import statistics
import time

import _path  # noqa: F401  (benchmarks/ on sys.path, for quick and machine)
from abshape_cli.abstraction.knowledge_amdp import knowledge_amdp, room_partition, tile_partition
from abshape_cli.abstraction.value_iteration import value_iteration
from abshape_cli.agents.qlambda import QLambdaConfig, train_qlambda
from abshape_cli.envs import env_id
from abshape_cli.envs.layout import load_layout
from abshape_cli.envs.make import make_env
from abshape_cli.shaping import AMDPPotential, PotentialShaping
from machine import describe
from quick import add_quick

ENV = env_id("Standard")


def shaped_env(partition, omega: float):
    layout = load_layout("Standard")
    amdp = knowledge_amdp(layout, partition)
    values = value_iteration(amdp, 0.99).values
    potential = AMDPPotential(partition, amdp, values, gamma=0.99, reward_mode="step-penalty", unseen="worst",
                              tol=1e-6, revise=False)
    return PotentialShaping(make_env(ENV, layout=layout.text), potential, gamma=0.99, omega=omega)


def run(env, episodes: int) -> tuple[float, int]:
    t0 = time.perf_counter()
    result = train_qlambda(env, QLambdaConfig(episodes=episodes), seed=0)
    return time.perf_counter() - t0, int(result.length.sum())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--long", action="store_true", help="also time 10 000-episode runs")
    add_quick(parser, "1 × 10 episodes, 3 solves, and the long runs at 10 episodes")
    args = parser.parse_args()
    # (runs, episodes) of the steps/s table, value-iteration solves, episodes of the long runs
    repeats, episodes, solves, long_episodes = (1, 10, 3, 10) if args.quick else (3, 300, 20, 10_000)
    print(describe())
    if args.quick:
        print("quick mode: timings are not comparable to the full run")
    layout = load_layout("Standard")
    print(f"\n| Q(λ) on Standard | steps/s (best of {repeats} × {episodes} episodes) |\n|---|---|")
    for name, make in (("unshaped", lambda: make_env(ENV, layout=layout.text)),
                       ("5×5 tiles, ω = 1", lambda: shaped_env(tile_partition(layout, 5), 1.0))):
        rates = [steps / seconds for seconds, steps in (run(make(), episodes) for _ in range(repeats))]
        print(f"| {name} | {max(rates):,.0f} |", flush=True)
    print(f"\n| abstraction | abstract states | abstract actions | value iteration (ms, median of {solves}) |"
          "\n|---|---|---|---|")
    for name, partition in [(f"{k}×{k} tiles", tile_partition(layout, k)) for k in range(3, 11)] + [
            ("rooms", room_partition(layout))]:
        amdp = knowledge_amdp(layout, partition)
        times = []
        for _ in range(solves):
            t0 = time.perf_counter()
            value_iteration(amdp, 0.99)
            times.append(time.perf_counter() - t0)
        print(f"| {name} | {amdp.n_states} | {len(amdp.src)} | {1e3 * statistics.median(times):.2f} |", flush=True)
    if args.long or args.quick:
        count = f"{long_episodes:,}".replace(",", " ")  # "10 000", as the full run has always printed it
        print(f"\n| {count} episodes on Standard | wall time (s) | env steps |\n|---|---|---|")
        for name, make in (("unshaped", lambda: make_env(ENV, layout=layout.text)),
                           ("5×5 tiles, ω = 1", lambda: shaped_env(tile_partition(layout, 5), 1.0)),
                           ("5×5 tiles, ω = 20", lambda: shaped_env(tile_partition(layout, 5), 20.0))):
            seconds, steps = run(make(), long_episodes)
            print(f"| {name} | {seconds:.1f} | {steps:,} |", flush=True)


if __name__ == "__main__":
    main()
