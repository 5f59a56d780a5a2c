"""Uniform experience replay in preallocated numpy arrays (Mnih et al. 2015).

``terminated`` is stored as the bootstrap mask; a time-limit truncation is *not* terminal, so its
transition bootstraps from the true final observation like any other (docs/sources.md: time-limit truncation).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np


class Batch(NamedTuple):
    obs: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray


SampledShaping = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
"""A term added to the reward of each transition sampled from a replay, from its ``(obs, next_obs,
terminated)``: a shaping under the potential of the moment (``PotentialShaping.sampled_shaping``)."""


def shaped_batch(batch: Batch, shaping: SampledShaping | None) -> Batch:
    """``batch`` with ``shaping``'s term added to its rewards (float32, as the replay stores them); as it is
    without one."""
    if shaping is None:
        return batch
    term = shaping(batch.obs, batch.next_obs, batch.terminated)
    return batch._replace(reward=(batch.reward + term).astype(np.float32))


class ReplayBuffer:
    def __init__(self, capacity: int, obs_shape: tuple[int, ...], rng: np.random.Generator):
        self.capacity, self.rng = capacity, rng
        self.obs = np.zeros((capacity, *obs_shape), dtype=np.float32)
        self.next_obs = np.zeros((capacity, *obs_shape), dtype=np.float32)
        self.action = np.zeros(capacity, dtype=np.int64)
        self.reward = np.zeros(capacity, dtype=np.float32)
        self.terminated = np.zeros(capacity, dtype=np.float32)
        self.size = self.position = 0

    def start_episode(self, obs) -> None:
        """Nothing to do: each transition stores both its observations (see ``FrameReplay``)."""

    def add(self, obs, action: int, reward: float, next_obs, terminated: bool) -> None:
        i = self.position
        self.obs[i], self.action[i], self.reward[i] = obs, action, reward
        self.next_obs[i], self.terminated[i] = next_obs, terminated
        self.position = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def state(self) -> dict:
        """The stored transitions and the ring's position, for a checkpoint (the generator is saved apart)."""
        return {"size": self.size, "position": self.position,
                **{key: getattr(self, key)[:self.size] for key in Batch._fields}}

    def load_state(self, state: dict) -> None:
        self.size, self.position = state["size"], state["position"]
        for key in Batch._fields:
            getattr(self, key)[:self.size] = state[key]

    def sample(self, batch_size: int) -> Batch:
        idx = self.rng.integers(self.size, size=batch_size)
        return Batch(self.obs[idx], self.action[idx], self.reward[idx], self.next_obs[idx], self.terminated[idx])
