"""Shaping a stable-baselines3 learner without its traps: SB3 logs the unshaped return when the episode
statistics sit inside the shaping (with_episode_statistics), and a learner whose γ is not the shaping's
is refused (check_discount)."""

from __future__ import annotations

import sys

import gymnasium as gym
import numpy as np
import pytest

from abshape_cli.errors import AbshapeError
from abshape_cli.shaping.wrapper import PotentialShaping, check_discount, with_episode_statistics

GAMMA = 0.99


class Position:
    """Φ(s) = 100·position: on Mountain Car (position about −0.5) F = γΦ(s') − Φ(s) adds ~+0.5 a step,
    ~+100 an episode, so a shaped return is far from the task's −200."""

    gamma = GAMMA

    def abstract_state(self, obs) -> int:
        return int(round(1e4 * float(obs[0])))

    def value(self, z: int) -> float:
        return 100.0 * z / 1e4

    def observe(self, *args) -> None:
        pass

    def end_episode(self) -> None:
        pass


def _sb3_returns(env: gym.Env, steps: int = 2_000, learning_starts: int = 100) -> tuple[list[float], object]:
    from stable_baselines3 import DQN

    model = DQN("MlpPolicy", env, gamma=GAMMA, learning_starts=learning_starts, seed=0, device="cpu")
    model.learn(total_timesteps=steps)
    return [info["r"] for info in model.ep_info_buffer], model


def test_sb3_logs_the_unshaped_return_when_the_statistics_sit_inside_the_shaping():
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.env_util import is_wrapped
    from stable_baselines3.common.monitor import Monitor

    check_discount(GAMMA, Position.gamma)
    env = PotentialShaping(with_episode_statistics(gym.make("MountainCar-v0")), Position(), gamma=GAMMA)
    returns, model = _sb3_returns(env)
    assert len(returns) == 10 and returns == [-200.0] * 10  # an untrained agent: 200 steps of −1
    inner = model.get_env().envs[0]  # type: ignore[attr-defined]
    assert is_wrapped(inner, Monitor) and not isinstance(inner, Monitor)  # SB3 added no Monitor outside
    # the trap: SB3's own Monitor, put outside the shaping, logs the shaped return
    trapped, _ = _sb3_returns(PotentialShaping(gym.make("MountainCar-v0"), Position(), gamma=GAMMA), 1_000,
                              learning_starts=1_000)
    assert np.mean(trapped) > -150


def test_the_statistics_are_recorded_once_and_without_sb3_by_gymnasium(monkeypatch):
    pytest.importorskip("stable_baselines3")
    env = with_episode_statistics(gym.make("CartPole-v1"))
    assert with_episode_statistics(env) is env
    monkeypatch.setitem(sys.modules, "stable_baselines3.common.monitor", None)  # as if SB3 were absent
    plain = with_episode_statistics(gym.make("CartPole-v1"))
    assert isinstance(plain, gym.wrappers.RecordEpisodeStatistics) and with_episode_statistics(plain) is plain
    shaped = PotentialShaping(plain, Position(), gamma=GAMMA)
    shaped.reset(seed=0)
    done, total, info = False, 0.0, {}
    while not done:
        _, reward, terminated, truncated, info = shaped.step(0)
        total += info["raw_reward"]
        done = terminated or truncated
    assert info["episode"]["r"] == total


def test_a_learner_with_another_discount_is_refused_or_warned_of():
    check_discount(0.99, 0.99)
    check_discount(0.995, 0.995 + 1e-12)
    with pytest.raises(AbshapeError, match="γ = 0.99 but the shaping by γ = 0.995"):
        check_discount(0.99, 0.995)
    with pytest.warns(UserWarning, match="keeps the optimal policy only under the learner's own γ"):
        check_discount(0.99, 0.995, allow=True)
