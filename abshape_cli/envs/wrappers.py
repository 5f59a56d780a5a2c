"""Wrappers that compose with any Gymnasium environment."""

from __future__ import annotations

import gymnasium as gym


class ActionRepeat(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Repeat each action ``repeat`` times (stopping early at the episode's end) and sum the rewards.

    Example:
        >>> env = ActionRepeat(gym.make("MountainCar-v0"), repeat=4)
        >>> _ = env.reset(seed=0)
        >>> env.step(1)[1]
        -4.0

    Change logs:
        v0.1.0 - first version.
    """

    def __init__(self, env: gym.Env, repeat: int):
        if repeat < 1:
            raise ValueError(f"Expect repeat >= 1, actually: {repeat}")
        gym.utils.RecordConstructorArgs.__init__(self, repeat=repeat)
        gym.Wrapper.__init__(self, env)
        self.repeat = repeat

    def step(self, action):
        total = 0.0
        for _ in range(self.repeat):
            obs, reward, terminated, truncated, info = self.env.step(action)
            total += reward
            if terminated or truncated:
                break
        return obs, total, terminated, truncated, info
