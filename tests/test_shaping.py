import gymnasium as gym
import numpy as np
import pytest

from abshape_cli.abstraction.amdp import AMDP
from abshape_cli.abstraction.partition import UniformPartition
from abshape_cli.shaping import AMDPPotential, PotentialShaping


class TablePotential:
    """Φ from a table over the corridor's integer states; records the hooks' calls."""

    def __init__(self, values):
        self.values = values
        self.observed, self.episodes = [], 0

    def abstract_state(self, obs):
        return int(obs[0])

    def value(self, z):
        return self.values[z]

    def observe(self, z, z_next, reward, steps, terminated):
        self.observed.append((z, z_next, reward, steps, terminated))

    def end_episode(self):
        self.episodes += 1


def shaped_reward_table(env_cls, potential, gamma, n):
    """R'(s, a) of the wrapped corridor, read off by stepping the wrapper from every state."""
    env = PotentialShaping(env_cls(n), potential, gamma=gamma, omega=1.0)
    table = np.zeros((n, 2))
    for s in range(n - 1):
        for a in range(2):
            env.reset(options={"state": s})
            table[s, a] = env.step(a)[1]
    return table


def greedy_policy(reward, gamma, n):
    """Optimal policy of the deterministic corridor with reward table ``reward`` (Q value iteration)."""
    nxt = np.array([[max(s - 1, 0), min(s + 1, n - 1)] for s in range(n)])
    q = np.zeros((n, 2))
    for _ in range(2000):
        v = q.max(axis=1)
        v[n - 1] = 0.0
        q = reward + gamma * np.where(nxt == n - 1, 0.0, v[nxt])
    return q[: n - 1].argmax(axis=1)


@pytest.mark.parametrize("seed", range(5))
def test_pbrs_keeps_the_optimal_policy(corridor, seed):
    n, gamma = 7, 0.95
    rng = np.random.default_rng(seed)
    # an adversarial potential: large, random, and pulling the wrong way on average
    potential = TablePotential(list(rng.uniform(-50, 50, size=n) - 10 * np.arange(n)))
    plain = np.full((n, 2), -1.0)
    shaped = shaped_reward_table(corridor, potential, gamma, n)
    assert not np.allclose(plain[: n - 1], shaped[: n - 1])
    assert np.array_equal(greedy_policy(plain, gamma, n), greedy_policy(shaped, gamma, n))


def test_potential_is_zero_at_termination(corridor):
    potential = TablePotential([-5.0, -4.0, -3.0, -2.0])
    env = PotentialShaping(corridor(4), potential, gamma=0.9, omega=2.0)
    env.reset(options={"state": 2})
    _, reward, terminated, _, info = env.step(1)
    assert terminated
    assert info["shaping"] == pytest.approx(2.0 * (0.9 * 0.0 - (-3.0)))
    assert reward == pytest.approx(-1.0 + 6.0) and info["raw_reward"] == -1.0


def test_potential_is_kept_at_truncation(corridor):
    potential = TablePotential([-5.0, -4.0, -3.0, -2.0, -1.0, 0.0])
    env = PotentialShaping(gym.wrappers.TimeLimit(corridor(6), max_episode_steps=3), potential, gamma=0.9)
    env.reset()
    for _ in range(3):
        _, reward, terminated, truncated, info = env.step(1)
    assert truncated and not terminated
    assert info["shaping"] == pytest.approx(0.9 * -2.0 - (-3.0))  # Φ(s') of the true final state
    assert potential.episodes == 1


def test_abstract_change_mode_shapes_only_on_change(corridor):
    potential = TablePotential([-5.0, -4.0, -3.0, -2.0])
    env = PotentialShaping(corridor(4), potential, gamma=0.9, shape_on="abstract-change")
    env.reset()
    assert env.step(0)[4]["shaping"] == 0.0  # bumps the wall: same abstract state
    assert env.step(1)[4]["shaping"] == pytest.approx(0.9 * -4.0 + 5.0)
    every = PotentialShaping(corridor(4), potential, gamma=0.9)
    every.reset()
    assert every.step(0)[4]["shaping"] == pytest.approx(0.9 * -5.0 + 5.0)


def test_hooks_see_each_abstract_change_with_the_reward_accumulated_in_the_tile(corridor):
    potential = TablePotential([0.0] * 4)
    env = PotentialShaping(corridor(4), potential, gamma=1.0)
    env.reset()
    for action in (0, 0, 1, 1, 1):
        env.step(action)
    assert potential.observed == [(0, 1, -3.0, 3, False), (1, 2, -1.0, 1, False), (2, 3, -1.0, 1, True)]


def test_amdp_potential_revises_with_new_transitions_after_the_episode():
    partition = UniformPartition((0.0,), (4.0,), (4,), ("x",))
    goal = np.array([False, False, False, True])
    amdp = AMDP(4, np.array([0]), np.array([1]), np.array([-1.0]), goal, np.array([True, True, False, True]))
    potential = AMDPPotential(partition, amdp, np.array([-9.0, -9.0, -9.0, 0.0]), gamma=1.0,
                              reward_mode="step-penalty", unseen="worst", tol=1e-9, revise=True)
    potential.observe(1, 2, -5.0, 5, False)
    potential.observe(2, 3, -5.0, 5, True)
    potential.observe(3, 3, -1.0, 1, True)  # terminated inside a tile: no abstract transition
    assert potential.value(1) == -9.0  # no change within the episode
    potential.end_episode()
    assert [potential.value(z) for z in range(4)] == [-3.0, -2.0, -1.0, 0.0]
    assert potential.revisions == 1 and len(potential.amdp.src) == 3


def test_mrl_learns_tile_values_by_smdp_td_and_zero_at_termination():
    from abshape_cli.shaping.mrl import MRLPotential

    partition = UniformPartition((0.0,), (4.0,), (4,), ("x",))
    mrl = MRLPotential(partition, gamma=0.9, alpha=0.5)
    mrl.values[2] = -10.0
    mrl.observe(1, 2, -3.0, 3, False)  # V(1) ← 0 + 0.5·(−3 + 0.9³·(−10) − 0)
    assert mrl.value(1) == pytest.approx(0.5 * (-3.0 - 7.29))
    mrl.observe(2, 3, -1.0, 1, True)  # terminal: V(z') = 0
    assert mrl.value(2) == pytest.approx(-10.0 + 0.5 * (-1.0 + 10.0))
    assert mrl.updates == 2


def test_mrl_shapes_from_the_first_step_with_a_potential_that_changes(corridor):
    from abshape_cli.shaping.mrl import MRLPotential

    partition = UniformPartition((0.0,), (6.0,), (3,), ("x",))  # tiles of two corridor cells
    mrl = MRLPotential(partition, gamma=0.9, alpha=0.5)
    env = PotentialShaping(corridor(6), mrl, gamma=0.9)
    env.reset()
    for action in (1, 1):
        env.step(action)
    assert mrl.updates == 1 and mrl.value(0) == pytest.approx(0.5 * -2.0)


class PositionPotential:
    """Φ(s) = 0.5·(index of the 0.01-wide MountainCar position bin of s): higher further right."""

    def abstract_state(self, obs):
        return int(round((float(obs[0]) + 1.2) * 100))

    def value(self, z):
        return 0.5 * z

    def observe(self, z, z_next, reward, steps, terminated):
        pass

    def end_episode(self):
        pass


def test_stable_baselines3_dqn_learns_through_the_shaping_wrapper():
    """Any agent can use the wrapper: SB3's DQN trains on the shaped reward, the raw one stays in info."""
    import torch
    from stable_baselines3 import DQN
    from stable_baselines3.common.callbacks import BaseCallback

    gamma, potential = 0.99, PositionPotential()

    class Record(BaseCallback):
        """(s, s', terminated, reward SB3 got, info) of every step; called before SB3 stores the step."""

        def __init__(self):
            super().__init__()
            self.steps = []

        def _on_step(self):
            info, done = self.locals["infos"][0], bool(self.locals["dones"][0])
            s_next = info["terminal_observation"] if done else self.locals["new_obs"][0]
            terminated = done and not info.get("TimeLimit.truncated", False)
            self.steps.append((self.model._last_obs[0].copy(), np.array(s_next), terminated,
                               float(self.locals["rewards"][0]), dict(info)))
            return True

    env = PotentialShaping(gym.make("MountainCar-v0"), potential, gamma=gamma, omega=1.0)
    model = DQN("MlpPolicy", env, learning_starts=50, train_freq=4, buffer_size=1_000, batch_size=32,
                gamma=gamma, seed=0, device="cpu")
    before = [p.detach().clone() for p in model.q_net.parameters()]
    record = Record()
    model.learn(total_timesteps=300, callback=record)

    assert model.num_timesteps == 300 and len(record.steps) == 300
    assert sum(1 for *_, info in record.steps if "terminal_observation" in info) == 1  # truncated at 200
    phi = lambda obs: potential.value(potential.abstract_state(obs))  # noqa: E731
    for s, s_next, terminated, reward, info in record.steps:
        assert info["raw_reward"] == -1.0
        expected = gamma * (0.0 if terminated else phi(s_next)) - phi(s)
        assert info["shaping"] == pytest.approx(expected, abs=1e-9)
        assert reward - info["raw_reward"] == pytest.approx(expected, abs=1e-5)  # SB3's rewards are float32
    moved = [abs(potential.abstract_state(s_next) - potential.abstract_state(s)) for s, s_next, *_ in record.steps]
    assert max(moved) >= 1  # the potential did change along the way, not only the (γ − 1)Φ(s) term
    # the replay buffer DQN learned from holds the shaped rewards, not the raw −1
    np.testing.assert_allclose(model.replay_buffer.rewards[:300, 0], [r for *_, r, _ in record.steps], atol=1e-6)
    assert not np.allclose(model.replay_buffer.rewards[:300, 0], -1.0)
    after = list(model.q_net.parameters())
    assert any(not torch.equal(b, a.detach()) for b, a in zip(before, after))


def test_auto_scale_puts_the_potential_in_ground_reward_units_through_revisions():
    from abshape_cli.errors import AbshapeError
    from abshape_cli.shaping.amdp_potential import potential_scale

    partition = UniformPartition((0.0,), (4.0,), (4,), ("x",))
    goal = np.array([False, False, False, True])
    amdp = AMDP(4, np.array([0]), np.array([1]), np.array([-1.0]), goal, np.array([True, True, False, True]),
                reward_unit=0.5)
    assert potential_scale(amdp, "value") == 1.0 and potential_scale(amdp, "auto") == 0.5
    potential = AMDPPotential(partition, amdp, np.array([-9.0, -9.0, -9.0, 0.0]), gamma=1.0,
                              reward_mode="step-penalty", unseen="worst", tol=1e-9, revise=True, scale=0.5)
    assert potential.value(0) == -4.5
    potential.observe(1, 2, -5.0, 5, False)
    potential.observe(2, 3, -5.0, 5, True)
    potential.end_episode()
    assert [potential.value(z) for z in range(4)] == [-1.5, -1.0, -0.5, 0.0]
    assert potential.summary()["potential_scale"] == 0.5
    with pytest.raises(AbshapeError, match="rebuild"):
        potential_scale(AMDP(4, amdp.src, amdp.dst, amdp.reward, goal, amdp.seen, reward_unit=float("nan")), "auto")


def test_an_interpolated_potential_is_v_at_the_centres_and_multilinear_between():
    partition = UniformPartition((0.0, 0.0), (4.0, 2.0), (4, 2), ("x", "y"))  # centres x 0.5…3.5, y 0.5, 1.5
    values = np.arange(8, dtype=float)  # V(z) = z, z = 2·i_x + i_y
    amdp = AMDP(8, np.array([0]), np.array([1]), np.array([-1.0]), np.zeros(8, bool), np.ones(8, bool))
    potential = AMDPPotential(partition, amdp, values, gamma=1.0, reward_mode="step-penalty", unseen="worst",
                              tol=1e-9, revise=False, interpolate=True)
    for z, centre in enumerate(partition.centres()):
        assert potential.value_at(centre, partition.index(centre)) == pytest.approx(values[z])
    assert potential.value_at(np.array([1.0, 1.0]), 0) == pytest.approx((0 + 1 + 2 + 3) / 4)  # four centres
    assert potential.value_at(np.array([1.25, 0.5]), 0) == pytest.approx(0.25 * 0 + 0.75 * 2)  # ¾ of the way
    assert potential.value_at(np.array([-5.0, 9.0]), 1) == pytest.approx(1.0)  # beyond the outer centres
    index, weight = partition.corners(np.array([2.2, 1.1]))
    assert len(index) == 4 and weight.sum() == pytest.approx(1.0) and (weight >= 0).all()
    plain = AMDPPotential(partition, amdp, values, gamma=1.0, reward_mode="step-penalty", unseen="worst",
                          tol=1e-9, revise=False)
    assert plain.value_at(np.array([1.0, 1.0]), 3) == 3.0  # off: the abstract state's own value


def test_the_wrapper_shapes_with_the_interpolated_potential_within_an_abstract_state():
    partition = UniformPartition((-1.2, -0.07), (0.6, 0.07), (2, 2), ("position", "velocity"))
    amdp = AMDP(4, np.array([0]), np.array([1]), np.array([-1.0]), np.zeros(4, bool), np.ones(4, bool))
    potential = AMDPPotential(partition, amdp, np.array([-4.0, -3.0, -2.0, -1.0]), gamma=1.0,
                              reward_mode="step-penalty", unseen="worst", tol=1e-9, revise=False, interpolate=True)
    env = PotentialShaping(gym.make("MountainCar-v0"), potential, gamma=1.0)
    obs, _ = env.reset(seed=0)
    shapings = []
    for _ in range(5):  # Mountain Car starts within one abstract state and stays there for some steps
        before = potential.value_at(obs, partition.index(obs))
        obs, _, _, _, info = env.step(2)
        assert info["shaping"] == pytest.approx(potential.value_at(obs, partition.index(obs)) - before)
        shapings.append(info["shaping"])
    assert any(s != 0.0 for s in shapings)  # Φ moved within the abstract state (a constant Φ would pay 0)


@pytest.mark.parametrize("shape_on", ["every-step", "abstract-change"])
def test_shaped_rewards_of_a_recorded_episode_are_what_the_wrapper_pays(corridor, shape_on):
    """A recorded episode's rewards, shaped afterwards, equal those the wrapper paid while it was played;
    the potential's hooks are not called (nothing is revised) and the wrapper's own episode goes on."""
    potential = TablePotential([-5.0, -4.0, -3.0, -2.0, -1.0])
    env = PotentialShaping(corridor(5), potential, gamma=0.9, shape_on=shape_on)
    obs, _ = env.reset()
    observations, raw, paid = [obs], [], []
    for action in (0, 1, 1, 0, 1, 1, 1):
        obs, reward, terminated, _, info = env.step(action)
        observations.append(obs)
        raw.append(info["raw_reward"])
        paid.append(reward)
    assert terminated
    calls = len(potential.observed)
    env.reset()
    env.step(1)
    held = env._z, env._phi
    shaped = env.shaped_rewards(np.stack(observations), np.array(raw), True)
    np.testing.assert_allclose(shaped, paid)
    assert len(potential.observed) == calls + 1 and (env._z, env._phi) == held


def test_a_relabelling_wrapper_returns_the_task_reward_and_shapes_sampled_transitions_as_it_would_pay(corridor):
    """With ``relabel`` the learner gets the task's reward; ``sampled_shaping`` of each transition is the F
    the shaping wrapper pays for it (every step, Φ = 0 after termination), and the exploration's replayed
    rewards stay unshaped."""
    potential = TablePotential([-5.0, -4.0, -3.0, -2.0, -1.0])
    paying = PotentialShaping(corridor(5), potential, gamma=0.9)
    relabelling = PotentialShaping(corridor(5), potential, gamma=0.9, relabel=True)
    observations, raw, paid, got, ended = [], [], [], [], []
    for env, out in ((paying, paid), (relabelling, got)):
        obs, _ = env.reset()
        for action in (0, 1, 1, 0, 1, 1, 1):
            if env is paying:
                observations.append(obs)
            obs, reward, terminated, _, info = env.step(action)
            out.append(reward)
            if env is paying:
                raw.append(info["raw_reward"])
                ended.append(terminated)
    assert ended[-1] and got == raw and paid != raw
    next_obs = np.stack([*observations[1:], np.array([4])])
    shaping = relabelling.sampled_shaping(np.stack(observations), next_obs, np.array(ended, dtype=np.float32))
    np.testing.assert_allclose(np.array(raw) + shaping, paid)
    np.testing.assert_array_equal(relabelling.shaped_rewards(np.stack([*observations, np.array([4])]),
                                                             np.array(raw), True), raw)
    with pytest.raises(ValueError, match="every-step"):
        PotentialShaping(corridor(5), potential, gamma=0.9, shape_on="abstract-change", relabel=True)


def test_the_potential_along_a_batch_is_its_value_at_each_observation():
    """:meth:`AMDPPotential.along` (vectorised over a uniform partition) equals Φ read state by state,
    inside, on and beyond the partition's bounds, plain and interpolated."""
    partition = UniformPartition((-1.0, 0.0), (1.0, 3.0), (4, 3), ("x", "y"))
    amdp = AMDP(12, np.array([0]), np.array([1]), np.array([-1.0]), np.zeros(12, bool), np.ones(12, bool))
    observations = np.random.default_rng(0).uniform(-1.5, 3.5, size=(200, 2)).astype(np.float32)
    observations[:3] = [[-1.0, 0.0], [1.0, 3.0], [-1.0000001, 2.9999]]
    for interpolate in (False, True):
        potential = AMDPPotential(partition, amdp, np.linspace(-7.0, 0.0, 12), gamma=1.0, reward_mode="step-penalty",
                                  unseen="worst", tol=1e-9, revise=False, interpolate=interpolate, scale=2.0)
        one_by_one = [potential.value_at(o, partition.index(o)) for o in observations]
        np.testing.assert_array_equal(potential.along(observations), one_by_one)
