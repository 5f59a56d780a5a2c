"""Chapter 5's CarRacing: the fast renderer draws gymnasium's frames; actions, early stop, inputs."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.box2d.car_racing import CarRacing
from gymnasium.utils.env_checker import check_env

from abshape_cli.envs.car_racing import ACTIONS, FastCarRacing, NoProgressStop, ground_observations, vae_frame


def frames(env, seed: int, steps: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for _ in range(steps):
        out.append(env.step(np.array([rng.uniform(-1, 1), rng.uniform(0.3, 1), 0.0]))[0])
    return np.stack(out).astype(int)


@pytest.mark.parametrize("seed", [0, 7])
def test_fast_frames_match_gymnasiums_on_seeded_tracks(seed):
    theirs, ours = frames(CarRacing(), seed, 120), frames(FastCarRacing(), seed, 120)
    field, bar = np.abs(theirs - ours)[:, :84], np.abs(theirs - ours)[:, 84:]
    # the same picture: identical almost everywhere, small differences only at anti-aliased edges
    assert field.mean() < 1.0 and (field == 0).mean() > 0.9 and np.percentile(field, 99.9) < 64
    assert bar.mean() < 4.0  # the indicator bar: the reward digits use a smaller font


def test_fast_env_keeps_gymnasiums_physics_and_rewards():
    a, b = CarRacing(), FastCarRacing()
    a.reset(seed=3)
    b.reset(seed=3)
    for _ in range(60):
        ra, rb = a.step(np.array([0.2, 1.0, 0.0]))[1], b.step(np.array([0.2, 1.0, 0.0]))[1]
        assert ra == rb
    assert tuple(a.car.hull.position) == tuple(b.car.hull.position)


def test_twenty_actions_never_press_gas_and_brake_together():
    assert ACTIONS.shape == (20, 3) and len({tuple(a) for a in ACTIONS}) == 20
    assert not ((ACTIONS[:, 1] > 0) & (ACTIONS[:, 2] > 0)).any()


def test_discrete_env_passes_the_checker_and_stops_without_progress():
    env = gym.make("abshape/CarRacingDiscrete-v0")
    check_env(env.unwrapped)
    assert env.action_space.n == 20
    env.reset(seed=0)
    steps, truncated, info = 0, False, {}
    while not truncated:
        _, _, terminated, truncated, info = env.step(12)  # brake, straight: the car never reaches a tile
        steps += 1
        assert not terminated
    assert info.get("no_progress") and steps <= 40


def test_no_progress_counts_steps_since_a_positive_reward():
    class Rewards(gym.Env):
        observation_space, action_space = gym.spaces.Discrete(1), gym.spaces.Discrete(1)

        def __init__(self, rewards):
            self.rewards = list(rewards)

        def reset(self, *, seed=None, options=None):
            return 0, {}

        def step(self, action):
            return 0, self.rewards.pop(0), False, False, {}

    env = NoProgressStop(Rewards([-0.1, 3.0, -0.1, -0.1, -0.1]), patience=3)
    env.reset()
    assert [env.step(0)[3] for _ in range(5)] == [False, False, False, False, True]


def test_ground_and_vae_inputs():
    env = ground_observations(gym.make("abshape/CarRacingDiscrete-v0"))
    obs, _ = env.reset(seed=0)
    assert obs.shape == (4, 96, 96) and obs.dtype == np.uint8
    frame = np.zeros((2, 96, 96, 3), dtype=np.uint8)
    frame[:, :42] = 200  # top half bright
    small = vae_frame(frame)
    assert small.shape == (2, 64, 64, 3) and small.dtype == np.uint8
    assert (small[:, :32] == 200).all() and (small[:, 32:] == 0).all()  # 42 of 84 rows: exactly half
