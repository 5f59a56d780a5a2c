"""Experience replay for frame stacks that stores every frame once, as uint8 (the ground agent, §5.12.1).

A transition (o, a, r, o') of stacked observations shares 3 of its 4 frames with its neighbours and
o' with the next transition's o; storing stacks would keep each frame 8 times. Here the buffer keeps
one ring of single frames, each with the action, reward and termination of the step that produced it
and the index of its episode's first frame, and rebuilds o and o' when sampling: o' = the frames
k−3…k, o = k−4…k−1, the episode's first frame repeated before it starts (gymnasium's
``FrameStackObservation`` padding). 100 000 grey 96×96 frames take 100 000 × 9 216 B ≈ 0.92 GB.
"""

from __future__ import annotations

import numpy as np

from abshape_cli.agents.replay import Batch

_ARRAYS = ("frames", "action", "reward", "terminated", "first")


class FrameReplay:
    def __init__(self, capacity: int, frame_shape: tuple[int, ...], rng: np.random.Generator, stack: int = 4):
        self.capacity, self.rng, self.stack = capacity, rng, stack
        self.frames = np.zeros((capacity, *frame_shape), dtype=np.uint8)
        self.action = np.zeros(capacity, dtype=np.int64)
        self.reward = np.zeros(capacity, dtype=np.float32)
        self.terminated = np.zeros(capacity, dtype=np.float32)
        self.first = np.zeros(capacity, dtype=np.int64)
        """Absolute index of the first frame of each slot's episode."""
        self.total = 0  # frames ever added
        self._episode_first = 0

    @property
    def nbytes(self) -> int:
        return sum(getattr(self, key).nbytes for key in _ARRAYS)

    def state(self) -> dict:
        """The stored frames and the ring's position, for a checkpoint (the generator is saved apart)."""
        n = min(self.total, self.capacity)
        return {"total": self.total, "episode_first": self._episode_first,
                **{key: getattr(self, key)[:n] for key in _ARRAYS}}

    def load_state(self, state: dict) -> None:
        self.total, self._episode_first = state["total"], state["episode_first"]
        n = min(self.total, self.capacity)
        for key in _ARRAYS:
            getattr(self, key)[:n] = state[key]

    def start_episode(self, obs: np.ndarray) -> None:
        """Keep the newest frame of the reset observation (a stack)."""
        self._episode_first = self.total
        self._put(obs[-1], 0, 0.0, False)

    def add(self, obs, action: int, reward: float, next_obs: np.ndarray, terminated: bool) -> None:
        """Keep the newest frame of o' (``obs`` is already stored: its frames are the previous ones)."""
        self._put(next_obs[-1], action, reward, terminated)

    def _put(self, frame, action: int, reward: float, terminated: bool) -> None:
        i = self.total % self.capacity
        self.frames[i], self.action[i], self.reward[i], self.terminated[i] = frame, action, reward, terminated
        self.first[i] = self._episode_first
        self.total += 1

    def _stacks(self, newest: np.ndarray) -> np.ndarray:
        first = self.first[newest % self.capacity]
        idx = np.maximum(newest[:, None] - np.arange(self.stack - 1, -1, -1), first[:, None])
        return self.frames[idx % self.capacity]

    def sample(self, batch_size: int) -> Batch:
        """Uniform over stored transitions whose frames are all still in the ring."""
        low = max(self.total - self.capacity + self.stack, 0)
        if self.total - low < 2:
            raise ValueError("Expect at least one stored transition before sampling")
        keys = np.empty(0, dtype=np.int64)
        while len(keys) < batch_size:
            k = self.rng.integers(low, self.total, size=2 * batch_size)
            keys = np.concatenate([keys, k[k > self.first[k % self.capacity]]])  # not an episode's first frame
        k = keys[:batch_size]
        slots = k % self.capacity
        return Batch(self._stacks(k - 1), self.action[slots], self.reward[slots], self._stacks(k),
                     self.terminated[slots])
