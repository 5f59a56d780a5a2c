import gymnasium as gym
import numpy as np
import pytest

from abshape_cli.abstraction.exploration import explore
from abshape_cli.abstraction.partition import UniformPartition


def mountain_car_partitions():
    fine = UniformPartition((-1.2, -0.07), (0.6, 0.07), (20, 20), ("position", "velocity"))
    coarse = UniformPartition((-1.2, -0.07), (0.6, 0.07), (3, 3), ("position", "velocity"))
    return fine, coarse


def test_transitions_account_for_every_step_and_reward():
    fine, coarse = mountain_car_partitions()
    result = explore(gym.make("MountainCar-v0"), fine, coarse, episodes=5, epsilon=0.1, action_repeat=8, seed=0)
    assert len(result.episode_return) == 5
    assert np.all(result.src != result.dst)
    assert result.steps.sum() <= result.episode_length.sum()
    assert np.all(result.reward == -result.steps)  # MountainCar: −1 per step
    assert np.all(result.episode_length == 200) or result.episode_terminated.any()


def test_exploration_is_seeded():
    fine, coarse = mountain_car_partitions()
    a = explore(gym.make("MountainCar-v0"), fine, coarse, episodes=3, epsilon=0.2, action_repeat=4, seed=7)
    b = explore(gym.make("MountainCar-v0"), fine, coarse, episodes=3, epsilon=0.2, action_repeat=4, seed=7)
    assert all(np.array_equal(getattr(a, k), getattr(b, k)) for k in a._fields if k != "episode_time")


def test_least_count_policy_spreads_actions_evenly_in_one_exploration_state(corridor):
    one_state = UniformPartition((0.0,), (10.0,), (1,), ("x",))
    fine = UniformPartition((0.0,), (10.0,), (10,), ("x",))
    env = gym.wrappers.TimeLimit(corridor(10), 30)
    counts = []

    class Recorder(gym.Wrapper):
        def step(self, action):
            counts.append(action)
            return super().step(action)

    explore(Recorder(env), fine, one_state, episodes=2, epsilon=0.0, action_repeat=1, seed=0)
    assert abs(counts.count(0) - counts.count(1)) <= 1  # with ε = 0 the least-chosen action alternates


def corridor_with_goal_stop(corridor):
    """A 10-cell corridor (time limit 40), its partition into cells, and a stop once its end cell has been
    entered twice and 3 episodes added under 1 % to the cells seen."""
    from abshape_cli.abstraction.exploration import CoverageStop

    goal = np.zeros(10, dtype=bool)
    goal[9] = True
    return (UniformPartition((0.0,), (10.0,), (10,), ("x",)), gym.wrappers.TimeLimit(corridor(10), 40),
            CoverageStop(goal, goal_visits=2, patience=3, min_growth=0.01))


def test_coverage_stop_ends_once_goals_are_entered_and_coverage_is_flat(corridor):
    from abshape_cli.abstraction.exploration import CoverageStop

    fine, env, stop = corridor_with_goal_stop(corridor)
    result = explore(env, fine, fine, episodes=100, epsilon=0.0, action_repeat=1, seed=0, stop=stop)
    assert 3 < len(result.episode_return) < 100  # stopped early, after the patience window
    assert (result.dst == 9).sum() >= 2
    never = CoverageStop(np.zeros(10, dtype=bool), goal_visits=1, patience=3, min_growth=0.01)
    capped = explore(env, fine, fine, episodes=12, epsilon=0.0, action_repeat=1, seed=0, stop=never)
    assert len(capped.episode_return) == 12  # the goal never entered: the budget is the cap


def test_coverage_stop_waits_for_the_goal_and_for_growth_to_stop():
    from abshape_cli.abstraction.exploration import CoverageStop

    stop = CoverageStop(np.zeros(1, dtype=bool), goal_visits=5, patience=2, min_growth=0.1)
    assert not stop.done(4, [10, 10, 10, 10])  # too few goal entries
    assert not stop.done(5, [10, 10])  # not yet a window of 2 episodes after a first count
    assert not stop.done(5, [10, 20, 21])  # grew by 11 over the last 2: more than 10 %
    assert stop.done(5, [10, 20, 21, 21])  # grew by 1 over 20: less than 10 %


def test_abstract_transitions_of_a_ground_episode():
    from abshape_cli.abstraction.exploration import GroundEpisode, abstract_transitions

    line = UniformPartition((0.0,), (4.0,), (4,), ("x",))
    # 0.2 → 0.7 → 1.5 → 1.8 → 3.5, the last step terminating: rows on 0 → 1 and 1 → 3 (the terminating one)
    episode = GroundEpisode(np.array([[0.2], [0.7], [1.5], [1.8], [3.5]]), np.array([0, 1, 0, 1]),
                            np.array([-1.0, -2.0, -3.0, -4.0]), True, 0.5)
    rows = abstract_transitions(line, [episode])
    assert rows.src.tolist() == [0, 1] and rows.dst.tolist() == [1, 3]
    assert rows.reward.tolist() == [-3.0, -7.0] and rows.steps.tolist() == [2, 2]
    assert rows.terminal.tolist() == [False, True] and rows.episode_end.tolist() == [3]
    assert rows.episode_return.tolist() == [-10.0] and rows.episode_length.tolist() == [4]
    # cut by the time limit within a state: no row for the last stretch, and none terminal
    cut = abstract_transitions(line, [episode._replace(obs=episode.obs[:4], actions=episode.actions[:3],
                                                       rewards=episode.rewards[:3], terminated=False)])
    assert cut.src.tolist() == [0] and not cut.terminal.any() and cut.episode_return.tolist() == [-6.0]


def test_random_episodes_are_the_explorations_first():
    from abshape_cli.abstraction.exploration import abstract_transitions, random_episodes

    fine, coarse = mountain_car_partitions()
    env = gym.make("MountainCar-v0")
    first = random_episodes(env, episodes=2, seed=5, action_repeat=4)
    assert all(len(e.obs) == len(e.actions) + 1 == len(e.rewards) + 1 for e in first)
    assert all((e.actions.reshape(-1, 4) == e.actions[::4, None]).all() for e in first)  # each held 4 steps
    result = explore(env, fine, coarse, episodes=5, epsilon=0.1, action_repeat=4, seed=5, first=first)
    assert len(result.episode_return) == 5  # the two random episodes count among the five
    own = abstract_transitions(fine, first)
    assert np.array_equal(result.src[:len(own.src)], own.src) and np.array_equal(result.dst[:len(own.dst)], own.dst)
    assert result.episode_length[:2].tolist() == own.episode_length.tolist()
    assert np.all(np.diff(result.episode_time) >= 0)  # one clock from the first random episode on


def test_the_coverage_stop_counts_the_first_episodes(corridor):
    from abshape_cli.abstraction.exploration import random_episodes

    fine, env, stop = corridor_with_goal_stop(corridor)
    first = random_episodes(env, episodes=4, seed=0)
    assert sum(e.terminated for e in first) >= 2  # random walks on a 10-cell corridor reach its end
    after = explore(env, fine, fine, episodes=100, epsilon=0.0, action_repeat=1, seed=0, stop=stop, first=first)
    # the random episodes entered the goal twice and saw every cell: no least-count episode is needed
    assert len(after.episode_return) == 4 and (after.dst == 9).sum() >= 2
    with pytest.raises(ValueError, match="at most 3"):
        explore(env, fine, fine, episodes=3, epsilon=0.0, action_repeat=1, seed=0, first=first)


def test_an_exploration_keeps_its_ground_steps_through_the_store():
    from abshape_cli.abstraction.exploration import Exploration
    from abshape_cli.pipeline.artifacts import load_npz, npz_bytes

    fine, coarse = mountain_car_partitions()
    env = gym.make("MountainCar-v0")
    result = explore(env, fine, coarse, episodes=3, epsilon=0.1, action_repeat=4, seed=2)
    stored = Exploration.from_arrays(load_npz(npz_bytes(**result._asdict()), "exploration"))
    episodes = stored.ground_episodes()
    assert [len(e.rewards) for e in episodes] == result.episode_length.tolist()
    assert [e.rewards.sum() for e in episodes] == result.episode_return.tolist()
    # the first episode again, from its seed: the same observations and the recorded actions reproduce it
    obs, _ = env.reset(seed=2)
    np.testing.assert_array_equal(episodes[0].obs[0], obs)
    for action, recorded in zip(episodes[0].actions, episodes[0].obs[1:]):
        np.testing.assert_array_equal(env.step(int(action))[0], recorded)
    older = Exploration.from_arrays({k: v for k, v in result._asdict().items() if not k.startswith("ground_")})
    assert not older.has_ground_steps
    with pytest.raises(ValueError, match="ground steps"):
        older.ground_episodes()
