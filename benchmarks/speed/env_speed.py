"""Environment step rates: our Puddle World and Catcher beside Gymnasium's MountainCar-v0.

Each environment as `gym.make` builds it (with its TimeLimit and checker wrappers), random actions,
reset at episode ends; best of 3 runs of 100 000 steps. Run: `python benchmarks/speed/env_speed.py` (`--quick`:
one run of 2 000 steps per environment, for CI).
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import _path  # noqa: F401  (benchmarks/ on sys.path, for quick and machine)
import abshape_cli  # noqa: F401  (registers abshape/…)
from machine import describe
from quick import add_quick


def rate(env_id: str, steps: int = 100_000, make=gym.make) -> float:
    """Steps/s of ``make(env_id)`` under random actions."""
    env = make(env_id)
    env.reset(seed=0)
    actions = np.random.default_rng(0).integers(env.action_space.n, size=steps).tolist()
    t0 = time.perf_counter()
    for a in actions:
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - t0)


def step_budget(quick: bool, quick_steps: int, full_steps: int) -> tuple[int, int]:
    """(steps, repeats) of a step-rate run: one short run in quick mode, best of 3 otherwise; prints the
    machine, and in quick mode that its timings are not the full run's."""
    steps, repeats = (quick_steps, 1) if quick else (full_steps, 3)
    print(f"machine: {describe()}")
    if quick:
        print(f"quick mode: best of {repeats} x {steps:,} steps, timings are not comparable to the full run")
    return steps, repeats


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_quick(parser, "one run of 2 000 steps per environment")
    steps, repeats = step_budget(parser.parse_args().quick, 2_000, 100_000)
    print("| environment | steps/s |")
    print("|---|---|")
    for env_id in ("MountainCar-v0", "abshape/PuddleWorld-v0", "abshape/Catcher-v0"):
        print(f"| {env_id} | {max(rate(env_id, steps) for _ in range(repeats)):,.0f} |")


if __name__ == "__main__":
    main()
