"""World Models: M, the MDN-RNN, and C, the linear controller trained by CMA-ES."""

from __future__ import annotations

import os
import time

import gymnasium as gym
import numpy as np
import pytest
import torch

import abshape_cli  # noqa: F401  (registers abshape/CarRacingDiscrete-v0)
from abshape_cli.abstraction.mdn_rnn import (
    MDNRNN,
    Mixture,
    Windows,
    encode_frames,
    hidden_state,
    initial_hidden,
    nll,
    split_episodes,
    train_mdn_rnn,
)
from abshape_cli.abstraction.vae import ConvVAE
from abshape_cli.agents.world_models import (
    EpisodeEvaluator,
    controller_action,
    controller_size,
    failed_episode,
    fitness,
    rollout_return,
    train_controller,
)
from abshape_cli.config import ControllerConfig, MDNRNNConfig
from abshape_cli.envs.car_racing import ACTIONS, PEDALS, STEER, vae_frame
from abshape_cli.errors import ConfigError
from abshape_cli.shaping.latent import LatentEncoder

CAR = "abshape/CarRacingDiscrete-v0"


# -- M -----------------------------------------------------------------------------------------------

def drift_episodes(n: int, steps: int, latent: int = 2, seed: int = 0) -> tuple[list, list]:
    """z_{t+1} = z_t + D[a_t] + 0.05·noise, with a fixed drift D per action: learnable from (z_t, a_t)."""
    rng = np.random.default_rng(seed)
    drift = rng.uniform(-0.5, 0.5, (len(ACTIONS), latent))
    latents, actions = [], []
    for _ in range(n):
        a = rng.integers(len(ACTIONS), size=steps)
        z = np.zeros((steps, latent))
        z[0] = rng.normal(size=latent)
        for t in range(steps - 1):
            z[t + 1] = np.clip(z[t] + drift[a[t]] + 0.05 * rng.normal(size=latent), -3, 3)
        latents.append(z.astype(np.float32))
        actions.append(a)
    return latents, actions


def test_mdn_nll_falls_on_a_learnable_sequence(one_thread):
    latents, actions = drift_episodes(20, 30)
    cfg = MDNRNNConfig(hidden=32, mixtures=2, sequence_length=16, batch_size=16, learning_rate=1e-2, steps=150)
    result = train_mdn_rnn(latents, actions, cfg, seed=0)
    assert result.loss.shape == result.seconds.shape == (150,)
    first, last = result.loss[:10].mean(), result.loss[-10:].mean()
    # from ~N(0, 1)-like guesses (> 1 nat) to a sharp prediction of the drift (noise σ 0.05: −1.6 nats at best)
    assert first > 1.0 and last < first - 1.5, (first, last)
    again = train_mdn_rnn(latents, actions, cfg, seed=0)
    assert np.array_equal(again.loss, result.loss)  # seeded: the same curve


def test_mdn_step_by_step_matches_the_sequence_and_rebuilds_from_weights():
    torch.manual_seed(0)
    model = MDNRNN(latent=3, hidden=8, mixtures=2)
    rebuilt = MDNRNN.from_weights(model.state_dict())
    assert (rebuilt.latent, rebuilt.hidden, rebuilt.mixtures) == (3, 8, 2)
    z = np.random.default_rng(0).normal(size=(5, 3)).astype(np.float32)
    a = np.array([0, 19, 4, 4, 7])
    with torch.no_grad():
        mixture, h_seq, _ = model(torch.as_tensor(z)[None], torch.as_tensor(a)[None])
    assert mixture.mu.shape == (1, 5, 3, 2) and torch.allclose(mixture.log_pi.exp().sum(-1), torch.ones(1, 5, 3))
    h, state = initial_hidden(rebuilt), None
    assert not h.any()
    for t in range(5):
        h, state = hidden_state(rebuilt, z[t], int(a[t]), state)
        np.testing.assert_allclose(h, h_seq[0, t].numpy(), atol=1e-6)


def test_windows_mask_short_episodes_and_never_cross_episodes():
    latents = [np.arange(4, dtype=np.float32)[:, None], np.arange(100, 140, dtype=np.float32)[:, None],
               np.zeros((1, 1), np.float32)]  # a one-step episode has no transition: dropped
    actions = [np.zeros(4, int), np.ones(40, int), np.zeros(1, int)]
    data = Windows(latents, actions, length=8)
    z, a, target, mask = data.sample(np.random.default_rng(0), 200)
    assert z.shape == (200, 8, 1) and mask.shape == (200, 8)
    short = z[:, 0, 0] < 100
    assert (mask[short].sum(1) == 3).all() and (mask[~short].sum(1) == 8).all()
    real = mask.bool()
    assert torch.equal(target[real], z[real] + 1)  # the next frame of the same episode, always
    assert short.float().mean() < 0.2  # windows drawn per transition: 3 of 42


def test_nll_of_a_standard_normal_at_its_mean():
    zeros = torch.zeros(2, 3, 4, 1)
    mixture = Mixture(log_pi=zeros, mu=zeros, log_sigma=zeros)
    assert nll(mixture, torch.zeros(2, 3, 4)).item() == pytest.approx(0.5 * np.log(2 * np.pi))
    mask = torch.tensor([[1.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    far = torch.zeros(2, 3, 4)
    far[:, 2] = 10.0  # only on masked-out steps
    assert nll(mixture, far, mask).item() == pytest.approx(0.5 * np.log(2 * np.pi))


# -- C and CMA-ES ------------------------------------------------------------------------------------

def test_controller_quantises_to_the_nearest_discrete_action():
    n_in = 4
    size = controller_size(2, 2)
    assert size == (2 + 2 + 1) * 3

    def action_for(bias: tuple[float, float, float]) -> tuple:
        params = np.zeros(size)
        params[3 * n_in:] = bias
        return tuple(ACTIONS[controller_action(params, np.zeros(2), np.zeros(2))])

    assert action_for((0, 0, 0)) == (0.0, 0.5, 0.0)  # tanh 0 → straight, half gas, no brake
    assert action_for((9, 9, -9)) == (1.0, 1.0, 0.0)  # full right, full gas
    assert action_for((-9, -9, 9)) == (-1.0, 0.0, 0.8)  # full left, brake
    assert action_for((0.3, -9, -9)) == (0.5, 0.0, 0.0)  # tanh 0.3 = 0.29 → steer 0.5, coast
    assert {controller_action(np.random.default_rng(i).normal(size=size), np.ones(2), np.ones(2))
            for i in range(200)} <= set(range(len(STEER) * len(PEDALS)))


TARGET = np.random.default_rng(7).normal(size=(3, 4))


def linear_fit(params: np.ndarray, seed: int) -> float:
    """A toy "episode": −mean ‖W x − W* x‖² over inputs drawn from the seed; optimum W = W* (12 numbers)."""
    x = np.random.default_rng(seed).normal(size=(4, 16))
    return -float(((params.reshape(3, 4) @ x - TARGET @ x) ** 2).mean())


def test_cma_finds_a_linear_controller_with_a_known_optimum():
    cfg = ControllerConfig(generations=120, population=12, episodes_per_member=2, sigma0=0.5, mean_episodes=1)
    result = train_controller(linear_fit, 12, cfg, seed=0)
    assert np.abs(result.mean.reshape(3, 4) - TARGET).max() < 0.05
    assert np.abs(result.best.reshape(3, 4) - TARGET).max() < 0.1
    g = result.generations
    assert g.best.shape == (120,) and g.cma_mean[-1] > -1e-3 > g.cma_mean[0]  # fitness rose to the optimum 0
    assert g.episodes[-1] == 120 * (12 * 2 + 1) and (g.failures == 0).all()
    assert result.member_returns.shape == (120, 12, 2) and result.mean_returns.shape == (120, 1)


def test_same_seed_same_generation_zero():
    cfg = ControllerConfig(generations=1, population=6, episodes_per_member=2, mean_episodes=0)

    def run(seed: int) -> tuple[list, np.ndarray]:
        seen: list = []

        def evaluate(params, track):
            seen.append((params.copy(), track))
            return linear_fit(params, track)

        return seen, train_controller(evaluate, 12, cfg, seed=seed).member_returns[0]

    (a, ra), (b, rb), (c, _) = run(3), run(3), run(4)
    assert len(a) == 12 and all(np.array_equal(x, y) and s == t for (x, s), (y, t) in zip(a, b))
    assert np.array_equal(ra, rb)
    assert a[0][1] == a[2][1] and a[0][1] != a[1][1]  # members share the generation's tracks, 2 of them
    assert not np.array_equal(a[0][0], c[0][0]) and a[0][1] != c[0][1]


def test_resumed_run_continues_exactly():
    cfg = ControllerConfig(generations=6, population=8, episodes_per_member=2, mean_episodes=2)
    states: dict[int, bytes] = {}
    whole = train_controller(linear_fit, 12, cfg, seed=1,
                             on_generation=lambda g, state: states.__setitem__(g.generation, state()))
    assert sorted(states) == list(range(6))
    first = train_controller(linear_fit, 12, ControllerConfig(**{**cfg.__dict__, "generations": 3}), seed=1)
    for state in (first.state, states[2]):
        resumed = train_controller(linear_fit, 12, cfg, seed=1, state=state)
        for name in ("best", "mean", "cma_mean", "failures", "sigma", "episodes", "env_steps"):
            np.testing.assert_array_equal(getattr(resumed.generations, name), getattr(whole.generations, name))
        np.testing.assert_array_equal(resumed.member_returns, whole.member_returns)
        np.testing.assert_array_equal(resumed.mean, whole.mean)
        np.testing.assert_array_equal(resumed.best, whole.best)
    with pytest.raises(ConfigError):  # another population is another run
        train_controller(linear_fit, 12, ControllerConfig(**{**cfg.__dict__, "population": 10}), seed=1,
                         state=first.state)


def test_a_failing_or_stalled_member_scores_worst():
    def flaky(params, seed):
        if params[0] > 0.1:
            raise RuntimeError("the physics blew up")
        if params[0] < -0.1:
            time.sleep(30)  # stalls: the timeout ends it
        return linear_fit(params, seed)

    cfg = ControllerConfig(generations=2, population=16, episodes_per_member=1, mean_episodes=1,
                           episode_timeout_s=0.2)
    records = []
    t0 = time.perf_counter()
    result = train_controller(flaky, 12, cfg, seed=0, on_generation=lambda g, state: records.append(g))
    assert time.perf_counter() - t0 < 10
    for g in records:
        failed = np.isnan(g.member_returns[:, 0])
        assert failed.sum() == g.failures < 16 and len(g.errors) == g.failures
        assert g.best == np.nanmax(g.member_returns) and np.isfinite(g.cma_mean)  # the mean is 0: it runs
    errors = [e for g in records for e in g.errors]
    assert any("physics blew up" in e for e in errors) and any("EpisodeTimeout" in e for e in errors)
    assert np.isfinite(result.best_score)
    assert fitness(np.array([1.0, np.nan, 3.0])) == [-1.0, 0.0, -3.0]  # NaN ranks just below the worst
    assert fitness(np.array([np.nan, np.nan])) == [0.0, 0.0]


# -- on CarRacing ------------------------------------------------------------------------------------

def tiny_models(latent: int = 8) -> tuple[dict, dict]:
    torch.manual_seed(0)
    return ConvVAE(latent).state_dict(), MDNRNN(latent, hidden=16, mixtures=2).state_dict()


def test_stored_frames_encode_as_the_live_encoder_does():
    vae, _ = tiny_models()
    raw = np.random.default_rng(0).integers(0, 256, (5, 96, 96, 3), dtype=np.uint8)
    model = ConvVAE(8)
    model.load_state_dict(vae)
    latents = encode_frames(model, vae_frame(raw), batch=2)
    live = LatentEncoder(vae, 8)
    np.testing.assert_allclose(latents, np.stack([live(frame) for frame in raw]), atol=1e-5)
    parts = split_episodes(latents, np.array([0, 0, 1, 1, 1]))
    assert [len(p) for p in parts] == [2, 3] and np.array_equal(parts[1], latents[2:])


def test_rollout_return_plays_a_short_car_racing_episode(one_thread):
    vae, mdn_weights = tiny_models()
    env = gym.make(CAR, early_stop=False)
    encoder, mdn = LatentEncoder(vae, 8), MDNRNN.from_weights(mdn_weights)
    params = np.random.default_rng(0).normal(scale=0.1, size=controller_size(8, 16))
    first = rollout_return(env, encoder, mdn, params, seed=5, max_steps=6)
    assert isinstance(first, float) and first == rollout_return(env, encoder, mdn, params, seed=5, max_steps=6)
    # the evaluator keeps only the encoder's weights and gives the same return, and the steps
    evaluator = EpisodeEvaluator(vae, 8, mdn_weights, max_steps=6)
    assert not any(k.startswith(("decoder", "expand")) for k in evaluator.encoder_weights)
    assert evaluator(params, 5) == (first, 6)


def test_controller_generation_on_car_racing_in_worker_processes(one_thread):
    vae, mdn_weights = tiny_models()
    evaluator = EpisodeEvaluator(vae, 8, mdn_weights, max_steps=3)
    cfg = ControllerConfig(generations=1, population=2, episodes_per_member=1, mean_episodes=1)
    n = controller_size(8, 16)
    here = train_controller(evaluator, n, cfg, seed=0)
    # each episode a task of a worker process, the evaluator sent with it (as train --jobs N does)
    from abshape_cli.executors import PoolExecutor, TaskMap

    tasks = TaskMap(lambda: PoolExecutor(1), failed_episode)
    pooled = train_controller(evaluator, n, cfg, seed=0, map_fn=tasks)
    tasks.close()
    np.testing.assert_array_equal(pooled.member_returns, here.member_returns)
    np.testing.assert_array_equal(pooled.mean_returns, here.mean_returns)
    assert pooled.generations.env_steps.tolist() == here.generations.env_steps.tolist() == [3 * 3]


# -- the population on an executor -------------------------------------------------------------------

def _fail_on_negative(x: int) -> int:
    if x < 0:
        raise ValueError("negative")
    return 2 * x


def _die_once(item: tuple[str, int]) -> int:
    """Kills its worker process the first time it runs (a marker file says it already has)."""
    marker, x = item
    if x == 1 and not os.path.exists(marker):
        open(marker, "w").close()
        os._exit(1)
    return x


def _stall(x: int) -> int:
    if x == 1:
        time.sleep(60)
    return x


def test_task_map_keeps_order_and_scores_a_task_that_keeps_failing():
    from abshape_cli.executors import InlineExecutor, TaskMap

    starts = []
    tasks = TaskMap(lambda: starts.append(1) or InlineExecutor(), lambda error: f"failed: {error}")
    assert tasks(_fail_on_negative, [3, -1, 2]) == [6, "failed: negative", 4]
    assert len(starts) == 2  # the failed task ran again, once, on a fresh executor


def test_task_map_retries_a_crashed_worker_and_never_waits_on_a_stalled_one(tmp_path):
    from abshape_cli.executors import PoolExecutor, TaskMap

    tasks = TaskMap(lambda: PoolExecutor(2), lambda error: type(error).__name__)
    marker = str(tmp_path / "died")
    assert tasks(_die_once, [(marker, 0), (marker, 1), (marker, 2)]) == [0, 1, 2]  # the pool broke, then the retry
    pool = PoolExecutor(2)
    assert TaskMap(lambda: pool, str)(_stall, [0, 2, 0, 2]) == [0, 2, 0, 2]  # both workers up (spawned, imported)
    stalled = TaskMap(lambda: pool, lambda error: type(error).__name__, task_timeout_s=3.0, retries=0)
    t0 = time.perf_counter()
    assert stalled(_stall, [0, 1, 2]) == [0, "TimeoutError", 2]
    assert time.perf_counter() - t0 < 30  # 3 s after the last task came back
    tasks.close()


# -- the stages: rollouts with actions, the mdn-rnn stage, train --method worldmodels -------------------

def test_rollouts_record_the_action_taken_on_each_frame():
    from abshape_cli.abstraction.rollouts import collect
    from abshape_cli.config import RolloutConfig

    result = collect(gym.make(CAR, early_stop=False), RolloutConfig(CAR, episodes=2, steps=9, refresh=3), seed=0)
    assert result.action.shape == result.episode.shape == (len(result.frames),) == (18,)
    assert result.action.min() >= 0 and result.action.max() < len(ACTIONS)
    assert len(set(result.action[:3])) == 1  # the first refresh steps push straight on


def test_a_world_models_run_resumes_from_its_last_generation(one_thread):
    from abshape_cli.agents.checkpoint import Checkpoint, decode
    from abshape_cli.config import override
    from abshape_cli.pipeline.records import LatentModel, MemoryModel, Upstream
    from abshape_cli.pipeline.training import train_world_models
    from abshape_cli.presets import lpsa_preset

    vae, mdn_weights = tiny_models()
    upstream = Upstream(vae=LatentModel("v", vae, 8), mdn=MemoryModel("m", mdn_weights))
    preset = lpsa_preset("small")
    preset = override(preset, controller=override(preset.controller, generations=3, population=2,
                                                  episodes_per_member=1, mean_episodes=1, max_steps=3))
    whole = train_world_models(preset, 0, upstream, None)
    saved: list[tuple[bytes, dict]] = []

    def crash_after_two(data: bytes, progress: dict) -> None:
        saved.append((data, progress))
        if len(saved) == 2:
            raise KeyboardInterrupt  # as if the run were stopped after its second generation

    with pytest.raises(KeyboardInterrupt):
        train_world_models(preset, 0, upstream, None, Checkpoint(None, crash_after_two, every_s=0))
    assert [progress for _, progress in saved] == [{"episode": 1, "episodes": 3}, {"episode": 2, "episodes": 3}]
    state = decode(saved[-1][0], "the checkpoint")
    assert state["generation"] == 1 and isinstance(state["cma"], bytes)
    later: list[dict] = []
    again = train_world_models(preset, 0, upstream, None,
                               Checkpoint(state, lambda data, progress: later.append(progress), every_s=0))
    assert later == [{"episode": 3, "episodes": 3}]  # only the generation left was played
    untimed = [[m for m in run.metrics if m["key"] != "generation_time_s"] for run in (again, whole)]
    assert untimed[0] == untimed[1]  # every episode's return and generation's score, in order
    assert again.artifacts["controller.npz"] == whole.artifacts["controller.npz"]
    assert again.summary["episodes"] == whole.summary["episodes"] == 3 * 3


TINY_VAE = ["--set", "rollouts.episodes=2", "--set", "rollouts.steps=10", "--set", "vae.batches=2",
            "--set", "vae.batch_size=8", "--set", "vae.snapshots=1", "--set", "vae.latent=8", "--set", "device=cpu"]
TINY_WM = ["--env", CAR, "--set", "mdn.steps=3", "--set", "mdn.batch_size=4", "--set", "mdn.hidden=16",
           "--set", "controller.max_steps=5", "--generations", "2", "--population", "3", "--episodes-per-member", "1",
           "--set", "controller.mean_episodes=1"]


def test_train_worldmodels_from_the_cli(cli, tmp_path):
    from cli_helpers import STORE, assert_user_error, run_json

    [run] = run_json(cli, "train", "--method", "worldmodels", *TINY_WM, *TINY_VAE)
    assert run["summary"]["generations"] == 2 and run["summary"]["episodes"] == 2 * (3 + 1)
    assert run["summary"]["parameters"] == (8 + 16 + 1) * 3 and run["config"]["controller"]["population"] == 3
    stages = {r["kind"]: r for r in run_json(cli, "runs", "list")}
    assert set(stages) == {"explore", "vae", "mdn-rnn", "train"}
    assert run["parents"] == [stages["mdn-rnn"]["id"]] and stages["mdn-rnn"]["parents"] == [stages["vae"]["id"]]
    shown = run_json(cli, "runs", "show", run["id"])
    assert {"controller.npz", "cma_state.pkl"} <= {a["name"] for a in shown["artifacts"]}
    # the same run on 2 worker processes: the same episodes, the same scores; --vae reuses the upstream
    [pooled] = run_json(cli, "train", "--method", "worldmodels", *TINY_WM, "--vae", stages["vae"]["id"][:8],
                        "--jobs", "2", "--force")
    assert pooled["id"] == run["id"] and pooled["summary"]["best_score"] == run["summary"]["best_score"]
    assert pooled["summary"]["final_cma_mean"] == run["summary"]["final_cma_mean"]
    code, out, err = cli("plot", "--env", CAR, "--out", "fig510")
    assert code == 0 and "steps-per-second" in out, err
    root = tmp_path / STORE
    for args, message in (
            (["--population", "1"], "controller.population must be between 2"),
            (["--episodes", "5"], "--episodes does not apply to --method worldmodels"),
            (["--generations", "0"], "controller.generations must be between 1"),
            (["--vae", stages["vae"]["id"]], "--set rollouts.episodes contradicts --vae"),
            (["--vae", stages["vae"]["id"], "--explore", stages["explore"]["id"]], "give --vae or --explore"),
            (["--abstract-episodes", "3"], "its options there are: --device, --vae, --profile, --generations")):
        assert_user_error(cli, root, ["train", "--method", "worldmodels", *TINY_WM, *TINY_VAE, *args], message)
    assert_user_error(cli, root, ["train", "--method", "lpsa", "--env", CAR, "--vae", stages["vae"]["id"],
                                  "--generations", "3"], "--generations does not apply to --method lpsa")


def test_an_interrupted_worldmodels_training_continues_from_its_stored_cma_state(tmp_path, one_thread):
    from abshape_cli import CODE_VERSION
    from abshape_cli.config import apply_settings
    from abshape_cli.pipeline.stages import train_stage
    from abshape_cli.presets import lpsa_preset
    from registry import RunStore

    settings = dict(pair.split("=") for pair in TINY_VAE[1::2] + TINY_WM[3::2] if "=" in pair)
    preset = apply_settings(lpsa_preset("small"), {**settings, "controller.generations": "3",
                                                   "controller.population": "2"})

    def stop_at_generation_two(label: str, done: int, total: int) -> None:
        if label.startswith("worldmodels") and done == 3:
            raise KeyboardInterrupt  # generation 2 played, its checkpoint not yet saved: 0 and 1's are

    whole = train_stage(RunStore(tmp_path / "a", code_version=CODE_VERSION), "worldmodels", preset, [0])[0]
    store = RunStore(tmp_path / "b", code_version=CODE_VERSION)
    with pytest.raises(KeyboardInterrupt):
        train_stage(store, "worldmodels", preset, [0], report=stop_at_generation_two, checkpoint_every=0)
    [stopped] = store.stages(kind="train")
    assert stopped["status"] == "interrupted" and store.checkpoint(stopped["id"]) is not None
    played: list[int] = []
    [again] = train_stage(store, "worldmodels", preset, [0], checkpoint_every=0,
                          report=lambda label, done, total: played.append(done) if "worldmodels" in label else None)
    assert played == [3] and again["id"] == whole["id"] == stopped["id"]  # only generation 2 played again
    for key in ("best_score", "final_cma_mean", "episodes", "env_steps"):
        assert again["summary"][key] == whole["summary"][key]


def test_worldmodels_episodes_on_ray_score_as_in_this_process(cli, tmp_path):
    """The distributed executor runs World Models' member-episodes as tasks too (TaskMap on Ray, 2 CPUs):
    the same generations, the same scores as in this process."""
    pytest.importorskip("ray")
    from cli_helpers import run_json

    [here] = run_json(cli, "train", "--method", "worldmodels", *TINY_WM, *TINY_VAE)
    [on_ray] = run_json(cli, "train", "--method", "worldmodels", *TINY_WM, *TINY_VAE, "--executor", "ray",
                        "--jobs", "2", "--force")
    assert on_ray["id"] == here["id"] and on_ray["summary"]["episodes"] == here["summary"]["episodes"]
    assert on_ray["summary"]["best_score"] == here["summary"]["best_score"]
    assert on_ray["summary"]["final_cma_mean"] == here["summary"]["final_cma_mean"]
