"""Training steps/s of abshape's DQN against stable-baselines3's DQN at identical hyper-parameters.

Both learn MountainCar-v0 for the same number of environment steps with the same network (2x64),
learning rate, batch, replay size, warm-up, one gradient step per environment step, soft target
updates with the same τ after every step, Huber loss, no gradient clipping (SB3's clip set to infinity)
and one torch thread. Each is warmed up first, so one-time imports stay out of the timing.
Run: `make benchmarks` (installs SB3) or `python benchmarks/speed/dqn_speed.py`.
`--quick` (CI): 600 steps once, updates from step 200, and SB3 skipped when it is not installed.
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import time

import gymnasium as gym
import torch

import _path  # noqa: F401  (benchmarks/ on sys.path, for quick and machine)
from abshape_cli.agents.dqn import DQNConfig, train_dqn
from machine import describe
from quick import add_quick, pick


def ours(steps: int, cfg: DQNConfig, seed: int) -> float:
    env = gym.wrappers.RecordEpisodeStatistics(gym.make("MountainCar-v0"))
    cfg = DQNConfig(**{**cfg.__dict__, "episodes": steps // 200})  # MountainCar-v0 episodes last 200 steps
    t0 = time.perf_counter()
    result = train_dqn(env, cfg, seed=seed)
    return float(result.episodes.length.sum()) / (time.perf_counter() - t0)


def sb3(steps: int, cfg: DQNConfig, seed: int) -> float:
    from stable_baselines3 import DQN

    model = DQN(
        "MlpPolicy", gym.make("MountainCar-v0"), learning_rate=cfg.learning_rate, buffer_size=cfg.buffer_size,
        learning_starts=cfg.learning_starts, batch_size=cfg.batch_size, tau=cfg.tau, gamma=cfg.gamma,
        train_freq=cfg.train_frequency, gradient_steps=1, target_update_interval=1,
        exploration_initial_eps=cfg.epsilon_start, exploration_final_eps=cfg.epsilon_end,
        exploration_fraction=1.0, max_grad_norm=math.inf, policy_kwargs={"net_arch": list(cfg.hidden)},
        seed=seed, device="cpu", verbose=0,
    )
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps)
    return steps / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=None, help="20 000 (--quick: 600)")
    parser.add_argument("--repeats", type=int, default=None, help="2 (--quick: 1)")
    add_quick(parser, "600 steps once, updates from step 200, SB3 skipped if not installed")
    args = parser.parse_args()
    steps = pick(args.steps, args.quick, 600, 20_000)
    repeats = pick(args.repeats, args.quick, 1, 2)
    torch.set_num_threads(1)
    # quick: start updating after 200 steps instead of 1 000, so the few steps still exercise the updates
    cfg = DQNConfig(learning_starts=200) if args.quick else DQNConfig()
    with_sb3 = not args.quick or importlib.util.find_spec("stable_baselines3") is not None
    print(f"machine: {describe()}, torch {torch.__version__}, "
          f"{steps} steps, best of {repeats}")
    if args.quick:
        print("quick mode: timings are not comparable to the full run")
    ours(400, cfg, 0)  # warm-up: one-time imports and first calls stay out of the timing
    if with_sb3:
        sb3(400, cfg, 0)
    ours_rate = max(ours(steps, cfg, seed) for seed in range(repeats))
    print(f"abshape DQN: {ours_rate:8.0f} steps/s")
    if not with_sb3:
        print("SB3 DQN:     skipped (stable_baselines3 is not installed; `make benchmarks` installs it)")
        return
    sb3_rate = max(sb3(steps, cfg, seed) for seed in range(repeats))
    print(f"SB3 DQN:     {sb3_rate:8.0f} steps/s")
    print(f"speed-up:    {ours_rate / sb3_rate:8.2f}x")


if __name__ == "__main__":
    main()
