"""Training checkpoints: a run resumed from any checkpoint is the uninterrupted run, bit for bit."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from abshape_cli import CODE_VERSION
from abshape_cli.abstraction.partition import UniformPartition
from abshape_cli.agents.batched_dqn import train_dqn_batched
from abshape_cli.agents.checkpoint import Checkpoint, decode, encode
from abshape_cli.agents.dqn import train_dqn
from abshape_cli.config import DQNConfig, apply_settings
from abshape_cli.errors import AbshapeError
from abshape_cli.shaping.mrl import MRLPotential
from abshape_cli.shaping.wrapper import PotentialShaping
from tests.test_batched_dqn import assert_same

# a replay smaller than the run, so the ring wraps before the checkpoints the tests resume from
CFG = DQNConfig(episodes=5, learning_starts=100, buffer_size=300)


pytestmark = pytest.mark.usefixtures("one_thread")  # conftest: the trainers' one torch thread


def shaped_env() -> gym.Env:
    """Mountain Car shaped by MRL's potential, whose values are learned as training goes: the
    checkpoint must carry them over."""
    env = gym.wrappers.RecordEpisodeStatistics(gym.make("MountainCar-v0"))
    partition = UniformPartition((-1.2, -0.07), (0.6, 0.07), (4, 4), ("x", "v"))
    return PotentialShaping(env, MRLPotential(partition, gamma=0.99), gamma=0.99)


def saved_states(env: gym.Env, seed: int) -> tuple[object, list[dict]]:
    """The uninterrupted run and the checkpoint it took after every episode (through bytes, as stored)."""
    states: list[dict] = []
    result = train_dqn(env, CFG, seed=seed,
                       checkpoint=Checkpoint(save=lambda data, _: states.append(decode(data, "x")),
                                             every_s=0.0))
    return result, states


def test_resumed_run_equals_uninterrupted():
    """Resume from a random episode's checkpoint on a fresh environment (a rerun after Ctrl-C): the same
    weights, the same metrics (time aside), the same potential values."""
    full, states = saved_states(shaped_env(), seed=3)
    assert [state["episode"] for state in states] == [1, 2, 3, 4]
    assert states[-1]["replay"]["size"] == CFG.buffer_size  # the ring has wrapped by then
    k = int(np.random.default_rng(18).integers(1, 4))
    env = shaped_env()
    resumed = train_dqn(env, CFG, seed=3, checkpoint=Checkpoint(states[k]))
    assert_same(resumed, full)
    assert resumed.episodes.time[k - 1] == states[k]["metrics"]["time"][k - 1]  # the saved episodes kept
    again = shaped_env()
    train_dqn(again, CFG, seed=3)
    assert env.potential.values == again.potential.values  # type: ignore[attr-defined]


def test_batched_seeds_resume_from_their_own_points():
    """Two batched seeds resumed from checkpoints at different episodes (so their step counts differ and
    they update at different steps) each equal their uninterrupted single-seed run; a single-seed run
    resumes a batched run's checkpoint alike."""
    runs = {seed: saved_states(shaped_env(), seed) for seed in (0, 1)}
    resumed = train_dqn_batched([shaped_env(), shaped_env()], CFG, seeds=[0, 1],
                                checkpoints=[Checkpoint(runs[0][1][0]), Checkpoint(runs[1][1][2])])
    for seed, result in zip((0, 1), resumed):
        assert_same(result, runs[seed][0])
    batched_states: list[dict] = []
    train_dqn_batched([shaped_env(), shaped_env()], CFG, seeds=[0, 1],
                      checkpoints=[Checkpoint(save=lambda data, _: batched_states.append(decode(data, "x")),
                                                  every_s=0.0), None])
    assert_same(train_dqn(shaped_env(), CFG, seed=0, checkpoint=Checkpoint(batched_states[1])), runs[0][0])


def test_checkpoints_wait_in_proportion_to_their_cost():
    """A checkpoint is due every ``every_s`` seconds, and never sooner than 20x its own cost (``every_s`` 0:
    at every episode end, whatever it costs)."""
    checkpoint = Checkpoint(save=lambda data, progress: None, every_s=1e-9)
    assert checkpoint.due()
    checkpoint.save({"episode": 1, "episodes": 2})
    checkpoint._cost = 10.0  # as if the last one had taken 10 s
    assert not checkpoint.due()
    checkpoint.every_s = 0.0
    assert checkpoint.due()
    assert not Checkpoint().due()  # nowhere to save: never due


def test_unreadable_checkpoint_is_a_one_line_error():
    with pytest.raises(AbshapeError, match="unreadable.*--force"):
        decode(b"not a checkpoint", "the checkpoint of stage abc")
    with pytest.raises(AbshapeError, match="not a training checkpoint"):
        decode(encode({"episode": 1}), "the checkpoint of stage abc")


class RandomFrames(gym.Env):
    """96×96 grey frames drawn from the env's own generator, 20 actions, 8-step episodes: Chapter 5's
    ground agent's shapes at a fraction of CarRacing's cost."""

    observation_space = gym.spaces.Box(0, 255, (96, 96), np.uint8)
    action_space = gym.spaces.Discrete(20)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._frame(), {}

    def step(self, action):
        self.t += 1
        return self._frame(), float(action == 3), self.t == 8, False, {}

    def _frame(self):
        return self.np_random.integers(0, 256, (96, 96), dtype=np.uint8)


def test_frame_agent_resumes_with_its_frame_replay():
    """The CNN agent on frame stacks: its frame replay (wrapped: 40 frames for 36 steps) is carried over."""
    cfg = DQNConfig(episodes=4, learning_starts=10, buffer_size=20, batch_size=4)

    def env():
        return gym.wrappers.RecordEpisodeStatistics(gym.wrappers.FrameStackObservation(RandomFrames(), 4))

    states: list[dict] = []
    full = train_dqn(env(), cfg, seed=0, frames=True,
                     checkpoint=Checkpoint(save=lambda data, _: states.append(decode(data, "x")), every_s=0.0))
    assert_same(train_dqn(env(), cfg, seed=0, frames=True, checkpoint=Checkpoint(states[1])), full)


# -- through the run store: Ctrl-C mid-training, then the same command again ----------------------------

def _train(store, seeds, *, jobs=1, stop_at=None, checkpoint_every=0.0, episodes=6, method="dqn", config=None):
    """train_stage for ``method`` (dqn) on ``config`` (Mountain Car's preset at ``episodes``);
    ``stop_at=(seed, episode)``: Ctrl-C as that seed's progress reaches that episode (in the driver, where
    a user's Ctrl-C lands)."""
    from abshape_cli.pipeline.stages import train_stage
    from abshape_cli.presets import preset

    def report(label, done, total):
        if stop_at and label.endswith(f"seed {stop_at[0]}") and done == stop_at[1]:
            raise KeyboardInterrupt

    if config is None:
        config = apply_settings(preset("MountainCar-v0"), {"dqn.episodes": episodes, "dqn.learning_starts": 100})
    return train_stage(store, method, config, seeds, jobs=jobs, report=report, checkpoint_every=checkpoint_every)


def _returns(store, stage_id):
    rows = [r for r in store.metrics(stage_id) if r["key"] in ("return", "td_loss")]
    return [(r["key"], r["step"], r["value"]) for r in rows]


@pytest.mark.parametrize("jobs", [1, 2])
def test_an_interrupted_training_continues_from_its_checkpoint(tmp_path, jobs):
    """Ctrl-C at episode 4 of seed 1: the stage is `interrupted` with its last checkpoint; the same
    request again continues there and stores what an uninterrupted run stores.

    With --jobs 2 the worker plays on until the driver stops it, and what reaches the driver meanwhile is
    kept: on a busy machine the last checkpoint may be episode 5 or later (or, in 6 episodes, the finished
    result), hence 16 episodes there."""
    from registry import RunStore

    episodes = 6 if jobs == 1 else 16
    store = RunStore(tmp_path / "s", code_version=CODE_VERSION)
    with pytest.raises(KeyboardInterrupt):
        _train(store, [0, 1], jobs=jobs, stop_at=(1, 4), episodes=episodes)
    stage = [s for s in store.stages(kind="train") if s["seed"] == 1][0]
    assert stage["status"] == "interrupted"
    assert stage["progress"]["episodes"] == episodes
    assert 1 <= stage["progress"]["episode"] <= (4 if jobs == 1 else episodes - 1)
    records = _train(store, [0, 1], jobs=jobs, episodes=episodes)
    assert [r["status"] for r in records] == ["done", "done"]
    assert store.checkpoint(records[1]["id"]) is None and store.get(records[1]["id"])["progress"] is None
    clean = RunStore(tmp_path / "clean", code_version=CODE_VERSION)
    for record, uninterrupted in zip(records, _train(clean, [0, 1], jobs=1, episodes=episodes)):
        assert record["id"] == uninterrupted["id"]
        assert _returns(store, record["id"]) == _returns(clean, uninterrupted["id"])


def test_upsa_under_the_automatic_rules_resumes_into_the_uninterrupted_run(tmp_path):
    """UPSA under the automatic rules (its exploration replayed and counted in the learner's budget of
    episodes), two seeds in one batch, Ctrl-C at a seed's third episode: the same request again stores what
    an uninterrupted run stores, the learner's episodes the budget's rest."""
    from abshape_cli.presets import automatic_preset
    from registry import RunStore

    config = apply_settings(automatic_preset("CartPole-v1"), {"dqn.episodes": 8, "dqn.learning_starts": 50,
                                                              "explore.range_episodes": 1})
    assert config.dqn.exploration_in_budget and config.dqn.replay_exploration and config.explore.episodes == 1
    store = RunStore(tmp_path / "s", code_version=CODE_VERSION)
    with pytest.raises(KeyboardInterrupt):
        _train(store, [0, 1], stop_at=(1, 3), method="upsa", config=config)
    stopped = [s for s in store.stages(kind="train") if s["seed"] == 1][0]
    assert stopped["status"] == "interrupted" and stopped["progress"] == {"episode": 3, "episodes": 7}
    from abshape_cli.pipeline.stages import train_stage

    seen: list[tuple[str, int]] = []
    records = train_stage(store, "upsa", config, [0, 1], checkpoint_every=0.0,
                          report=lambda label, done, total: seen.append((label, done)))
    assert min(done for label, done in seen if label.endswith("seed 1")) > 1  # from its checkpoint on
    clean = RunStore(tmp_path / "clean", code_version=CODE_VERSION)
    for record, uninterrupted in zip(records, _train(clean, [0, 1], method="upsa", config=config)):
        assert record["id"] == uninterrupted["id"] and record["summary"]["episodes"] == 7
        assert _returns(store, record["id"]) == _returns(clean, uninterrupted["id"])


def test_runs_list_says_how_far_an_interrupted_training_got(cli, tmp_path):
    from registry import RunStore

    store = RunStore(tmp_path / "s", code_version=CODE_VERSION)
    with pytest.raises(KeyboardInterrupt):
        _train(store, [0], stop_at=(0, 3))
    store.close()
    code, out, _ = cli("runs", "list", "--store", str(tmp_path / "s"), "--status", "interrupted")
    assert code == 0 and "interrupted, episode 3 of 6" in out, out


def test_force_starts_a_training_again_from_episode_0(tmp_path):
    from registry import RunStore

    store = RunStore(tmp_path / "s", code_version=CODE_VERSION)
    with pytest.raises(KeyboardInterrupt):
        _train(store, [0], stop_at=(0, 3))
    sid = store.stages(kind="train")[0]["id"]
    assert store.get(sid)["progress"]["episode"] == 3
    from abshape_cli.pipeline.stages import train_stage
    from abshape_cli.presets import preset

    seen = []
    config = apply_settings(preset("MountainCar-v0"), {"dqn.episodes": 6, "dqn.learning_starts": 100})
    train_stage(store, "dqn", config, [0], force=True, report=lambda label, done, total: seen.append(done))
    assert seen[0] == 1  # from the first episode, not the fourth


def test_a_run_that_replays_resumes_mid_spread_without_its_replayed_batch():
    """A run that replayed transitions before training and spreads their updates over its first steps,
    checkpointed while some are still owed, resumes (by either trainer, without the batch: the checkpoint
    counts the replayed steps) into the uninterrupted run."""
    from dataclasses import replace

    from abshape_cli.agents.replay import Batch

    cfg = replace(CFG, replay_updates="spread")
    rng = np.random.default_rng(2)
    n = 400  # 301 updates owed, more than the first episode's steps
    obs = np.column_stack([rng.uniform(-1.2, 0.6, n), rng.uniform(-0.07, 0.07, n)]).astype(np.float32)
    replayed = Batch(obs, rng.integers(3, size=n), -np.ones(n, np.float32), obs, np.zeros(n, bool))
    states: list[dict] = []
    full = train_dqn(shaped_env(), cfg, seed=4, replayed=replayed,
                     checkpoint=Checkpoint(save=lambda data, _: states.append(decode(data, "x")), every_s=0.0))
    first = states[0]
    assert first["replayed"] == n and first["steps"] - n < 301  # saved while updates were still owed
    assert_same(train_dqn(shaped_env(), cfg, seed=4, checkpoint=Checkpoint(first)), full)
    [batched] = train_dqn_batched([shaped_env()], cfg, seeds=[4], checkpoints=[Checkpoint(first)])
    assert_same(batched, full)
