import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import abshape_cli  # noqa: F401  (registers the abshape/ environments, as the README says)
from abshape_cli.envs import catcher
from abshape_cli.envs.puddle_world import puddle_reward


@pytest.mark.filterwarnings("ignore:.*different from the unwrapped version")  # we check it wrapped on purpose
@pytest.mark.parametrize("env_id", ["abshape/PuddleWorld-v0", "abshape/Catcher-v0"])
def test_env_checker_passes(env_id):
    env = gym.make(env_id)
    check_env(env.unwrapped)
    check_env(env)


@pytest.mark.parametrize("env_id, limit", [("abshape/PuddleWorld-v0", 250), ("abshape/Catcher-v0", 500)])
def test_time_limits_follow_the_thesis(env_id, limit):
    assert gym.make(env_id).spec.max_episode_steps == limit


@pytest.mark.parametrize("env_id", ["abshape/PuddleWorld-v0", "abshape/Catcher-v0"])
def test_seeded_episodes_repeat_and_render(env_id):
    def rollout(seed):
        env = gym.make(env_id, render_mode="rgb_array")
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(0)
        trace = [obs]
        for _ in range(60):
            obs, reward, terminated, truncated, _ = env.step(int(rng.integers(env.action_space.n)))
            trace.append(np.r_[obs, reward])
            if terminated or truncated:
                break
        frame = env.render()
        assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
        return np.concatenate([np.ravel(t) for t in trace])

    np.testing.assert_array_equal(rollout(3), rollout(3))
    assert not np.array_equal(rollout(3), rollout(4))


@pytest.mark.parametrize("x, y, expected", [(0.3, 0.6, -107.35), (0.4, 0.5, -107.35), (0.8, 0.9, -107.1),
                                            (0.2, 0.4, -1.0), (0.5, 0.5, -1.47)])
def test_puddle_rewards_match_gym_puddle(x, y, expected):
    assert puddle_reward(x, y) == pytest.approx(expected, abs=0.3 if expected < -50 else 0.01)


def test_puddle_world_moves_clips_and_terminates_in_the_l1_corner():
    env = gym.make("abshape/PuddleWorld-v0").unwrapped
    obs, _ = env.reset(seed=0)
    assert obs.tolist() == pytest.approx([0.2, 0.4])
    obs, *_ = env.step(1)  # +x by 0.05, noise at most 0.025 per axis
    assert 0.225 - 1e-6 <= obs[0] <= 0.275 + 1e-6 and abs(obs[1] - 0.4) <= 0.025 + 1e-6
    for _ in range(40):
        obs, *_ = env.step(0)
    assert obs[0] == 0.0  # clipped at the wall
    env.x, env.y = 0.97, 0.97
    _, reward, terminated, _, _ = env.step(4)
    assert terminated == (abs(env.x - 1) + abs(env.y - 1) < 0.1) and reward < -0.99


def catcher_at(x=25, vel=0.0, fx=30, fy=-20, lives=3):
    env = gym.make("abshape/Catcher-v0").unwrapped
    env.reset(seed=0)
    env.x, env.vel, env.fx, env.fy, env.lives = x, vel, fx, fy, lives
    return env


def test_catcher_paddle_dynamics_pinned():
    """Holding right from rest: vel ← 0.9(vel + 1.344), x ← int(x + vel), stopped at x = 51."""
    env = catcher_at(x=25)
    vel, x = 0.0, 25
    for _ in range(12):
        obs, reward, *_ = env.step(1)
        vel = 0.9 * (vel + 0.021 * 64)
        x = int(x + vel)
        if x + 13 >= 64:
            x, vel = 51, 0.0
        assert obs[0] == x and obs[1] == pytest.approx(vel, abs=1e-5)
    assert obs[0] == 51 and obs[1] == 0.0
    obs, *_ = catcher_at(x=1).step(0)  # left into the wall
    assert obs[0] == 0 and obs[1] == 0.0


def test_catcher_fruit_falls_two_pixels_a_frame_and_is_caught_on_the_paddle():
    env = catcher_at(x=30, fx=30, fy=40)
    ys, rewards = [], []
    for _ in range(12):
        obs, reward, *_ = env.step(2)
        ys.append(int(obs[3]))
        rewards.append(reward)
    assert ys[:4] == [42, 44, 46, 48]
    assert 1.0 in rewards and -1.0 not in rewards  # caught once its square overlaps the paddle (y 57–60)


def test_catcher_misses_cost_a_life_and_the_third_ends_the_game_with_the_loss_reward():
    env = catcher_at(x=0, fx=52, fy=64, lives=3)
    _, reward, terminated, _, info = env.step(2)
    assert reward == -1.0 and info["lives"] == 2 and not terminated
    env.fx, env.fy, env.lives = 52, 64, 1
    _, reward, terminated, _, info = env.step(2)
    assert terminated and info["lives"] == 0 and reward == -1.0 + catcher.LOSS_REWARD


def test_catcher_respawns_fruit_on_ple_grid():
    env = catcher_at()
    xs, ys = set(), set()
    for _ in range(200):
        env._respawn()
        xs.add(env.fx)
        ys.add(env.fy)
    assert xs <= set(range(8, 56, 4)) and ys <= {-4, -8, -12, -16, -20, -24, -28} and len(xs) > 8


def test_catcher_fruit_falls_three_pixels_a_frame_above_the_screen():
    """Truncation towards zero (our rounding rule) rounds y + 2.03 up while y < 0."""
    env = catcher_at(x=0, fx=52, fy=-28)
    ys = [int(env.step(2)[0][3]) for _ in range(10)]
    assert ys == [-25, -22, -19, -16, -13, -10, -7, -4, -1, 1]
