"""Chapter 3's speed numbers: Q(λ) steps/s, value-iteration time per tiling size, and the wall time of a
10 000-episode run on Standard (the thesis's Fig 3.4 run length).

- steps/s: Q(λ) through the full Gymnasium wrapper stack (gym.make's checkers, RecordEpisodeStatistics,
  and the shaping wrapper when shaped), best of 3 runs of 300 episodes;
- value iteration: the domain-knowledge AMDP of every tiling 3…10 and of the rooms, median of 20 solves;
- one 10 000-episode run, unshaped and shaped by 5×5 tiles at ω = 1 and 20.
Run on a quiet machine: `python benchmarks/qlambda_speed.py` (`--long` adds the 10 000-episode runs).
"""

from __future__ import annotations

import argparse
import statistics
import time

from machine import describe

from abshape_cli.envs import make_env
from abshape_cli.envs.flag_collection import env_id, load_layout
from abshape_cli.abstraction.knowledge_amdp import knowledge_amdp, room_partition, tile_partition
from abshape_cli.agents.qlambda import QLambdaConfig, train_qlambda
from abshape_cli.shaping.wrapper import AMDPPotential, PotentialShaping
from abshape_cli.abstraction.value_iteration import value_iteration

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
    args = parser.parse_args()
    print(describe())
    layout = load_layout("Standard")
    print("\n| Q(λ) on Standard | steps/s (best of 3 × 300 episodes) |\n|---|---|")
    for name, make in (("unshaped", lambda: make_env(ENV, layout=layout.text)),
                       ("5×5 tiles, ω = 1", lambda: shaped_env(tile_partition(layout, 5), 1.0))):
        rates = [steps / seconds for seconds, steps in (run(make(), 300) for _ in range(3))]
        print(f"| {name} | {max(rates):,.0f} |", flush=True)
    print("\n| abstraction | abstract states | abstract actions | value iteration (ms, median of 20) |\n|---|---|---|---|")
    for name, partition in [(f"{k}×{k} tiles", tile_partition(layout, k)) for k in range(3, 11)] + [
            ("rooms", room_partition(layout))]:
        amdp = knowledge_amdp(layout, partition)
        times = []
        for _ in range(20):
            t0 = time.perf_counter()
            value_iteration(amdp, 0.99)
            times.append(time.perf_counter() - t0)
        print(f"| {name} | {amdp.n_states} | {len(amdp.src)} | {1e3 * statistics.median(times):.2f} |", flush=True)
    if args.long:
        print("\n| 10 000 episodes on Standard | wall time (s) | env steps |\n|---|---|---|")
        for name, make in (("unshaped", lambda: make_env(ENV, layout=layout.text)),
                           ("5×5 tiles, ω = 1", lambda: shaped_env(tile_partition(layout, 5), 1.0)),
                           ("5×5 tiles, ω = 20", lambda: shaped_env(tile_partition(layout, 5), 20.0))):
            seconds, steps = run(make(), 10_000)
            print(f"| {name} | {seconds:.1f} | {steps:,} |", flush=True)


if __name__ == "__main__":
    main()
