"""Continuous Puddle World (the Gaussian-puddle variant of gym-puddle; Degris, White & Sutton 2012),
re-implemented from the facts in docs/sources.md (Puddle World) with the thesis's settings (§4.6.2).

## Description
A point moves on the unit square from (0.2, 0.4) towards the top-right corner, through three Gaussian
"puddles" that cost reward to cross.

## Action Space
``Discrete(5)``: 0 = −x, 1 = +x, 2 = −y, 3 = +y (each by 0.05), 4 = stay.

## Observation Space
| index | observation | min | max |
|---|---|---|---|
| 0 | x | 0 | 1 |
| 1 | y | 0 | 1 |

## Transition
pos ← clip(pos + Δ(action) + U(−0.025, 0.025)², 0, 1), the noise drawn per axis every step.

## Rewards
At the new position, every step including the last: r = −1 − 2·Σ_i N(x; μx_i, σx_i)·N(y; μy_i, σy_i),
N the 1-D normal density; puddles (μx, μy; σx, σy): (0.3, 0.6; 0.10, 0.03), (0.4, 0.5; 0.03, 0.10),
(0.8, 0.9; 0.03, 0.10). About −1 away from the puddles, −107 at a puddle's centre.

## Starting State
(0.2, 0.4), fixed (gym-puddle's default).

## Episode End
Terminated when |x − 1| + |y − 1| < 0.1 (L1, as gym-puddle). Truncated by ``TimeLimit`` at 250 steps
in the registered ``abshape/PuddleWorld-v0`` (thesis §4.6.2).
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

PUDDLES = ((0.3, 0.6, 0.10, 0.03), (0.4, 0.5, 0.03, 0.10), (0.8, 0.9, 0.03, 0.10))
THRUST = 0.05
NOISE = 0.025
START = (0.2, 0.4)
GOAL_THRESHOLD = 0.1
_MOVES = ((-THRUST, 0.0), (THRUST, 0.0), (0.0, -THRUST), (0.0, THRUST), (0.0, 0.0))


def puddle_reward(x: float, y: float) -> float:
    """−1 − 2·Σ N(x; μx, σx)·N(y; μy, σy): plain math, it runs every step."""
    cost = 0.0
    for mx, my, sx, sy in PUDDLES:
        cost += math.exp(-((x - mx) ** 2) / (2 * sx * sx) - ((y - my) ** 2) / (2 * sy * sy)) / (2 * math.pi * sx * sy)
    return -1.0 - 2.0 * cost


class PuddleWorldEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, render_mode: str | None = None):
        self.observation_space = gym.spaces.Box(0.0, 1.0, shape=(2,), dtype=np.float32)
        self.action_space = gym.spaces.Discrete(5)
        self.render_mode = render_mode
        self.x, self.y = START

    def _obs(self) -> np.ndarray:
        return np.array([self.x, self.y], dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.x, self.y = START
        return self._obs(), {}

    def step(self, action):
        dx, dy = _MOVES[int(action)]
        nx, ny = self.np_random.uniform(-NOISE, NOISE, size=2).tolist()
        self.x = min(max(self.x + dx + nx, 0.0), 1.0)
        self.y = min(max(self.y + dy + ny, 0.0), 1.0)
        terminated = abs(self.x - 1.0) + abs(self.y - 1.0) < GOAL_THRESHOLD
        return self._obs(), puddle_reward(self.x, self.y), terminated, False, {}

    def render(self):
        """An RGB picture: puddle cost in blue, the goal corner green, the agent red (200×200)."""
        if self.render_mode != "rgb_array":
            return None
        side = 200
        u = (np.arange(side) + 0.5) / side
        xx, yy = np.meshgrid(u, u[::-1])
        cost = -1.0 - np.vectorize(puddle_reward)(xx, yy)
        image = np.full((side, side, 3), 255, dtype=np.uint8)
        shade = np.clip(cost / 100.0, 0, 1)
        image[..., 0] = image[..., 1] = (255 * (1 - shade)).astype(np.uint8)
        image[(np.abs(xx - 1) + np.abs(yy - 1)) < GOAL_THRESHOLD] = (60, 180, 60)
        col, row = int(self.x * (side - 1)), int((1 - self.y) * (side - 1))
        image[max(row - 3, 0):row + 4, max(col - 3, 0):col + 4] = (220, 30, 30)
        return image
