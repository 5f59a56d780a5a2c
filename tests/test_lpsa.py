"""Chapter 5's stages so far: CarRacing rollouts (the VAE's data) and train-vae."""

import io

import gymnasium as gym
import numpy as np
import pytest
import torch

from abshape_cli import CODE_VERSION
from abshape_cli.abstraction.rollouts import CHOICES, PUSH, RolloutConfig, collect
from abshape_cli.abstraction.vae import ConvVAE, VAEConfig, train_vae, vae_loss
from abshape_cli.envs.car_racing import ACTIONS
from abshape_cli.envs.make import make_env
from cli_helpers import SMALL, STORE, assert_user_error, run_json
from registry import RunStore

CAR = "abshape/CarRacingDiscrete-v0"


def test_rollout_policy_favours_acceleration():
    gas = np.mean([ACTIONS[a][1] > 0 for a in CHOICES])
    brake = np.mean([ACTIONS[a][2] > 0 for a in CHOICES])
    steer = np.mean([ACTIONS[a][0] != 0 for a in CHOICES])
    assert (gas, brake, steer) == (0.4, 0.1, 0.4) and ACTIONS[PUSH].tolist() == [0.0, 1.0, 0.0]


def test_rollouts_start_on_random_tiles_and_keep_vae_frames():
    env = make_env(CAR, early_stop=False)
    result = collect(env, RolloutConfig(CAR, episodes=2, steps=5), seed=0)
    assert result.frames.shape == (10, 64, 64, 3) and result.frames.dtype == np.uint8
    assert result.episode.tolist() == [0] * 5 + [1] * 5
    # a random start tile puts the car elsewhere than tile 0
    env.reset(seed=0)
    at_zero = tuple(env.unwrapped.car.hull.position)
    env.reset(seed=0, options={"start_tile": 40})
    assert tuple(env.unwrapped.car.hull.position) != at_zero


def test_vae_shapes_and_loss():
    model = ConvVAE(latent=16)
    x = torch.rand(3, 3, 64, 64)
    recon, mu, logvar = model(x)
    assert recon.shape == x.shape and mu.shape == logvar.shape == (3, 16)
    loss, sse, kl = vae_loss(x, x, torch.zeros(3, 16), torch.zeros(3, 16))
    assert loss.item() == sse.item() == kl.item() == 0.0


def test_vae_learns_a_constant_frame():
    frames = np.full((64, 64, 64, 3), 128, dtype=np.uint8)
    result = train_vae(frames, VAEConfig(latent=8, batch_size=8, batches=60, learning_rate=1e-3, snapshots=(1,)),
                       seed=0)
    assert result.loss[-10:].mean() < 0.5 * result.loss[:5].mean()
    assert sorted(result.snapshots) == [1, 60] and result.snapshots[60].shape == (8, 64, 64, 3)


def test_explore_and_train_vae_from_the_cli(cli, tmp_path):
    explored = run_json(cli, "explore", "--env", CAR, "--episodes", "2")
    assert explored["summary"]["frames"] == 200
    vae = run_json(cli, "train-vae", "--explore", explored["id"], "--batches", "3", "--batch-size", "8",
                   "--latent", "8", "--snapshots", "2", "--device", "cpu")
    assert vae["status"] == "done" and vae["parents"] == [explored["id"]]
    code, out, _ = cli("runs", "show", vae["id"])
    for name in ("vae.pt", "loss.png", "reconstructions-2.png", "reconstructions-3.png"):
        assert name in out
    run_store = RunStore(tmp_path / STORE, code_version=CODE_VERSION)
    state = torch.load(io.BytesIO(run_store.read_artifact(vae["id"], "vae.pt")))
    assert state["mu.weight"].shape == (8, 1024)


# -- the agents ------------------------------------------------------------------------------------

DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no GPU"))]


@pytest.mark.parametrize("device", DEVICES)
def test_ground_network_learns_from_frame_replay(device):
    from abshape_cli.agents.dqn import DQNConfig, q_learner, update
    from abshape_cli.agents.frame_replay import FrameReplay
    from abshape_cli.agents.ground_network import ground_greedy_action

    learner = q_learner(0, 20, DQNConfig(batch_size=8), frames=True, device=device)
    replay = FrameReplay(64, (96, 96), np.random.default_rng(0))
    obs = np.zeros((4, 96, 96), np.uint8)
    replay.start_episode(obs)
    for k in range(20):
        next_obs = np.concatenate([obs[1:], np.full((1, 96, 96), k, np.uint8)])
        replay.add(obs, k % 20, 1.0, next_obs, k == 19)
        obs = next_obs
    cfg = DQNConfig(batch_size=8, learning_rate=1e-3)
    losses = [update(replay.sample(8), learner, cfg) for _ in range(60)]
    assert np.isfinite(losses).all() and np.mean(losses[-10:]) < 0.5 * np.mean(losses[:10])  # it fits the replay
    assert 0 <= ground_greedy_action(learner.online_params, obs) < 20


def test_latent_shaping_adds_the_discounted_difference_of_abstract_values():
    from abshape_cli.shaping.latent import LatentShaping

    class Frames(gym.Env):
        observation_space = gym.spaces.Box(0, 255, (96, 96, 3), np.uint8)
        action_space = gym.spaces.Discrete(2)

        def reset(self, *, seed=None, options=None):
            self.t = 0
            return np.zeros((96, 96, 3), np.uint8), {}

        def step(self, action):
            self.t += 1
            return np.full((96, 96, 3), 60 * self.t, np.uint8), -0.1, self.t == 3, False, {}

    class Encoder:  # latent = the frame's mean brightness, twice
        latent = 2

        def __call__(self, frame):
            return np.full(2, frame.mean() / 255, np.float32)

    weights = [np.ones((3, 8), np.float32), np.zeros(3, np.float32)]  # Q = sum of the stacked latents
    env = LatentShaping(Frames(), Encoder(), weights, gamma=0.9, omega=2.0)
    env.reset()
    phis = [0.0]
    for t in (1, 2):
        _, reward, _, _, info = env.step(0)
        latents = [0, 0, 0, 60 / 255] if t == 1 else [0, 0, 60 / 255, 120 / 255]
        phis.append(2 * sum(latents))
        assert info["raw_reward"] == -0.1
        assert info["shaping"] == pytest.approx(2.0 * (0.9 * phis[-1] - phis[-2]), rel=1e-5)
    _, _, terminated, _, info = env.step(0)
    assert terminated and info["shaping"] == pytest.approx(2.0 * (0.0 - phis[-1]), rel=1e-5)  # Φ(terminal) = 0


def test_abstract_lpsa_and_dqn_train_from_the_cli(cli):
    explored = run_json(cli, "explore", "--env", CAR, "--episodes", "1")
    vae = run_json(cli, "train-vae", "--explore", explored["id"], "--batches", "2", "--batch-size", "8",
                   "--snapshots", "1", "--device", "cpu")
    [lpsa] = run_json(cli, "train", "--method", "lpsa", "--env", CAR, "--vae", vae["id"][:8], "--episodes", "2",
                      "--abstract-episodes", "3")
    [abstract] = run_json(cli, "train", "--method", "abstract", "--env", CAR, "--vae", vae["id"], "--episodes", "3")
    assert abstract["reused"] and lpsa["parents"] == [abstract["id"]] and abstract["parents"] == [vae["id"]]
    assert lpsa["config"]["omega"] == 2.5e-3 and lpsa["summary"]["episodes"] == 2
    [dqn] = run_json(cli, "train", "--method", "dqn", "--env", CAR, "--episodes", "2", "--device", "cpu")
    assert dqn["parents"] == [] and dqn["config"]["ground"]["learning_rate"] == 4e-4
    # --device auto (the default) is resolved before the run is recorded; the abstract agent has none
    assert dqn["config"]["device"] == lpsa["config"]["device"] == "cpu" and "device" not in abstract["config"]
    code, out, err = cli("plot", "--env", CAR, "--window", "2", "--out", "fig510")
    assert code == 0 and "steps-per-second" in out, err
    # the Python API shapes a CarRacing of one's own with that abstract agent
    import gymnasium as gym

    import abshape_cli as abshape

    env = abshape.lpsa_shaped(gym.make(CAR), abstract["id"], store="abshape-runs")
    env.reset(seed=0)
    _, reward, *_, info = env.step(0)
    assert reward == pytest.approx(info["raw_reward"] + info["shaping"]) and info["shaping"] != 0.0


@pytest.mark.parametrize("args, message", [
    (["train-vae", "--explore", "deadbeef"], "does not exist"),
    (["train-vae", "--explore", "UPSA", "--batches", "0"], "vae.batches must be between 1"),
    (["train-vae", "--explore", "UPSA"], "has no frames"),
    (["train-vae", "--explore", "UPSA", "--device", "tpu"], "device"),
    (["explore", "--env", CAR, "--partitions", "5,5"], "--partitions does not apply"),
    (["train", "--method", "lpsa", "--env", CAR], "needs --vae"),
    (["train", "--method", "abstract", "--env", CAR, "--vae", "UPSA"], "not a vae stage"),
    (["train", "--method", "upsa", "--env", CAR], "does not train on"),
    (["train", "--method", "lpsa", "--env", "MountainCar-v0"], "does not train on"),
    (["train", "--method", "lpsa", "--env", CAR, "--profile", "huge"], "unknown profile"),
    (["train", "--method", "dqn", "--env", CAR, "--device", "tpu"], "device"),
    (["train", "--method", "dqn", "--env", "MountainCar-v0", "--device", "cuda"], "--device does not apply"),
])
def test_chapter5_bad_input_is_one_line_exit_2_and_store_unchanged(cli, tmp_path, args, message):
    upsa = run_json(cli, "explore", *SMALL, "--episodes", "2")
    assert_user_error(cli, tmp_path / STORE, [upsa["id"] if a == "UPSA" else a for a in args], message)
