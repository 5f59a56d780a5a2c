"""The exploration phase's steps/s as a fraction of the raw environment step rate (target: >= 70 %).

Raw rate: `gym.make("MountainCar-v0")` (with RecordEpisodeStatistics, as abshape builds it) stepped with
random actions and reset at episode ends, nothing else. Exploration rate: `explore()` with the preset
(50×50 abstract states, 5×5 exploration states, action repeat 64, ε = 0.1): every ground step is
partitioned and every abstract change recorded. Run: `python benchmarks/speed/exploration_speed.py` (`--quick`:
a few episodes, once, for CI).
"""

from __future__ import annotations

import argparse
import time

import _path  # noqa: F401  (benchmarks/ on sys.path, for quick and machine)
from abshape_cli.abstraction.exploration import explore
from abshape_cli.envs.make import make_env
from abshape_cli.pipeline.upstream import partitions
from abshape_cli.presets import preset
from env_speed import rate
from machine import describe
from quick import add_quick, pick


def exploration_rate(episodes: int, action_repeat: int) -> float:
    cfg = preset("MountainCar-v0").explore
    fine, coarse = partitions(cfg, cfg.low, cfg.high)
    t0 = time.perf_counter()
    result = explore(make_env(cfg.env), fine, coarse, episodes=episodes, epsilon=cfg.epsilon,
                     action_repeat=action_repeat, seed=0)
    return float(result.episode_length.sum()) / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=None, help="500 (--quick: 5)")
    parser.add_argument("--repeats", type=int, default=None, help="3 (--quick: 1)")
    add_quick(parser, "5 episodes, once")
    args = parser.parse_args()
    episodes = pick(args.episodes, args.quick, 5, 500)
    repeats = pick(args.repeats, args.quick, 1, 3)
    print(f"machine: {describe()}; best of {repeats}")
    if args.quick:
        print(f"quick mode: {episodes} episodes, timings are not comparable to the full run")
    raw = max(rate("MountainCar-v0", episodes * 200, make=make_env) for _ in range(repeats))
    print(f"raw MountainCar-v0: {raw:,.0f} steps/s")
    for repeat in (64, 16, 1):
        explored = max(exploration_rate(episodes, repeat) for _ in range(repeats))
        print(f"exploration, action repeat {repeat:2d}: {explored:,.0f} steps/s = {explored / raw:.0%} of raw")


if __name__ == "__main__":
    main()
