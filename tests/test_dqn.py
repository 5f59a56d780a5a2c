import gymnasium as gym
import numpy as np
import pytest
import torch

from abshape_cli.agents.dqn import DQNConfig, epsilon_at, q_learner, train_dqn, update
from abshape_cli.agents.replay import Batch, ReplayBuffer
from abshape_cli.errors import ConfigError


def test_td_target_bootstraps_on_truncation_but_not_on_termination():
    cfg = DQNConfig(gamma=0.5, learning_rate=1e-9, tau=1.0)
    learner = q_learner(1, 2, cfg)
    with torch.no_grad():  # Q_target(s', ·) = (0, 10) for every s'
        for p in learner.target.parameters():
            p.zero_()
        learner.target[-1].bias.copy_(torch.tensor([0.0, 10.0]))
        for p in learner.online.parameters():
            p.zero_()
    obs = np.zeros((2, 1), dtype=np.float32)
    batch = Batch(obs, np.array([0, 0]), np.array([1.0, 1.0], dtype=np.float32), obs,
                  np.array([1.0, 0.0], dtype=np.float32))  # row 0 terminated, row 1 truncated (not terminated)
    # online Q = 0, so the Huber loss is the mean of huber(y): y = 1 (terminated) and 1 + 0.5·10 = 6
    expected = np.mean([0.5 * 1.0 ** 2, 6.0 - 0.5])
    assert update(batch, learner, cfg) == pytest.approx(expected)


def test_replay_keeps_the_true_final_observation_and_the_terminated_flag():
    """The loop's transitions on TimeLimit(env, 3): the truncated last step is stored non-terminal."""
    rng = np.random.default_rng(0)
    env = gym.wrappers.TimeLimit(gym.make("MountainCar-v0").unwrapped, max_episode_steps=3)
    buffer = ReplayBuffer(10, (2,), rng)
    obs, _ = env.reset(seed=0)
    done = False
    while not done:
        next_obs, reward, terminated, truncated, _ = env.step(1)
        buffer.add(obs, 1, reward, next_obs, terminated)
        obs, done = next_obs, terminated or truncated
    assert truncated and buffer.size == 3
    assert buffer.terminated[:3].tolist() == [0.0, 0.0, 0.0]
    np.testing.assert_array_equal(buffer.next_obs[2], obs)


def test_epsilon_is_linear_over_episodes():
    cfg = DQNConfig(episodes=11, epsilon_start=0.5, epsilon_end=0.0)
    assert [round(epsilon_at(e, cfg), 6) for e in (0, 5, 10)] == [0.5, 0.25, 0.0]


@pytest.mark.parametrize("field, value", [("episodes", -1), ("gamma", 1.5), ("tau", 0.0), ("batch_size", 0)])
def test_bad_hyper_parameters_say_what_was_expected(field, value):
    with pytest.raises(ConfigError, match=r"dqn\.\w+ must be between|Expect .*dqn\.\w+"):
        DQNConfig(**{field: value})


def test_training_is_seeded_and_learns_a_corridor(corridor):
    def run(seed):
        env = gym.wrappers.RecordEpisodeStatistics(gym.wrappers.TimeLimit(corridor(6), 50))
        cfg = DQNConfig(episodes=40, learning_starts=64, batch_size=32, buffer_size=5000, gamma=0.9,
                        epsilon_start=0.3, epsilon_end=0.0, learning_rate=3e-3)
        return train_dqn(env, cfg, seed=seed)

    a, b = run(1), run(1)
    np.testing.assert_array_equal(a.episodes.episode_return, b.episodes.episode_return)
    assert a.episodes.episode_return[-5:].mean() == pytest.approx(-5.0)  # the shortest path: 5 steps
    assert np.isnan(a.episodes.td_loss[0]) and np.isfinite(a.episodes.td_loss[-1])


def test_mlp_agents_learn_on_the_cpu_only(corridor):
    with pytest.raises(ConfigError, match="device 'cpu'"):
        train_dqn(corridor(6), DQNConfig(episodes=1), seed=0, device="cuda")


def test_functional_and_numpy_forward_passes_match_the_module():
    from abshape_cli.agents.dqn import greedy_action, q_values

    learner = q_learner(3, 4, DQNConfig(hidden=(16, 8)))
    obs = torch.randn(50, 3)
    torch.testing.assert_close(q_values(learner.online_params, obs), learner.online(obs))
    weights = [p.detach().numpy() for p in learner.online_params]
    with torch.no_grad():
        expected = learner.online(obs).argmax(dim=1).tolist()
    assert [greedy_action(weights, o) for o in obs.numpy()] == expected
