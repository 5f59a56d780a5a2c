"""What potential-based shaping costs per environment step: a task raw, shaped with UPSA's piecewise Φ, and
shaped with the interpolated Φ (``shaping.interpolate``), through the public ``abshape.shaped`` wrapper.

Each task's potential is UPSA's over the partition the automatic rules give it (⌊2500^(1/d)⌋ bins per
dimension: 7⁴ on CartPole, 3⁶ on Acrobot, 2⁸ on LunarLander, whose interpolation reads 16, 64 and 256
surrounding centres), its values random (the cost does not depend on them), no revision. Random actions,
reset at episode ends; best of 3 runs of 20 000 steps. Run: `python benchmarks/speed/shaping_speed.py`
(`--quick`: one run of 500 steps per task, for CI).
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np

import _path  # noqa: F401  (benchmarks/ on sys.path, for quick and machine)
import abshape_cli  # noqa: F401  (registers abshape/…)
from abshape_cli.abstraction.amdp import AMDP
from abshape_cli.abstraction.partition import UniformPartition, auto_bins
from abshape_cli.api import shaped
from abshape_cli.presets import AUTO_ABSTRACT_STATES
from abshape_cli.shaping.amdp_potential import AMDPPotential
from env_speed import rate, step_budget
from quick import add_quick

TASKS = ("CartPole-v1", "Acrobot-v1", "LunarLander-v3")


def potential(env: gym.Env, interpolate: bool) -> AMDPPotential:
    """UPSA's Φ over the automatic partition of ``env``'s box (infinite bounds cut at ±5), random values."""
    space = env.observation_space
    low, high = np.clip(space.low, -5, 5).tolist(), np.clip(space.high, -5, 5).tolist()
    partition = UniformPartition(low, high, auto_bins(len(low), AUTO_ABSTRACT_STATES),
                                 tuple(f"x{i}" for i in range(len(low))))
    n = partition.n_states
    empty = np.zeros(0, dtype=np.int64)
    amdp = AMDP(n, empty, empty, np.zeros(0), np.zeros(n, dtype=bool), np.ones(n, dtype=bool))
    values = np.random.default_rng(0).normal(size=n)
    return AMDPPotential(partition, amdp, values, gamma=0.99, reward_mode="mean-return", unseen="worst",
                         tol=1e-6, revise=False, interpolate=interpolate)


def make(shaping: str):
    """``gym.make`` of a task raw (``shaping`` none) or shaped with a piecewise or interpolated potential."""
    def made(env_id: str) -> gym.Env:
        env = gym.make(env_id)
        return env if shaping == "none" else shaped(env, potential(env, shaping == "interpolated"), gamma=0.99)
    return made


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_quick(parser, "one run of 500 steps per task")
    steps, repeats = step_budget(parser.parse_args().quick, 500, 20_000)
    print("| task | raw steps/s | piecewise Φ steps/s | interpolated Φ steps/s | µs per step added, piecewise "
          "| µs per step added, interpolated |")
    print("|---|---|---|---|---|---|")
    for env_id in TASKS:
        raw, piecewise, interpolated = (max(rate(env_id, steps, make(shaping)) for _ in range(repeats))
                                        for shaping in ("none", "piecewise", "interpolated"))
        print(f"| {env_id} | {raw:,.0f} | {piecewise:,.0f} | {interpolated:,.0f} "
              f"| {1e6 / piecewise - 1e6 / raw:.1f} | {1e6 / interpolated - 1e6 / raw:.1f} |")


if __name__ == "__main__":
    main()
