"""CarRacing for Chapter 5 (thesis §5.9): a faster renderer, 20 discrete actions, the early stop.

``FastCarRacing`` is gymnasium's CarRacing-v3 with the same physics, track and reward; only its
96×96 observation is drawn differently. Gymnasium draws every grass square and road polygon of the
playfield on a 1000×800 canvas (about 700 polygons, each rotated point by point in Python), flips it
and box-filters it down to 96×96. We rotate all polygons at once in numpy, draw only those on screen
(gymnasium's own culling test), and draw on a canvas ``render_scale`` times the size (½ by default)
before the same box filter — so the frame is the same picture up to anti-aliasing at edges
(``tests/test_car_racing.py`` bounds the difference on seeded tracks). ``render_mode="rgb_array"``
pictures are gymnasium's own.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, cast

import gymnasium as gym
import numpy as np
from gymnasium.envs.box2d import car_racing as gym_car_racing

from abshape_cli.envs.wrappers import ActionRepeat

if TYPE_CHECKING:
    import pygame

WINDOW_W, WINDOW_H = gym_car_racing.WINDOW_W, gym_car_racing.WINDOW_H


class FastCarRacing(gym_car_racing.CarRacing):
    """CarRacing-v3 whose ``state_pixels`` (the observation) are drawn on a smaller canvas, culled in numpy.

    Example:
        >>> env = FastCarRacing()
        >>> obs, _ = env.reset(seed=0)
        >>> obs.shape, obs.dtype
        ((96, 96, 3), dtype('uint8'))
    """

    # gymnasium's __init__ sets ``self.surf = None`` untyped, so mypy takes the attribute's type to be None;
    # it holds the pygame canvas once rendering starts (our _render draws on it)
    surf: pygame.Surface | None  # type: ignore[assignment]  # gymnasium's attribute is inferred as just None

    def __init__(self, *args, render_scale: float = 0.5, **kwargs):
        super().__init__(*args, **kwargs)
        self.render_scale = render_scale
        self._road_for: list | None = None  # the road_poly list the cached arrays were built from

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """``options={"start_tile": i}`` starts the car on track tile i instead of tile 0 (the random
        start positions of the VAE's data, thesis §5.10)."""
        obs, info = super().reset(seed=seed, options=options)
        if options and "start_tile" in options:
            _, angle, x, y = self.track[options["start_tile"] % len(self.track)]
            cast(gym_car_racing.Car, self.car).destroy()  # built by super().reset()
            self.car = gym_car_racing.Car(self.world, angle, x, y)
            # gymnasium's step takes None (a step without input, as its own reset does) but its type omits it
            obs = self.step(None)[0]  # type: ignore[arg-type]
        return obs, info

    def _cache_polygons(self) -> None:
        """Every grass square and road polygon as one (n, 4, 2) array, in gymnasium's drawing order."""
        d = gym_car_racing.GRASS_DIM
        grass = [[(d * x + d, d * y), (d * x, d * y), (d * x, d * y + d), (d * x + d, d * y + d)]
                 for x in range(-20, 20, 2) for y in range(-20, 20, 2)]
        road = [[(p[0], p[1]) for p in poly] for poly, _ in self.road_poly]
        self._polys = np.array(grass + road, dtype=np.float64)
        self._colours = [self.grass_color] * len(grass) + [[int(c) for c in colour] for _, colour in self.road_poly]
        self._road_for = self.road_poly

    def _render(self, mode: str):
        if mode != "state_pixels" or "t" not in self.__dict__:
            return super()._render(mode)
        import pygame
        from pygame import gfxdraw

        pygame.font.init()
        if self._road_for is not self.road_poly:
            self._cache_polygons()
        f = self.render_scale
        w, h = round(WINDOW_W * f), round(WINDOW_H * f)
        self.surf = pygame.Surface((w, h))
        car = cast(gym_car_racing.Car, self.car)  # built by reset(), which "t" in __dict__ shows has run
        angle = -car.hull.angle
        zoom = (0.1 * gym_car_racing.SCALE * max(1 - self.t, 0)
                + gym_car_racing.ZOOM * gym_car_racing.SCALE * min(self.t, 1))
        cos, sin = np.cos(angle), np.sin(angle)
        rotation = np.array([[cos, sin], [-sin, cos]])  # row vectors: (x, y) → (x cos − y sin, x sin + y cos)
        position = np.array(car.hull.position)
        tx, ty = (-position * zoom) @ rotation
        trans = ((WINDOW_W / 2 + tx) * f, (WINDOW_H / 4 + ty) * f)

        bounds = gym_car_racing.PLAYFIELD
        field = np.array([[bounds, bounds], [bounds, -bounds], [-bounds, -bounds], [-bounds, bounds]])
        corners = (field @ rotation) * zoom * f + trans
        gfxdraw.aapolygon(self.surf, corners.tolist(), self.bg_color)
        gfxdraw.filled_polygon(self.surf, corners.tolist(), self.bg_color)
        screen = (self._polys @ rotation) * (zoom * f) + trans
        margin = gym_car_racing.MAX_SHAPE_DIM * f
        inside = ((screen[..., 0] >= -margin) & (screen[..., 0] <= w + margin)
                  & (screen[..., 1] >= -margin) & (screen[..., 1] <= h + margin)).any(axis=1)
        for i in np.flatnonzero(inside):
            poly = screen[i].tolist()
            gfxdraw.aapolygon(self.surf, poly, self._colours[i])
            gfxdraw.filled_polygon(self.surf, poly, self._colours[i])
        car.draw(self.surf, zoom * f, trans, angle, False)
        self.surf = pygame.transform.flip(self.surf, False, True)
        self._render_indicators(w, h)
        font = pygame.font.Font(pygame.font.get_default_font(), max(round(42 * f), 1))
        text = font.render(f"{self.reward:04.0f}", True, (255, 255, 255), (0, 0, 0))
        rect = text.get_rect()
        rect.center = (60 * f, h - h * 2.5 / 40.0)  # type: ignore[assignment]  # pygame's stub: ints; Rect takes floats
        self.surf.blit(text, rect)
        return self._create_image_array(self.surf, (gym_car_racing.STATE_W, gym_car_racing.STATE_H))


STEER = (-1.0, -0.5, 0.0, 0.5, 1.0)
PEDALS = ((0.0, 0.0), (0.5, 0.0), (1.0, 0.0), (0.0, 0.8))
ACTIONS = np.array([(steer, gas, brake) for steer in STEER for gas, brake in PEDALS], dtype=np.float32)
"""The 20 discrete actions (§5.9 gives the count, not the set). Ours: 5 steering levels × {coast, half
gas, full gas, brake 0.8}. Never gas and brake together (they fight each other); half gas because full
gas spins the rear wheels out in corners; brake 0.8 is gymnasium's own discrete brake."""


class DiscreteActions(gym.ActionWrapper, gym.utils.RecordConstructorArgs):
    """Map action i ∈ {0…19} to ``ACTIONS[i]`` = (steer, gas, brake).

    Change logs:
        v0.1.0 - first version.
    """

    def __init__(self, env: gym.Env):
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.ActionWrapper.__init__(self, env)
        self.action_space = gym.spaces.Discrete(len(ACTIONS))

    def action(self, action):
        return ACTIONS[int(action)]


class NoProgressStop(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """End the episode (truncated) after ``patience`` steps without a positive reward — without entering
    a new track tile (thesis §5.9: 12 steps). Truncation, not termination: the car could still go on.

    Change logs:
        v0.1.0 - first version.
    """

    def __init__(self, env: gym.Env, patience: int = 12):
        if patience < 1:
            raise ValueError(f"Expect patience >= 1, actually: {patience}")
        gym.utils.RecordConstructorArgs.__init__(self, patience=patience)
        gym.Wrapper.__init__(self, env)
        self.patience = patience
        self._idle = 0

    def reset(self, **kwargs):
        self._idle = 0
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._idle = 0 if reward > 0 else self._idle + 1
        if self._idle >= self.patience and not terminated:
            truncated = True
            info["no_progress"] = True
        return obs, reward, terminated, truncated, info


def car_racing_discrete(*, early_stop: bool = True, action_repeat: int = 3, patience: int = 12,
                        fast: bool = True, render_mode: str | None = None) -> gym.Env:
    """The thesis's CarRacing (§5.9): 20 discrete actions, each held for ``action_repeat`` frames
    (§5.12.1: 3), and — with ``early_stop`` — the episode cut after ``patience`` agent steps without a
    new track tile. CarRacing-v3's 1 000-frame limit stays. Observations are the 96×96 RGB frames;
    :func:`ground_observations` and :func:`vae_frame` make the agents' inputs."""
    base = (FastCarRacing if fast else gym_car_racing.CarRacing)(render_mode=render_mode)
    env = ActionRepeat(DiscreteActions(gym.wrappers.TimeLimit(base, max_episode_steps=1000)), action_repeat)
    return NoProgressStop(env, patience) if early_stop else env


def ground_observations(env: gym.Env, stack: int = 4) -> gym.Env:
    """The ground agent's input (§5.12.1): grey-scale 96×96, the last ``stack`` agent steps — with
    action repeat 3, the frames t, t−3, t−6, t−9."""
    return gym.wrappers.FrameStackObservation(gym.wrappers.GrayscaleObservation(env), stack)


def vae_frame(frames: np.ndarray) -> np.ndarray:
    """96×96×3 frames → the VAE's 64×64×3 uint8 input: the top 84 rows (without the indicator bar, as
    World Models does, docs/sources.md), box-filtered to 64×64 (ours: exact area averaging in numpy)."""
    channels_first = np.moveaxis(np.asarray(frames)[..., :84, :, :], -1, -3).astype(np.float32)  # (..., 3, 84, 96)
    rows = _area_weights(np.linspace(0, 84, 65), 84).astype(np.float32)
    cols = _area_weights(np.linspace(0, 96, 65), 96).astype(np.float32)
    out = np.moveaxis(rows @ channels_first @ cols.T, -3, -1)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def _area_weights(edges: np.ndarray, size: int) -> np.ndarray:
    """(len(edges) − 1, size): the share of input pixel k inside output pixel i, rows summing to 1."""
    left, right = edges[:-1, None], edges[1:, None]
    k = np.arange(size)[None, :]
    overlap = np.clip(np.minimum(right, k + 1) - np.maximum(left, k), 0, None)
    return overlap / overlap.sum(axis=1, keepdims=True)
