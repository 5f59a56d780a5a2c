"""Catcher, the PyGame Learning Environment game (Tasfi 2016), re-implemented in plain Python from the
facts in docs/sources.md (Catcher (PLE)), with the thesis's settings (§4.6.3). No pygame needed.

## Description
A paddle at the bottom of a 64×64 screen catches falling square fruit. Three misses end the game.

## Action Space
``Discrete(3)``: 0 = left, 1 = right, 2 = no-op (gym-ple's order).

## Observation Space (pixels, PLE's ``getGameState``)
| index | observation | min | max |
|---|---|---|---|
| 0 | paddle_x: paddle centre x (integer) | 0 | 51 |
| 1 | paddle_velocity (px per frame) | −12.1 | 12.1 |
| 2 | fruit_x: fruit centre x (integer) | 8 | 52 |
| 3 | fruit_y: fruit centre y (integer; negative above the screen) | −28 | 66 |

## Dynamics, per step (one frame at PLE's fixed 30 fps)
1. If the fruit's centre y ≥ 64: reward −1, a life lost, the fruit respawns.
2. If the paddle's and the fruit's rectangles overlap (strictly): reward +1, the fruit respawns.
3. Paddle: vel ← 0.9·(vel + dx), dx = ∓1.344 (0.021·W) for left/right, 0 for no-op; x ← x + vel, clamped
   to [0, 51] with vel ← 0 at a wall; x is then quantised to an integer.
4. Fruit: y ← y + 2.0267 (0.00095·H px/ms × 1000/30 ms), quantised to an integer.
5. If no lives are left: reward −5 (PLE's "loss" reward) and the episode terminates.

## Choices where PLE's sources leave it open (ours, documented)
- **Rounding.** Positions are quantised by truncation towards zero (``int()``), as pygame did before
  PR #3745 (2023), i.e. the PLE of 2017–2021 that the thesis used.
- **Loss reward.** PLE's default −5 on game over is kept: the thesis used PLE's defaults.
- **Collision geometry.** PLE assigns positions to ``rect.center``; collisions use those centred
  rectangles: paddle x in [cx − 6, cx + 7), y in [57, 60); fruit [fx − 2, fx + 2) on both axes.

## Starting State
Paddle centre x = int(25.5) = 25, at rest; 3 lives; a fruit at x ∈ {8, 12, …, 52}, y ∈ {−4, −8, …, −28}.

## Episode End
Terminated when the third fruit is missed; truncated by ``TimeLimit`` at 500 steps in the registered
``abshape/Catcher-v0`` (thesis §4.6.3).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

WIDTH = HEIGHT = 64
FRUIT_SIZE = round(0.06 * HEIGHT)  # 4
FALL_PER_FRAME = 0.00095 * HEIGHT * 1000 / 30  # 2.0267 px
PLAYER_SPEED = 0.021 * WIDTH  # 1.344
PADDLE_W, PADDLE_H = round(0.2 * WIDTH), round(0.04 * HEIGHT)  # 13, 3
PADDLE_Y = HEIGHT - PADDLE_H - 3  # centre y: 58
LIVES = 3
LOSS_REWARD = -5.0
X_MAX = WIDTH - PADDLE_W  # 51
_DX = (-PLAYER_SPEED, PLAYER_SPEED, 0.0)


class CatcherEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, render_mode: str | None = None):
        terminal_speed = 9 * PLAYER_SPEED
        self.observation_space = gym.spaces.Box(
            np.array([0, -terminal_speed, 2 * FRUIT_SIZE, -(HEIGHT // 2 - FRUIT_SIZE)], dtype=np.float32),
            np.array([X_MAX, terminal_speed, WIDTH - 2 * FRUIT_SIZE, HEIGHT + 2], dtype=np.float32))
        self.action_space = gym.spaces.Discrete(3)
        self.render_mode = render_mode
        self.x, self.vel, self.fx, self.fy, self.lives = 25, 0.0, 8, -4, LIVES

    def _respawn(self) -> None:
        self.fx = int(self.np_random.choice(np.arange(2 * FRUIT_SIZE, WIDTH - 2 * FRUIT_SIZE, FRUIT_SIZE)))
        self.fy = -int(self.np_random.choice(np.arange(FRUIT_SIZE, HEIGHT // 2, FRUIT_SIZE)))

    def _obs(self) -> np.ndarray:
        return np.array([self.x, self.vel, self.fx, self.fy], dtype=np.float32)

    def _caught(self) -> bool:
        half = FRUIT_SIZE // 2
        px0, py0 = self.x - PADDLE_W // 2, PADDLE_Y - PADDLE_H // 2
        return (px0 < self.fx + half and self.fx - half < px0 + PADDLE_W
                and py0 < self.fy + half and self.fy - half < py0 + PADDLE_H)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.x, self.vel, self.lives = int(WIDTH / 2 - PADDLE_W / 2), 0.0, LIVES
        self._respawn()
        return self._obs(), {}

    def step(self, action):
        reward = 0.0
        if self.fy >= HEIGHT:
            reward -= 1.0
            self.lives -= 1
            self._respawn()
        if self._caught():
            reward += 1.0
            self._respawn()
        self.vel = 0.9 * (self.vel + _DX[int(action)])
        x = self.x + self.vel
        if x <= 0:
            x, self.vel = 0.0, 0.0
        if x + PADDLE_W >= WIDTH:
            x, self.vel = float(X_MAX), 0.0
        self.x = int(x)
        self.fy = int(self.fy + FALL_PER_FRAME)
        terminated = self.lives <= 0
        if terminated:
            reward += LOSS_REWARD
        return self._obs(), reward, terminated, False, {"lives": self.lives}

    def render(self):
        """The 64×64 screen as RGB: the fruit red, the paddle white, on black."""
        if self.render_mode != "rgb_array":
            return None
        image = np.zeros((HEIGHT, WIDTH, 3), dtype=np.uint8)
        half = FRUIT_SIZE // 2
        image[max(self.fy - half, 0):max(self.fy + half, 0), max(self.fx - half, 0):self.fx + half] = (230, 40, 40)
        px0 = self.x - PADDLE_W // 2
        image[PADDLE_Y - PADDLE_H // 2:PADDLE_Y - PADDLE_H // 2 + PADDLE_H, max(px0, 0):px0 + PADDLE_W] = 255
        return image
