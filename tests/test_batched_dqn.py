"""The seed-batched DQN: each batched seed is the single-seed train_dqn run, bit for bit."""

from __future__ import annotations

import time
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest
import torch

from abshape_cli.agents.batched_dqn import BatchedLearner, initial_network, train_dqn_batched
from abshape_cli.agents.checkpoint import Checkpoint
from abshape_cli.agents.dqn import q_learner, q_network, q_row, train_dqn, update
from abshape_cli.agents.replay import Batch
from abshape_cli.config import DQNConfig
from abshape_cli.errors import ConfigError

METRICS = ("episode_return", "learner_return", "length", "epsilon", "td_loss", "eval_return")
"""Every per-episode metric but the wall-clock time."""


pytestmark = pytest.mark.usefixtures("one_thread")  # conftest: the trainers' one torch thread


def make(env_id: str, scale: float = 1.0) -> gym.Env:
    """As abshape_cli.envs.make_env wraps a task; ``scale`` stands in for a per-seed shaping wrapper."""
    env = gym.wrappers.RecordEpisodeStatistics(gym.make(env_id))
    return env if scale == 1.0 else gym.wrappers.TransformReward(env, lambda r: scale * r)


def assert_same(a, b) -> None:
    """Two DQNResults are bitwise equal (weights and every metric but the wall-clock time)."""
    assert list(a.q_network) == list(b.q_network)
    for key in a.q_network:
        assert a.q_network[key].shape == b.q_network[key].shape
        assert torch.equal(a.q_network[key], b.q_network[key]), key
    for field in METRICS:
        np.testing.assert_array_equal(getattr(a.episodes, field), getattr(b.episodes, field), err_msg=field)


def test_matches_train_dqn_on_mountain_car():
    """Each batched seed (each with its own env, here seed 1 with its rewards scaled as a shaping wrapper
    would) equals train_dqn with that seed: weights and metrics, bitwise."""
    cfg = DQNConfig(episodes=3, learning_starts=100)
    scales = [1.0, 2.0]
    batched = train_dqn_batched([make("MountainCar-v0", k) for k in scales], cfg, seeds=[0, 1])
    for seed, scale, result in zip([0, 1], scales, batched):
        assert_same(result, train_dqn(make("MountainCar-v0", scale), cfg, seed=seed))
    assert batched[1].episodes.learner_return[0] == 2 * batched[1].episodes.episode_return[0]
    # the returned state_dict is q_network's: it loads, and greedy evaluation (q_row) reads it
    net = q_network(2, 3, cfg.hidden)
    net.load_state_dict(batched[0].q_network)
    obs = np.array([-0.5, 0.01], dtype=np.float32)
    q = q_row([w.numpy() for w in batched[0].q_network.values()], obs)
    np.testing.assert_allclose(q, net(torch.from_numpy(obs)).detach().numpy(), rtol=1e-6)


def test_seed_independent_of_batch_mates():
    """Seed 0 batched with [1] and with [2, …, 9] is the same run, bitwise, though its batch mates'
    episodes (CartPole: of varying length) end at other times and they leave the stacks at other times.
    Nine seeds of 3 actions make the last bias stack 27 numbers long, so part of it is vectorised where a
    seed's own 3 are not (the fused Adam kernel rounds those two paths differently)."""
    cfg = DQNConfig(episodes=12, learning_starts=50, max_grad_norm=1.0)
    pair = train_dqn_batched([make("CartPole-v1") for _ in range(2)], cfg, seeds=[0, 1])
    crowd = train_dqn_batched([make("CartPole-v1") for _ in range(9)], cfg, seeds=[0, *range(2, 10)])
    assert_same(pair[0], crowd[0])
    assert_same(pair[0], train_dqn(make("CartPole-v1"), cfg, seed=0))
    assert_same(crowd[5], train_dqn(make("CartPole-v1"), cfg, seed=6))
    assert len({r.episodes.length.sum() for r in crowd}) > 1


class Counted(gym.Wrapper):
    """Counts steps and resets; refuses to step once ``limit`` episodes have ended."""

    def __init__(self, env, limit: int):
        super().__init__(env)
        self.limit, self.steps, self.resets, self.ended = limit, 0, 0, 0

    def reset(self, **kwargs):
        self.resets += 1
        return self.env.reset(**kwargs)

    def step(self, action):
        assert self.ended < self.limit, "stepped after its last episode"
        self.steps += 1
        out = self.env.step(action)
        self.ended += out[2] or out[3]
        return out


def test_finished_seed_stops_while_others_go_on():
    cfg = DQNConfig(episodes=8, learning_starts=30)
    envs = [Counted(make("CartPole-v1"), cfg.episodes) for _ in range(3)]
    calls: list[tuple[int, int]] = []
    results = train_dqn_batched(envs, cfg, seeds=[4, 5, 6], on_episode=lambda i, n: calls.append((i, n)))
    for i, (env, result) in enumerate(zip(envs, results)):
        assert env.steps == result.episodes.length.sum() and env.resets == cfg.episodes
        assert [n for j, n in calls if j == i] == list(range(1, cfg.episodes + 1))
    first = int(np.argmin([env.steps for env in envs]))
    last_call = calls.index((first, cfg.episodes))
    assert any(j != first for j, _ in calls[last_call + 1:]), "the others went on after the first finished"
    for seed, result in zip([4, 5, 6], results):
        assert_same(result, train_dqn(make("CartPole-v1"), cfg, seed=seed))


def test_per_seed_adam_and_clipping_when_seeds_start_apart():
    """Seed 1 starts updating 5 updates after seed 0 (and skips some): each seed's Adam step count, bias
    correction and gradient clip are its own, bitwise as a single q_learner fed the same batches, and a
    seed that does not update keeps its weights, target and moments."""
    cfg = DQNConfig(max_grad_norm=0.3)
    seeds, batch = [0, 1], 32
    singles = []
    for seed in seeds:
        torch.manual_seed(seed)
        singles.append(q_learner(2, 3, cfg))
    nets = [initial_network(2, 3, cfg, seed) for seed in seeds]
    stacked = BatchedLearner.from_networks([list(net.parameters()) for net in nets], list(nets[0].state_dict()))
    rng = np.random.default_rng(7)
    clipped = 0
    for t in range(40):
        batches = [Batch(rng.normal(size=(batch, 2)).astype(np.float32), rng.integers(3, size=batch),
                         rng.normal(size=batch).astype(np.float32) * 5, rng.normal(size=(batch, 2)).astype(np.float32),
                         (rng.random(batch) < 0.2).astype(np.float32)) for _ in seeds]
        updating = tuple(s for s in (0, 1) if s == 0 or (t >= 5 and t % 3 != 0))
        before = [[p[1].clone() for p in stack] for stack in (stacked.params, stacked.target, stacked.exp_avg)]
        stacked_losses = stacked.update(*(torch.from_numpy(np.stack(x)) for x in zip(*batches)), cfg,
                                        seeds=updating).tolist()
        for s in updating:
            assert update(batches[s], singles[s], cfg) == stacked_losses[s]
            grad_norm = torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in singles[s].online_params]))
            clipped += abs(float(grad_norm) - cfg.max_grad_norm) < 1e-4  # clipped to the bound
        if 1 not in updating:
            for old, stack in zip(before, (stacked.params, stacked.target, stacked.exp_avg)):
                assert all(torch.equal(o, p[1]) for o, p in zip(old, stack))
        for s in seeds:
            for i, p in enumerate(singles[s].online_params):
                assert torch.equal(p, stacked.params[i][s]) and torch.equal(singles[s].target_params[i],
                                                                            stacked.target[i][s])
                state = singles[s].optimizer.state[p]
                if state:
                    assert torch.equal(state["exp_avg"], stacked.exp_avg[i][s])
                    assert float(state["step"]) == stacked.counts[s] == float(stacked.step[s])
    assert stacked.counts[0] == 40 and 0 < stacked.counts[1] < 35
    assert clipped, "the clip was active"


class SlowSteps(gym.Wrapper):
    """A seed whose environment (or shaping wrapper) costs more per step."""

    def step(self, action):
        time.sleep(0.002)
        return self.env.step(action)


def test_a_seed_is_charged_its_own_environment_steps():
    """In a batch, a seed's clock counts its own environment steps and an even share of the updates: a
    seed with a 2 ms step is 2 ms a step behind its batch mate, not level with it."""
    cfg = DQNConfig(episodes=2, learning_starts=50)
    fast = make("MountainCar-v0")
    slow = SlowSteps(make("MountainCar-v0"))
    slow_run, fast_run = train_dqn_batched([slow, fast], cfg, seeds=[0, 1])
    steps = slow_run.episodes.length.sum()
    gap = slow_run.episodes.time[-1] - fast_run.episodes.time[-1]
    assert gap > 0.0015 * steps, (gap, steps)  # a sleep never ends early; split evenly, the gap would be ~0


def test_checks_envs():
    with pytest.raises(ConfigError, match="one env per seed"):
        train_dqn_batched([make("CartPole-v1")], DQNConfig(episodes=1), seeds=[0, 1])


@pytest.mark.slow
def test_batched_equals_single_seeds_over_a_mountain_car_run():
    """100 episodes (20 000 steps) at the default settings: three batched seeds are the three single runs."""
    cfg = DQNConfig(episodes=100)
    seeds = [0, 1, 2]
    batched = train_dqn_batched([make("MountainCar-v0") for _ in seeds], cfg, seeds=seeds)
    for seed, result in zip(seeds, batched):
        assert_same(result, train_dqn(make("MountainCar-v0"), cfg, seed=seed))


def test_train_batches_seeds_by_default_and_the_runs_are_those_of_one_by_one(cli, tmp_path):
    """Through the CLI: `train --seeds` batches dqn/upsa/mrl; each seed is still its own stage,
    with the same metrics (but the clock) and weights as `--no-batch-seeds`; with --jobs, one batch per worker."""
    import json

    from abshape_cli.results import metrics_frame
    from abshape_cli.store import open_store

    def train(store: str, *extra: str) -> list[dict]:
        code, out, err = cli("train", "--method", "upsa", "--seeds", "0-2", "--episodes", "3", "--explore-episodes",
                             "200", "--partitions", "10,10", "--explore-partitions", "5,5", "--explore-action-repeat",
                             "16", "--set", "dqn.learning_starts=100", "--store", store, "--json", *extra)
        assert code == 0, err
        return json.loads(out)

    batched, alone, workers = train("a"), train("b", "--no-batch-seeds"), train("c", "--jobs", "2")
    assert [r["id"] for r in batched] == [r["id"] for r in alone] == [r["id"] for r in workers]
    assert [r["summary"].get("batch_seeds") for r in batched] == [3, 3, 3]
    assert [r["summary"].get("batch_seeds") for r in alone] == [None] * 3
    assert [r["summary"].get("batch_seeds") for r in workers] == [2, None, 2]  # seeds 0, 2 | 1
    for name in ("b", "c"):
        for x, y in zip(batched, {"b": alone, "c": workers}[name]):
            fx = metrics_frame(open_store(tmp_path / "a"), x["id"]).drop(columns="time_s")
            fy = metrics_frame(open_store(tmp_path / name), y["id"]).drop(columns="time_s")
            assert fx.equals(fy)
            for key in ("best_mean_return_100", "env_steps", "revisions", "abstract_transitions_after"):
                assert x["summary"][key] == y["summary"][key]
        assert (tmp_path / "a" / "artifacts" / batched[0]["id"] / "q_network.pt").read_bytes() == \
            (tmp_path / name / "artifacts" / batched[0]["id"] / "q_network.pt").read_bytes()


def test_a_sweep_batches_the_seeds_of_every_method_on_one_task_together(cli, tmp_path):
    """dqn, mrl and upsa at two ω on Mountain Car share one DQN configuration: a sweep (one task at a
    time) trains their seeds in one batch, and each run is the run it is alone (--no-batch-seeds). UPSA at
    ω = 1 reads ω = 0.1's exploration, so its seeds wait for it and form a batch of their own."""
    import json

    from abshape_cli.results import metrics_frame
    from abshape_cli.store import open_store

    def sweep(store: str, *extra: str) -> list[dict]:
        code, out, err = cli("sweep", "--method", "dqn,mrl,upsa", "--grid", "shaping.omega=0.1,1", "--seeds", "0-1",
                             "--episodes", "2", "--set", "explore.episodes=3", "--set", "explore.partitions=10,10",
                             "--set", "explore.explore_partitions=3,3", "--set", "dqn.learning_starts=100",
                             "--allow-flat-potential", "--store", store, "--json", *extra)
        assert code == 0, err
        return json.loads(out)["points"]

    together, alone = sweep("a"), sweep("b", "--no-batch-seeds")
    assert [r["id"] for r in together] == [r["id"] for r in alone]
    sizes = [(r["method"], r["grid"].get("shaping.omega"), open_store(tmp_path / "a").get(r["id"])["summary"]
              .get("batch_seeds")) for r in together]
    assert sizes == [(m, w, 2 if (m, w) == ("upsa", "1") else 8) for m, w in
                     [("dqn", None)] * 2 + [(m, w) for m in ("mrl", "upsa") for w in ("0.1", "1") for _ in (0, 1)]]
    for x, y in zip(together, alone):
        fx = metrics_frame(open_store(tmp_path / "a"), x["id"]).drop(columns="time_s")
        fy = metrics_frame(open_store(tmp_path / "b"), y["id"]).drop(columns="time_s")
        assert fx.equals(fy)


def test_replayed_steps_are_learnt_from_as_if_taken_by_each_trainer():
    """Transitions given before training (an exploration's) fill the replay and count as steps: the updates
    due at them are made before the first episode (so its TD loss is not nan), and the batched trainer
    replays them as train_dqn does, bit for bit, beside a seed that has none."""
    cfg = DQNConfig(episodes=3, learning_starts=100)
    rng = np.random.default_rng(0)
    n = 150
    obs = rng.uniform(-0.5, 0.5, (n, 4)).astype(np.float32)
    replayed = Batch(obs, rng.integers(2, size=n), -np.ones(n, np.float32), obs + 0.01, np.arange(n) % 50 == 49)
    alone = train_dqn(make("CartPole-v1"), cfg, seed=3, replayed=replayed)
    plain = train_dqn(make("CartPole-v1"), cfg, seed=3)
    assert np.isfinite(alone.episodes.td_loss[0]) and np.isnan(plain.episodes.td_loss[0])
    batched = train_dqn_batched([make("CartPole-v1") for _ in range(2)], cfg, seeds=[3, 4],
                                replayed=[replayed, None], checkpoints=[Checkpoint(), None])  # a fresh start
    assert_same(batched[0], alone)
    assert_same(batched[1], train_dqn(make("CartPole-v1"), cfg, seed=4))


def test_spread_replay_updates_are_made_beside_the_learners_first_steps_in_both_trainers():
    """``replay_updates = "spread"``: none before the first episode (its first steps' losses are there, and
    the runs differ from ``before``'s), the batched trainer the same as train_dqn, bit for bit."""
    cfg = DQNConfig(episodes=3, learning_starts=100, replay_updates="spread")
    rng = np.random.default_rng(1)
    n = 150
    obs = rng.uniform(-0.5, 0.5, (n, 4)).astype(np.float32)
    replayed = Batch(obs, rng.integers(2, size=n), -np.ones(n, np.float32), obs + 0.01, np.arange(n) % 50 == 49)
    alone = train_dqn(make("CartPole-v1"), cfg, seed=5, replayed=replayed)
    at_once = train_dqn(make("CartPole-v1"), replace(cfg, replay_updates="before"), seed=5, replayed=replayed)
    assert np.isfinite(alone.episodes.td_loss[0])
    assert not np.array_equal(alone.episodes.length, at_once.episodes.length) or not all(
        torch.equal(alone.q_network[k], at_once.q_network[k]) for k in alone.q_network)
    batched = train_dqn_batched([make("CartPole-v1") for _ in range(2)], cfg, seeds=[5, 6],
                                replayed=[replayed, None])
    assert_same(batched[0], alone)
    assert_same(batched[1], train_dqn(make("CartPole-v1"), cfg, seed=6))



def test_replayed_steps_without_their_updates_only_fill_the_replay():
    """``replay_updates = "none"``: the replayed steps count towards the warm-up, so the learner updates from
    its first own step, once a step; both trainers alike."""
    cfg = DQNConfig(episodes=2, learning_starts=100, replay_updates="none")
    rng = np.random.default_rng(3)
    n = 120
    obs = rng.uniform(-0.5, 0.5, (n, 4)).astype(np.float32)
    replayed = Batch(obs, rng.integers(2, size=n), -np.ones(n, np.float32), obs + 0.01, np.zeros(n, bool))
    alone = train_dqn(make("CartPole-v1"), cfg, seed=7, replayed=replayed)
    assert np.isfinite(alone.episodes.td_loss[0])  # its first episode is shorter than the warm-up
    assert alone.episodes.length[0] < cfg.learning_starts
    at_once = train_dqn(make("CartPole-v1"), replace(cfg, replay_updates="before"), seed=7, replayed=replayed)
    assert alone.episodes.td_loss[0] != at_once.episodes.td_loss[0]  # the 21 updates before it not made
    [batched] = train_dqn_batched([make("CartPole-v1")], cfg, seeds=[7], replayed=[replayed])
    assert_same(batched, alone)


def fixed_potential_env(relabel: bool) -> gym.Env:
    """Mountain Car shaped by a fixed potential over a 4×4 partition (no revision): shaped when each step is
    taken, or (``relabel``) when each transition is sampled."""
    from abshape_cli.abstraction.amdp import AMDP
    from abshape_cli.abstraction.partition import UniformPartition
    from abshape_cli.shaping import AMDPPotential, PotentialShaping

    partition = UniformPartition((-1.2, -0.07), (0.6, 0.07), (4, 4), ("position", "velocity"))
    amdp = AMDP(16, np.array([0]), np.array([1]), np.array([-1.0]), np.zeros(16, bool), np.ones(16, bool))
    potential = AMDPPotential(partition, amdp, np.linspace(-30.0, 0.0, 16), gamma=0.99, reward_mode="step-penalty",
                              unseen="worst", tol=1e-9, revise=False)
    return PotentialShaping(make("MountainCar-v0"), potential, gamma=0.99, relabel=relabel)


def test_shaping_sampled_transitions_under_a_fixed_potential_is_shaping_each_step():
    """Under a potential that does not change, adding F to each sampled transition (``sampled_shaping``) trains
    the same learner, bit for bit, as storing the shaped reward; the batched trainer shapes each seed's batch
    as train_dqn does. Only the learner's return differs: with relabelling the wrapper hands it the task's."""
    cfg = DQNConfig(episodes=2, learning_starts=100, gamma=0.99)
    stepped = train_dqn(fixed_potential_env(False), cfg, seed=0)
    env = fixed_potential_env(True)
    sampled = train_dqn(env, cfg, seed=0, sampled_shaping=env.sampled_shaping)
    envs = [fixed_potential_env(True), make("MountainCar-v0")]
    batched = train_dqn_batched(envs, cfg, seeds=[0, 1], sampled_shaping=[envs[0].sampled_shaping, None])
    for a, b in ((stepped, sampled), (sampled, batched[0])):
        for key in a.q_network:
            assert torch.equal(a.q_network[key], b.q_network[key]), key
        for field in ("episode_return", "length", "td_loss"):
            np.testing.assert_array_equal(getattr(a.episodes, field), getattr(b.episodes, field), err_msg=field)
    np.testing.assert_array_equal(sampled.episodes.learner_return, sampled.episodes.episode_return)
    assert not np.array_equal(stepped.episodes.learner_return, stepped.episodes.episode_return)
    assert_same(batched[1], train_dqn(make("MountainCar-v0"), cfg, seed=1))
