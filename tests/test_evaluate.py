"""``abshape evaluate`` and ``abshape.load_agent``: every method's stored training back as a greedy policy on
the observations it learnt from, its episodes stored as an ``evaluate`` stage, and a video of them."""

import numpy as np
import pytest

import abshape_cli as abshape
from abshape_cli.agents.dqn import eval_seed
from cli_helpers import SMALL, STORE, assert_user_error, run_json

CAR = "abshape/CarRacingDiscrete-v0"
FLAG = "abshape/FlagCollection-Standard-v0"
TINY_VAE = ["--set", "rollouts.episodes=2", "--set", "rollouts.steps=10", "--set", "vae.batches=2",
            "--set", "vae.batch_size=8", "--set", "vae.snapshots=1", "--set", "vae.latent=8", "--set", "device=cpu"]
TINY_WM = ["--env", CAR, "--set", "mdn.steps=3", "--set", "mdn.batch_size=4", "--set", "mdn.hidden=16",
           "--set", "controller.max_steps=5", "--generations", "2", "--population", "3", "--episodes-per-member", "1",
           "--set", "controller.mean_episodes=1"]


def _evaluated(cli, train: dict, *args) -> dict:
    record = run_json(cli, "evaluate", train["id"][:8], "--episodes", "2", *args)
    assert record["kind"] == "evaluate" and record["parents"] == [train["id"]] and record["status"] == "done"
    assert len(record["returns"]) == 2 and record["summary"]["mean_return"] == pytest.approx(np.mean(record["returns"]))
    return record


def test_a_dqn_evaluates_as_its_own_final_evaluation_did(cli):
    """Trained exactly ``eval_every`` episodes, the run's last greedy evaluation used the final weights: the
    loaded agent, evaluated from that evaluation's seed, scores the same."""
    [run] = run_json(cli, "train", "--method", "dqn", "--env", "CartPole-v1", "--episodes", "10")
    seed = eval_seed(0, 10)
    record = run_json(cli, "evaluate", run["id"], "--episodes", "5", "--seed", str(seed))
    assert record["summary"]["mean_return"] == pytest.approx(run["summary"]["final_eval_return"])
    again = run_json(cli, "evaluate", run["id"], "--episodes", "5", "--seed", str(seed))
    assert again["reused"] and again["id"] == record["id"] and again["returns"] == record["returns"]
    agent = abshape.load_agent(run["id"][:8], store=STORE)
    env = agent.make_env()
    obs, _ = env.reset(seed=0)
    assert agent.env_id == "CartPole-v1" and agent.method == "dqn" and agent.policy(obs) in (0, 1)
    # the stored evaluation is no training run: the figures and their statistics leave it out
    answer = run_json(cli, "plot", "--out", "f", "--window", "1", "--stats")
    assert [g["runs"] for g in answer["groups"]] == [[run["id"]]]
    listed = run_json(cli, "runs", "list", "--kind", "evaluate")
    assert [r["id"] for r in listed] == [record["id"]] and listed[0]["env"] == "CartPole-v1"


def test_every_control_method_loads_and_evaluates(cli):
    common = ["--env", "MountainCar-v0", "--episodes", "1", "--explore-episodes", "2", *SMALL]
    for method in ("dqn", "upsa", "mrl"):
        given = {"dqn": common[:4], "upsa": [*common, "--allow-flat-potential"],
                 "mrl": [*common[:4], "--partitions", "10,10"]}
        [run] = run_json(cli, "train", "--method", method, *given[method])
        record = _evaluated(cli, run)
        assert record["summary"]["env_steps"] == sum(record["lengths"])
        assert all(r == -200.0 for r in record["returns"]) or method != "dqn"  # an untrained car stays below
    sb3 = ["--env", "MountainCar-v0", "--set", "sb3.n_timesteps=400", "--set", "sb3.net_arch=16"]
    [plain] = run_json(cli, "train", "--method", "sb3dqn", *sb3)
    [shaped] = run_json(cli, "train", "--method", "sb3upsa", *sb3, "--explore-episodes", "2", *SMALL,
                        "--set", "solve.gamma=0.98", "--allow-flat-potential")
    for run in (plain, shaped):
        _evaluated(cli, run)
    # SB3's q_net, as SB3 acts: the loaded policy is the model's greedy action
    agent = abshape.load_agent(plain["id"], store=STORE)
    obs, _ = agent.make_env().reset(seed=3)
    assert agent.policy(obs) in (0, 1, 2)


def test_q_lambda_loads_its_table_and_map(cli):
    [run] = run_json(cli, "train", "--method", "qlambda", "--env", FLAG, "--tiling", "7", "--episodes", "3")
    record = _evaluated(cli, run, "--seed", "5")
    assert record["config"]["eval_seed"] == 5
    assert run_json(cli, "evaluate", run["id"], "--episodes", "2", "--seed", "5")["returns"] == record["returns"]


def test_car_racing_agents_load_with_their_pipelines(cli, tmp_path):
    explored = run_json(cli, "explore", "--env", CAR, "--episodes", "1")
    vae = run_json(cli, "train-vae", "--explore", explored["id"], "--batches", "2", "--batch-size", "8",
                   "--snapshots", "1", "--device", "cpu")
    [lpsa] = run_json(cli, "train", "--method", "lpsa", "--env", CAR, "--vae", vae["id"], "--episodes", "1",
                      "--abstract-episodes", "1")
    [abstract] = run_json(cli, "train", "--method", "abstract", "--env", CAR, "--vae", vae["id"], "--episodes", "1")
    [dqn] = run_json(cli, "train", "--method", "dqn", "--env", CAR, "--episodes", "1", "--device", "cpu")
    for run in (lpsa, abstract, dqn):
        record = run_json(cli, "evaluate", run["id"], "--episodes", "1")
        assert record["parents"] == [run["id"]] and len(record["returns"]) == 1
    agent = abshape.load_agent(abstract["id"], store=STORE)
    obs, _ = agent.make_env().reset(seed=0)
    assert obs.shape == (4 * 32,) or obs.ndim == 1  # the stacked latents
    ground = abshape.load_agent(lpsa["id"], store=STORE)
    frames, _ = ground.make_env().reset(seed=0)
    assert frames.shape == (4, 96, 96) and ground.policy(frames) in range(20)


def test_world_models_plays_its_controller_with_its_memory(cli, tmp_path):
    [run] = run_json(cli, "train", "--method", "worldmodels", *TINY_WM, *TINY_VAE)
    record = run_json(cli, "evaluate", run["id"], "--episodes", "2", "--video", "wm.gif")
    assert all(length <= 5 for length in record["lengths"])  # controller.max_steps, as it was trained
    from PIL import Image

    with Image.open(tmp_path / "wm.gif") as gif:
        assert 1 <= gif.n_frames <= record["lengths"][0] + 1  # the reset's frame and one per step, repeats merged


def test_videos_are_files_a_player_opens_and_change_no_episode(cli, tmp_path):
    [run] = run_json(cli, "train", "--method", "dqn", "--env", "CartPole-v1", "--episodes", "2")
    plain = run_json(cli, "evaluate", run["id"], "--episodes", "3")
    gif = run_json(cli, "evaluate", run["id"], "--episodes", "3", "--video", "cart.gif", "--video-episodes", "2")
    assert gif["returns"] == plain["returns"] and gif["id"] == plain["id"]
    from PIL import Image

    with Image.open(tmp_path / "cart.gif") as image:  # identical frames are merged, their durations summed
        assert image.format == "GIF" and 1 < image.n_frames <= sum(gif["lengths"][:2]) + 2
        shown = 0
        for k in range(image.n_frames):
            image.seek(k)
            shown += image.info["duration"]
        assert shown == (sum(gif["lengths"][:2]) + 2) * round(1000 / 50)  # CartPole renders at 50 fps
    imageio = pytest.importorskip("imageio.v2")
    pytest.importorskip("imageio_ffmpeg")
    run_json(cli, "evaluate", run["id"], "--episodes", "3", "--video", "cart.mp4")
    assert (tmp_path / "cart.mp4").read_bytes()[4:8] == b"ftyp"  # an MP4 container
    with imageio.get_reader(tmp_path / "cart.mp4") as reader:
        assert reader.count_frames() == plain["lengths"][0] + 1 and reader.get_data(0).shape == (400, 600, 3)


@pytest.mark.parametrize("args, message", [
    (["--episodes", "0"], "--episodes must be at least 1"),
    (["--video", "out.avi"], "--video out.avi: write a .mp4 or a .gif file"),
    (["--video", "nowhere/out.gif"], "no folder nowhere"),
    (["--video-episodes", "2"], "add --video"),
    (["--video", "v.gif", "--video-episodes", "9"], "--video-episodes must be between 1 and --episodes"),
])
def test_evaluate_mistakes_are_one_line_errors(cli, tmp_path, args, message):
    [run] = run_json(cli, "train", "--method", "dqn", "--env", "CartPole-v1", "--episodes", "1")
    assert_user_error(cli, tmp_path / STORE, ["evaluate", run["id"], "--episodes", "2", *args], message)


def test_evaluate_names_a_training_stage(cli, tmp_path):
    explored = run_json(cli, "explore", *SMALL, "--episodes", "2")
    assert_user_error(cli, tmp_path / STORE, ["evaluate", explored["id"]], "not a train stage")
    assert_user_error(cli, tmp_path / STORE, ["evaluate", "deadbeef"], "deadbeef")
    assert_user_error(cli, tmp_path / "elsewhere", ["evaluate", "deadbeef", "--store", "elsewhere"], "no run store")
