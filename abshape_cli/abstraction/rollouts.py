"""Random rollouts that favour acceleration, from random start tiles: the VAE's data (thesis §5.10).

The policy is the one World Models implementations use to collect CarRacing frames (docs/sources.md,
"favours acceleration"), on our 20 discrete actions: full gas straight for the first 7 agent steps
(≈ 20 frames) to get the car moving, then every 7 agent steps a new action drawn as 10 % coast, 40 %
gas (half or full), 20 % steer left, 20 % right, 10 % brake. Each episode starts on a random track
tile. Every agent step's frame is kept, as the VAE's 64×64×3 uint8 input, with the action taken on it
(World Models' MDN-RNN learns p(z' | z, a, h) from these pairs).
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable
from typing import NamedTuple

import gymnasium as gym
import numpy as np

from abshape_cli.config import RolloutConfig
from abshape_cli.envs.car_racing import PEDALS, STEER, vae_frame


def action_index(steer: float, pedals: tuple[float, float]) -> int:
    return STEER.index(steer) * len(PEDALS) + PEDALS.index(pedals)


COAST, HALF, FULL, BRAKE = PEDALS
PUSH = action_index(0.0, FULL)
CHOICES = ([action_index(0.0, COAST)] * 2 + [action_index(0.0, HALF)] * 4 + [action_index(0.0, FULL)] * 4
           + [action_index(-1.0, COAST), action_index(-0.5, COAST)] * 2
           + [action_index(1.0, COAST), action_index(0.5, COAST)] * 2 + [action_index(0.0, BRAKE)] * 2)
"""20 equally likely entries: 10 % coast, 40 % gas, 20 % left, 20 % right, 10 % brake."""




class Rollouts(NamedTuple):
    frames: np.ndarray
    """(n, 64, 64, 3) uint8."""
    episode: np.ndarray
    """The rollout each frame came from."""
    action: np.ndarray
    """The action (0..19) taken on each frame: frame t+1 of a rollout followed action t."""
    episode_return: np.ndarray
    episode_length: np.ndarray
    episode_time: np.ndarray


def collect(env: gym.Env, cfg: RolloutConfig, *, seed: int,
            on_episode: Callable[[int], None] | None = None) -> Rollouts:
    """Run ``cfg.episodes`` rollouts of the acceleration-favouring random policy on ``env``."""
    rng = random.Random(seed)
    frames, actions, owner, returns, lengths, times = [], [], [], [], [], []
    t0 = time.perf_counter()
    for episode in range(cfg.episodes):
        obs, _ = env.reset(seed=seed + episode, options={"start_tile": rng.randrange(1 << 30)})
        total, steps, action = 0.0, 0, PUSH
        for step in range(cfg.steps):
            if step >= cfg.refresh and step % cfg.refresh == 0:
                action = rng.choice(CHOICES)
            frames.append(obs)
            actions.append(action)
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            steps += 1
            if terminated or truncated:
                break
        owner += [episode] * steps
        returns.append(total)
        lengths.append(steps)
        times.append(time.perf_counter() - t0)
        if on_episode:
            on_episode(episode + 1)
    return Rollouts(frames=vae_frame(np.stack(frames)), episode=np.array(owner),
                    action=np.array(actions, dtype=np.uint8), episode_return=np.array(returns),
                    episode_length=np.array(lengths), episode_time=np.array(times))
