"""Greedy evaluation episodes (SB3's EvalCallback convention): every ``eval_every`` training episodes,
``eval_episodes`` greedy episodes on a separate, separately seeded, unshaped env. The training run is
the same with and without them, bit for bit; batched seeds and resumed runs evaluate as one-by-one runs."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from abshape_cli.agents.batched_dqn import train_dqn_batched
from abshape_cli.agents.checkpoint import Checkpoint, decode
from abshape_cli.agents.dqn import eval_seed, evaluate, train_dqn
from abshape_cli.config import DQNConfig
from abshape_cli.errors import ConfigError
from abshape_cli.shaping.wrapper import PotentialShaping
from tests.test_batched_dqn import METRICS, assert_same, make

pytestmark = pytest.mark.usefixtures("one_thread")  # conftest: the trainers' one torch thread

CFG = DQNConfig(episodes=6, learning_starts=50, eval_every=2, eval_episodes=2)


class Tilt:
    """A potential whose shaping term is large: Φ(s) = 100·position."""

    def abstract_state(self, obs) -> int:
        return int(1000 * (obs[0] + 2))

    def value(self, z: int) -> float:
        return 100.0 * (z / 1000 - 2)

    def observe(self, *args) -> None:
        pass

    def end_episode(self) -> None:
        pass


def test_evaluation_changes_nothing_of_the_training_run():
    """With and without evaluation: the same weights and training metrics bitwise; the evaluations are
    recorded after episodes 2, 4 and 6 only, nan elsewhere, and are deterministic."""
    plain = train_dqn(make("CartPole-v1"), CFG, seed=3)
    evaluated = train_dqn(make("CartPole-v1"), CFG, seed=3, eval_env=make("CartPole-v1"))
    for field in METRICS[:-1]:
        np.testing.assert_array_equal(getattr(plain.episodes, field), getattr(evaluated.episodes, field))
    assert all(torch.equal(plain.q_network[k], evaluated.q_network[k]) for k in plain.q_network)
    assert np.isnan(plain.episodes.eval_return).all() and len(plain.evaluations.episode) == 0
    assert list(evaluated.evaluations.episode) == [2, 4, 6]
    assert np.isnan(evaluated.episodes.eval_return[[0, 2, 4]]).all()
    assert np.isfinite(evaluated.evaluations.mean_return).all()
    assert_same(evaluated, train_dqn(make("CartPole-v1"), CFG, seed=3, eval_env=make("CartPole-v1")))


def test_evaluation_is_greedy_on_the_unshaped_task_and_refuses_a_shaped_one():
    """A shaped learner's evaluation scores the task's own reward (Mountain Car: −1 a step, −200 for an
    untrained agent), while its learner return carries the large shaping term."""
    shaped = PotentialShaping(make("MountainCar-v0"), Tilt(), gamma=0.99)
    result = train_dqn(shaped, DQNConfig(episodes=2, learning_starts=50, eval_every=1, eval_episodes=1),
                       seed=0, eval_env=make("MountainCar-v0"))
    assert list(result.evaluations.mean_return) == [-200.0, -200.0]
    assert (result.episodes.learner_return != result.episodes.episode_return).all()
    with pytest.raises(ConfigError, match="unshaped evaluation env"):
        evaluate(lambda obs: 0, PotentialShaping(make("MountainCar-v0"), Tilt(), gamma=0.99), 1, seed=0)


def test_evaluation_seeds_are_the_runs_own_and_apart_from_training():
    assert eval_seed(0, 2) == eval_seed(0, 2)
    assert len({eval_seed(s, e) for s in range(3) for e in range(1, 4)}) == 9
    returns = evaluate(lambda obs: int(obs[2] > 0), make("CartPole-v1"), 3, seed=eval_seed(0, 1))
    np.testing.assert_array_equal(returns, evaluate(lambda obs: int(obs[2] > 0), make("CartPole-v1"), 3,
                                                    seed=eval_seed(0, 1)))


def test_batched_seeds_evaluate_as_one_by_one_runs():
    """Batched seeds (one of them without an evaluation env) equal their single runs, evaluations included."""
    seeds = [0, 1, 2]
    evals = [make("CartPole-v1"), None, make("CartPole-v1")]
    batched = train_dqn_batched([make("CartPole-v1") for _ in seeds], CFG, seeds=seeds, eval_envs=evals)
    for seed, eval_env, result in zip(seeds, evals, batched):
        assert_same(result, train_dqn(make("CartPole-v1"), CFG, seed=seed, eval_env=eval_env))
    assert np.isnan(batched[1].episodes.eval_return).all()
    assert np.isfinite(batched[0].evaluations.mean_return).all() and len(batched[2].evaluations.episode) == 3


def test_a_resumed_run_keeps_and_continues_its_evaluations():
    """The evaluations so far belong to the checkpoint: a run resumed from any episode (by either
    trainer) is the uninterrupted one, evaluation returns included."""
    states: list[dict] = []
    full = train_dqn(make("CartPole-v1"), CFG, seed=5, eval_env=make("CartPole-v1"),
                     checkpoint=Checkpoint(save=lambda data, _: states.append(decode(data, "x")), every_s=0.0))
    assert np.isfinite(states[2]["metrics"]["eval_return"][1])  # episode 2's evaluation is in the checkpoint
    for k in (1, 2, 3):
        assert_same(train_dqn(make("CartPole-v1"), CFG, seed=5, eval_env=make("CartPole-v1"),
                              checkpoint=Checkpoint(states[k])), full)
    resumed = train_dqn_batched([make("CartPole-v1"), make("CartPole-v1")], CFG, seeds=[5, 6],
                                checkpoints=[Checkpoint(states[3]), None],
                                eval_envs=[make("CartPole-v1"), make("CartPole-v1")])
    assert_same(resumed[0], full)


def test_evaluation_settings_are_checked():
    with pytest.raises(ConfigError, match="eval_every must be between 0"):
        DQNConfig(eval_every=-1)
    with pytest.raises(ConfigError, match="eval_episodes must be between 1"):
        DQNConfig(eval_episodes=0)
    assert DQNConfig().eval_every > 0  # on by default


def test_a_time_excludes_the_evaluations():
    """The clock counts training only: an evaluation's slow episodes add nothing to ``time``."""
    class Slow(gym.Wrapper):
        def step(self, action):
            import time
            time.sleep(0.001)
            return self.env.step(action)

    cfg = DQNConfig(episodes=2, learning_starts=10_000, eval_every=1, eval_episodes=1)
    result = train_dqn(make("MountainCar-v0"), cfg, seed=0, eval_env=Slow(make("MountainCar-v0")))
    assert result.episodes.time[-1] < 0.2 * 2 * 200 * 0.001 + 0.3  # 0.4 s of sleeping in the evaluations


def test_the_frame_agent_evaluates_alike():
    """Chapter 5's CNN agent on frame stacks: greedy evaluations on its own frame env, training unchanged."""
    from tests.test_checkpoint import RandomFrames

    cfg = DQNConfig(episodes=4, learning_starts=10, buffer_size=20, batch_size=4, eval_every=2, eval_episodes=1)

    def env():
        return gym.wrappers.RecordEpisodeStatistics(gym.wrappers.FrameStackObservation(RandomFrames(), 4))

    evaluated = train_dqn(env(), cfg, seed=0, frames=True, eval_env=env())
    plain = train_dqn(env(), cfg, seed=0, frames=True)
    for field in METRICS[:-1]:
        np.testing.assert_array_equal(getattr(plain.episodes, field), getattr(evaluated.episodes, field))
    assert list(evaluated.evaluations.episode) == [2, 4]
