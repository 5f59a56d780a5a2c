import gymnasium as gym
import numpy as np

from abshape_cli.agents.frame_replay import FrameReplay


class Counter(gym.Env):
    """Frames that say which step made them: frame k is filled with k; episodes of 5 steps."""

    observation_space = gym.spaces.Box(0, 255, (2, 2), np.uint8)
    action_space = gym.spaces.Discrete(3)

    def __init__(self):
        self.k = 0
        self.t = 0

    def reset(self, *, seed=None, options=None):
        self.k += 1
        self.t = 0
        return np.full((2, 2), self.k % 256, np.uint8), {}

    def step(self, action):
        self.k += 1
        self.t += 1
        return np.full((2, 2), self.k % 256, np.uint8), float(self.k), self.t == 5, False, {}


def test_rebuilt_stacks_equal_gymnasiums_frame_stack_and_each_frame_is_stored_once():
    env = gym.wrappers.FrameStackObservation(Counter(), 4)
    replay = FrameReplay(capacity=64, frame_shape=(2, 2), rng=np.random.default_rng(0))
    stored = {}
    for _ in range(6):
        obs, _ = env.reset()
        replay.start_episode(obs)
        done = False
        while not done:
            action = int(obs[-1, 0, 0]) % 3
            next_obs, reward, terminated, truncated, _ = env.step(action)
            replay.add(obs, action, reward, next_obs, terminated)
            stored[int(next_obs[-1, 0, 0])] = (obs.copy(), action, reward, next_obs.copy(), terminated)
            obs, done = next_obs, terminated or truncated
    assert replay.total == 6 * 6  # 6 frames per episode: the reset frame and 5 steps
    batch = replay.sample(200)
    for o, a, r, o2, t in zip(*batch):
        want = stored[int(o2[-1, 0, 0])]
        assert np.array_equal(o, want[0]) and a == want[1] and r == want[2]
        assert np.array_equal(o2, want[3]) and t == want[4]


def test_ring_overwrites_oldest_and_never_samples_a_broken_stack():
    replay = FrameReplay(capacity=10, frame_shape=(1,), rng=np.random.default_rng(1))
    replay.start_episode(np.array([[0]]))
    for k in range(1, 40):
        replay.add(None, 0, 0.0, np.array([[k]]), False)
    batch = replay.sample(500)
    newest = batch.next_obs[:, -1, 0]
    assert newest.min() >= 40 - 10 + 4 and newest.max() == 39
    assert (np.diff(batch.next_obs[..., 0], axis=1) == 1).all() and (batch.obs[:, -1, 0] == newest - 1).all()


def test_memory_per_100k_transitions():
    replay = FrameReplay(capacity=100_000, frame_shape=(96, 96), rng=np.random.default_rng(0))
    assert replay.frames.nbytes == 100_000 * 96 * 96
    assert replay.nbytes < 1.0e9  # 0.92 GB of frames + 2.5 MB of the rest
