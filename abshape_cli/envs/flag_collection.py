"""Flag Collection gridworlds (thesis §3.1): walk from S to G, picking up flags on the way.

State (x, y, flag bits): x the column, y the row from the top, one bit per flag (flags numbered in
reading order). Four moves (0 up, 1 right, 2 down, 3 left); walls and the map's edge block (no
wrap-around). Every step costs −1; stepping onto a flag picks it up; reaching G ends the episode with
a reward of 1000 × flags held (instead of the −1). Episodes end at the goal, or are cut (truncated) after
:data:`~abshape_cli.envs.layout.MAX_EPISODE_STEPS` steps: the registered ids carry that limit as Gymnasium's
``max_episode_steps`` (a ``TimeLimit`` wrapper; ``gym.make(id, max_episode_steps=N)`` sets another).

Maps and their format: :mod:`abshape_cli.envs.layout`.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from abshape_cli.envs.layout import GOAL_REWARD_PER_FLAG, STEP_REWARD, Layout, load_layout


class FlagCollectionEnv(gym.Env):
    """Flag Collection (thesis §3.1) on a :class:`Layout`.

    Example:
        >>> env = FlagCollectionEnv("Standard")
        >>> obs, _ = env.reset(seed=0)
        >>> obs.tolist()                       # (x, y, flag bits): at S, no flags
        [1, 1, 0, 0, 0]
        >>> obs, reward, terminated, truncated, _ = env.step(0)   # up: the wall blocks
        >>> obs.tolist(), reward, terminated
        ([1, 1, 0, 0, 0], -1.0, False)
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, layout: str | Layout = "Standard", render_mode: str | None = None):
        self.layout = layout if isinstance(layout, Layout) else load_layout(layout)
        lay = self.layout
        self.n_flags = len(lay.flags)
        self.observation_space = gym.spaces.MultiDiscrete([lay.width, lay.height] + [2] * self.n_flags)
        self.action_space = gym.spaces.Discrete(4)
        self.render_mode = render_mode
        self._neighbours = lay.neighbours
        self._flag_bit = {y * lay.width + x: 1 << i for i, (x, y) in enumerate(lay.flags)}
        self._goal = lay.goal[1] * lay.width + lay.goal[0]
        self._start = lay.start[1] * lay.width + lay.start[0]
        self._cell, self._flags = self._start, 0

    def _obs(self) -> np.ndarray:
        y, x = divmod(self._cell, self.layout.width)
        return np.array([x, y] + [(self._flags >> i) & 1 for i in range(self.n_flags)], dtype=np.int64)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)  # the dynamics are deterministic; the seed is for the spaces
        self._cell, self._flags = self._start, 0
        return self._obs(), {}

    def step(self, action):
        self._cell = cell = self._neighbours[self._cell][int(action)]
        self._flags |= self._flag_bit.get(cell, 0)
        if cell == self._goal:
            return self._obs(), GOAL_REWARD_PER_FLAG * self._flags.bit_count(), True, False, {}
        return self._obs(), STEP_REWARD, False, False, {}

    def render(self):
        """An RGB picture, 8 px per cell: walls dark, S red, G green, flags yellow (grey once taken), agent blue."""
        lay = self.layout
        colours = np.full((lay.height, lay.width, 3), 235, dtype=np.uint8)
        colours[lay.walls] = (40, 40, 40)
        colours[lay.start[1], lay.start[0]] = (220, 50, 50)
        colours[lay.goal[1], lay.goal[0]] = (40, 170, 60)
        for i, (x, y) in enumerate(lay.flags):
            colours[y, x] = (160, 160, 160) if (self._flags >> i) & 1 else (240, 200, 30)
        y, x = divmod(self._cell, lay.width)
        colours[y, x] = (40, 90, 220)
        return np.repeat(np.repeat(colours, 8, axis=0), 8, axis=1)
