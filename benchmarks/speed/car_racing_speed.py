"""CarRacing steps/s: gymnasium's CarRacing-v3 against ours (abshape_cli.envs.car_racing.FastCarRacing).

Same seeded tracks and the same random continuous actions for both, frames included (each step draws
the 96×96 observation); best of 3 runs of 300 steps per track. Run on a quiet machine:
`python benchmarks/speed/car_racing_speed.py` (`--quick`, for CI: track 0 only, one run of 20 steps).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from gymnasium.envs.box2d.car_racing import CarRacing

import _path  # noqa: F401  (benchmarks/ on sys.path, for quick and machine)
from abshape_cli.envs.car_racing import FastCarRacing
from machine import describe
from quick import add_quick


def rate(make, seed: int, steps: int = 300, repeats: int = 3) -> float:
    rng = np.random.default_rng(seed)
    actions = [np.array([rng.uniform(-1, 1), rng.uniform(0.3, 1), 0.0]) for _ in range(steps)]
    best = 0.0
    for _ in range(repeats):
        env = make()
        env.reset(seed=seed)
        t0 = time.perf_counter()
        for action in actions:
            env.step(action)
        best = max(best, steps / (time.perf_counter() - t0))
        env.close()
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_quick(parser, "track 0 only, one run of 20 steps")
    args = parser.parse_args()
    seeds, steps, repeats = ((0,), 20, 1) if args.quick else ((0, 1, 2), 300, 3)
    print(describe())
    if args.quick:
        print(f"quick mode: best of {repeats} x {steps} steps, timings are not comparable to the full run")
    print("\n| track seed | gymnasium CarRacing-v3 (steps/s) | ours, render_scale ½ | ours, ¼ | speed-up (½) |")
    print("|---|---|---|---|---|")
    for seed in seeds:
        theirs = rate(CarRacing, seed, steps, repeats)
        half = rate(FastCarRacing, seed, steps, repeats)
        quarter = rate(lambda: FastCarRacing(render_scale=0.25), seed, steps, repeats)
        print(f"| {seed} | {theirs:.0f} | {half:.0f} | {quarter:.0f} | {half / theirs:.1f}× |", flush=True)


if __name__ == "__main__":
    main()
