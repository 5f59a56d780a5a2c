"""Chapter 5's stages so far: CarRacing rollouts (the VAE's data) and train-vae."""

import io

import numpy as np
import pytest
import torch

from abshape_cli import CODE_VERSION
from abshape_cli.car_racing import ACTIONS
from abshape_cli.envs import make_env
from abshape_cli.rollouts import CHOICES, PUSH, RolloutConfig, collect
from abshape_cli.vae import ConvVAE, VAEConfig, train_vae, vae_loss
from cli_helpers import SMALL, STORE, run_json, store_state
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
    state = torch.load(io.BytesIO(RunStore(tmp_path / STORE, code_version=CODE_VERSION).read_artifact(vae["id"], "vae.pt")))
    assert state["mu.weight"].shape == (8, 1024)


@pytest.mark.parametrize("args, message", [
    (["train-vae", "--explore", "deadbeef"], "does not exist"),
    (["train-vae", "--explore", "UPSA", "--batches", "0"], "VAE batches"),
    (["train-vae", "--explore", "UPSA"], "has no frames"),
    (["train-vae", "--explore", "UPSA", "--device", "tpu"], "device"),
    (["explore", "--env", CAR, "--partitions", "5,5"], "only --episodes"),
])
def test_vae_bad_input_is_one_line_exit_2_and_store_unchanged(cli, tmp_path, args, message):
    upsa = run_json(cli, "explore", *SMALL, "--episodes", "2")
    args = [upsa["id"] if a == "UPSA" else a for a in args]
    before = store_state(tmp_path / STORE)
    code, out, err = cli(*args)
    assert code == 2 and err.startswith("error:") and message in err and len(err.strip().splitlines()) == 1, err
    assert store_state(tmp_path / STORE) == before
