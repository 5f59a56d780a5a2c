"""Where each stored run's final greedy policy goes: a diagnostic for runs that stop improving.

For every finished DQN / MRL / UPSA run of an environment (the newest seed group of each label, as
`abshape plot` picks them), plays a few episodes with the final Q-network acting greedily (ε = 0) on the
unshaped environment and prints the mean return, the mean length and the mean last observation; and,
from the stored metrics, how many training episodes ended before the time limit (on Puddle World and
Mountain Car: reached the goal) and the first of them. A Puddle World run stuck at −250 that ends every
episode at a wall and never ended an episode early has settled on "stay away from the puddles" without
ever finding the goal.

Run: `python benchmarks/results/greedy_policies.py --store abshape-runs --env abshape/PuddleWorld-v0` (`--quick`, for
CI: first trains DQN, MRL and UPSA for 2 seeds × 2 episodes into a temporary store, then reads that).
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np

import _path  # noqa: F401  (benchmarks/ on sys.path, for quick and machine)
from abshape_cli.agents.dqn import greedy_action
from abshape_cli.envs.make import make_env
from abshape_cli.pipeline.artifacts import torch_artifact
from abshape_cli.pipeline.stages import train_stage
from abshape_cli.presets import preset
from abshape_cli.results import metrics_frame, run_label, select_runs
from abshape_cli.store import existing_store, open_store
from quick import add_quick, scratch, tiny_control

QUICK_METHODS = ("dqn", "mrl", "upsa")


def greedy_episodes(env_id: str, state: dict, episodes: int, seed: int) -> np.ndarray:
    """Rows of (return, length, *last observation), one per greedy episode. ``state``: the MLP's
    state_dict, whose values are W1, b1, W2, b2, … in the order :func:`greedy_action` wants."""
    env = make_env(env_id)
    weights = [value.numpy() for value in state.values()]
    rows = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        total, length, done = 0.0, 0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(greedy_action(weights, obs))
            total, length, done = total + reward, length + 1, terminated or truncated
        rows.append((total, length, *np.ravel(obs)))
    return np.array(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", default="abshape-runs")
    parser.add_argument("--env", default=None, help="required (--quick: abshape/PuddleWorld-v0)")
    parser.add_argument("--episodes", type=int, default=5)
    add_quick(parser)
    args = parser.parse_args()
    if args.env is None:
        if not args.quick:
            parser.error("the following arguments are required: --env")
        args.env = "abshape/PuddleWorld-v0"
    with scratch(args.quick) as tmp:
        if tmp is not None:
            args.store = str(tmp / "store")
            config = tiny_control(preset(args.env))
            for method in QUICK_METHODS:
                train_stage(open_store(args.store), method, config, [0, 1], allow_flat_potential=True)  # quick runs
        show(args)


def show(args: argparse.Namespace) -> None:
    store = existing_store(args.store)
    runs = sorted(select_runs(store, None, args.env), key=lambda r: (run_label(r["config"]), r["config"]["seed"]))
    limit = gym.spec(args.env).max_episode_steps
    print(f"| run | label | seed | greedy return | length | last observation (mean) | training episodes "
          f"shorter than {limit} steps | the first |")
    print("|---|---|---|---|---|---|---|---|")
    for run in runs:
        config = run["config"]
        state = torch_artifact(store, run["id"], "q_network.pt")
        rows = greedy_episodes(args.env, state, args.episodes, seed=10_000)
        last = ", ".join(f"{v:.2f}" for v in rows[:, 2:].mean(axis=0))
        early = np.flatnonzero(metrics_frame(store, run["id"])["length"].to_numpy() < limit)
        first = early[0] + 1 if len(early) else "—"
        print(f"| {run['id'][:8]} | {run_label(config)} | {config['seed']} | {rows[:, 0].mean():.1f} | "
              f"{rows[:, 1].mean():.0f} | ({last}) | {len(early)} | {first} |", flush=True)


if __name__ == "__main__":
    main()
