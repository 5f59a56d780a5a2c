"""Aggregate training steps/s of the seed-batched DQN against single-seed runs one after another.

All learners train on MountainCar-v0 at the same settings (2x64 MLP, batch 64, lr 1e-3, γ 0.995, τ 0.01,
1 000 warm-up steps, one update per step, 20 000 steps per seed) on one torch thread: abshape's
``train_dqn`` for each seed in turn, ``train_dqn_batched`` with 10 and 30 seeds in one process, and
stable-baselines3's DQN as ``dqn_speed.py`` configures it (same network and hyper-parameters, no gradient
clip), also one seed after another. The rate counts every environment step of every seed, updates
included. Each learner is warmed up first, so one-time imports stay out of the timing.
Run: ``python benchmarks/speed/batched_dqn_speed.py``; ``--quick`` (a few seconds): 400 steps per seed,
updates from step 200, 3 single seeds, SB3 skipped when it is not installed.
"""

from __future__ import annotations

import argparse
import importlib.util
import time

import gymnasium as gym
import torch

import _path  # noqa: F401  (benchmarks/ on sys.path, for quick and machine)
from abshape_cli.agents.batched_dqn import train_dqn_batched
from abshape_cli.agents.dqn import train_dqn
from abshape_cli.config import DQNConfig
from machine import describe
from quick import add_quick, pick

STEPS_PER_EPISODE = 200  # MountainCar-v0 truncates at 200 steps; an unsolved episode lasts exactly that


def env() -> gym.Env:
    return gym.wrappers.RecordEpisodeStatistics(gym.make("MountainCar-v0"))


def single(cfg: DQNConfig, seeds: list[int]) -> float:
    """Aggregate steps/s of ``train_dqn`` for each seed in turn."""
    t0, steps = time.perf_counter(), 0.0
    for seed in seeds:
        steps += float(train_dqn(env(), cfg, seed=seed).episodes.length.sum())
    return steps / (time.perf_counter() - t0)


def batched(cfg: DQNConfig, seeds: list[int]) -> float:
    """Aggregate steps/s of ``train_dqn_batched`` over all ``seeds`` at once."""
    envs = [env() for _ in seeds]
    t0 = time.perf_counter()
    results = train_dqn_batched(envs, cfg, seeds=seeds)
    return sum(float(r.episodes.length.sum()) for r in results) / (time.perf_counter() - t0)


def sb3(cfg: DQNConfig, seeds: list[int], steps: int) -> float:
    """Aggregate steps/s of SB3's DQN (configured as in dqn_speed.py) for each seed in turn."""
    from dqn_speed import sb3 as sb3_rate

    seconds = sum(steps / sb3_rate(steps, cfg, seed) for seed in seeds)
    return steps * len(seeds) / seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=None, help="steps per seed: 20 000 (--quick: 400)")
    parser.add_argument("--single-seeds", type=int, default=None, help="single-seed runs: 10 (--quick: 3)")
    parser.add_argument("--batched-seeds", type=int, nargs="+", default=[10, 30], help="batch sizes: 10 30")
    parser.add_argument("--sb3-seeds", type=int, default=None, help="SB3 runs: 2 (--quick: 1)")
    add_quick(parser, "400 steps per seed, updates from step 200, 3 single seeds, SB3 skipped if not installed")
    args = parser.parse_args()
    quick = args.quick
    steps = pick(args.steps, quick, 400, 20_000)
    n_single = pick(args.single_seeds, quick, 3, 10)
    n_sb3 = pick(args.sb3_seeds, quick, 1, 2)
    torch.set_num_threads(1)
    base = DQNConfig(learning_starts=200) if quick else DQNConfig()
    cfg = DQNConfig(**{**base.__dict__, "episodes": max(steps // STEPS_PER_EPISODE, 1)})
    with_sb3 = n_sb3 > 0 and importlib.util.find_spec("stable_baselines3") is not None
    print(f"machine: {describe()}, torch {torch.__version__}, one torch thread; MountainCar-v0, "
          f"{cfg.episodes} episodes (≤ {cfg.episodes * STEPS_PER_EPISODE} steps) per seed, "
          f"updates from step {cfg.learning_starts}")
    if quick:
        print("quick mode: timings are not comparable to the full run")
    warm = DQNConfig(**{**cfg.__dict__, "episodes": 2, "learning_starts": 200})
    single(warm, [0])  # warm-up: one-time imports and first calls stay out of the timing
    batched(warm, [0, 1])
    if with_sb3:
        sb3(cfg, [0], 400)

    rows = [("abshape train_dqn, one seed after another", n_single, single(cfg, list(range(n_single))))]
    for n in args.batched_seeds:
        rows.append(("abshape train_dqn_batched", n, batched(cfg, list(range(n)))))
    sb3_rate = sb3(cfg, list(range(n_sb3)), cfg.episodes * STEPS_PER_EPISODE) if with_sb3 else None
    if sb3_rate is not None:
        rows.append(("SB3 DQN, one seed after another", n_sb3, sb3_rate))
    single_rate = rows[0][2]
    print()
    print("| learner | seeds | aggregate env steps/s | × single-seed | × SB3 |")
    print("|---|---:|---:|---:|---:|")
    for name, n, rate in rows:
        vs_sb3 = f"{rate / sb3_rate:.1f}×" if sb3_rate else "–"
        print(f"| {name} | {n} | {rate:,.0f} | {rate / single_rate:.1f}× | {vs_sb3} |")
    if not with_sb3:
        print("\nSB3 DQN: skipped (--sb3-seeds 0, or stable_baselines3 is not installed; `make benchmarks` "
              "installs it)")


if __name__ == "__main__":
    main()
