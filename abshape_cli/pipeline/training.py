"""The trainings as pure computations: a method's preset, a seed and its upstream results in, a
:class:`~abshape_cli.pipeline.records.StageResult` out (no run store: they run in worker processes too).
:data:`abshape_cli.methods.METHODS` names them, with what each can do.

Control tasks: the MLP DQN, plain or shaped by UPSA's or MRL's potential, for any number of seeds at once
(:func:`train_control`). Chapter 3: Q(λ), plain or shaped (§3.3). Chapter 5: the abstract agent, the CNN
DQN plain or shaped by LPSA, and World Models' controller.
"""

from __future__ import annotations

import dataclasses
import functools
import io
import time
from collections.abc import Callable
from typing import cast

import gymnasium as gym
import numpy as np
import torch

from abshape_cli.abstraction.partition import UniformPartition
from abshape_cli.agents.batched_dqn import train_dqn_batched
from abshape_cli.agents.checkpoint import Checkpoint
from abshape_cli.agents.dqn import DQNResult, epsilon_at, eval_seed, evaluate, train_dqn
from abshape_cli.agents.qlambda import train_qlambda as qlambda
from abshape_cli.agents.replay import Batch, SampledShaping
from abshape_cli.agents.world_models import (
    ControllerResult,
    EpisodeEvaluator,
    MapFn,
    controller_size,
    failed_episode,
    train_controller,
)
from abshape_cli.config import (
    AnyPreset,
    ControlPreset,
    DQNConfig,
    FlagPreset,
    LPSAPreset,
    SB3Config,
    ShapingConfig,
)
from abshape_cli.envs.car_racing import ground_observations
from abshape_cli.envs.make import make_env
from abshape_cli.errors import AbshapeError
from abshape_cli.executors import Executor, TaskMap
from abshape_cli.machine import this_machine
from abshape_cli.methods import method, resolve
from abshape_cli.pipeline.artifacts import long_metrics, npz_bytes, torch_bytes
from abshape_cli.pipeline.records import (
    AbstractAgent,
    Abstraction,
    Explored,
    Report,
    SeedRun,
    StageResult,
    Upstream,
    progress,
)
from abshape_cli.pipeline.upstream import configured_bounds
from abshape_cli.report.statistics import trailing_means
from abshape_cli.shaping import AMDPPotential, MRLPotential, PotentialShaping
from abshape_cli.shaping.amdp_potential import loudness_factor, potential_clip, potential_offset, potential_scale
from abshape_cli.shaping.latent import LatentEncoder, LatentObservations, LatentShaping
from abshape_cli.shaping.wrapper import with_episode_statistics


def _dqn_result(result: DQNResult, extra: dict | None = None, device: str = "cpu") -> StageResult:
    ep = result.episodes
    means = trailing_means(ep.episode_return, 100)
    seconds = float(ep.time[-1])
    evaluations = result.evaluations
    evaluated = ({"final_eval_return": float(evaluations.mean_return[-1]),
                  "best_eval_return": float(evaluations.mean_return.max())} if len(evaluations.episode) else {})
    return StageResult(
        artifacts={"q_network.pt": torch_bytes(result.q_network)},
        metrics=long_metrics({"return": ep.episode_return, "learner_return": ep.learner_return, "length": ep.length,
                              "time_s": ep.time, "env_steps": np.cumsum(ep.length), "epsilon": ep.epsilon,
                              "td_loss": ep.td_loss, "eval_return": ep.eval_return}),
        summary={"episodes": len(ep.episode_return), "env_steps": int(ep.length.sum()), "train_seconds": seconds,
                 "steps_per_s": float(ep.length.sum() / seconds),
                 "best_mean_return_100": float(means.max()), "final_mean_return_100": float(means[-1]),
                 **evaluated, **(extra or {})},
        computed_on=this_machine(device),
    )


def _timed(train: Callable[..., StageResult]) -> Callable[..., StageResult]:
    def timed(*args, **kwargs) -> StageResult:
        t0 = time.perf_counter()
        out = train(*args, **kwargs)
        out.duration_s = time.perf_counter() - t0
        return out
    timed.__name__, timed.__doc__ = train.__name__, train.__doc__
    return timed



def abstraction_potential(a: Abstraction, *, revise: bool, shaping: ShapingConfig | None = None,
                          explored: Explored | None = None) -> AMDPPotential:
    """Φ from a solved abstraction, re-solved under the rules it was solved under (γ, reward mode, unseen
    rule, tolerance), in the units, offset and range ``shaping``'s rules give (:func:`potential_scale`,
    :func:`potential_offset`, :func:`potential_clip`, :func:`loudness_factor`; the defaults: Φ = V, the
    thesis's). The offset, the range and the loudness read the exploration the AMDP was built from
    (``explored``)."""
    shaping = shaping or ShapingConfig()
    offset, bounds = 0.0, None
    if shaping.offset != "none" or shaping.clip != "none":
        if explored is None:
            raise AbshapeError(f"shaping.offset={shaping.offset} and shaping.clip={shaping.clip} read the exploration "
                               f"the AMDP was built from; solve {a.stage_id} has none (a Flag Collection AMDP): use "
                               "--set shaping.offset=none --set shaping.clip=none")
        e = explored.exploration
        # an END-state AMDP's episodes end in END, whose V is 0: the offset the rule gives is 0 by construction
        offset = 0.0 if a.amdp.end else potential_offset(a.values, e.episode_end, e.episode_terminated, shaping.offset)
        bounds = potential_clip(e.episode_return, shaping.clip)
    made = functools.partial(AMDPPotential, a.partition, a.amdp, a.values, gamma=a.solve.gamma,
                             reward_mode=a.reward_mode, unseen=a.solve.unseen, tol=a.solve.tol, revise=revise,
                             offset=offset, interpolate=shaping.interpolate)
    scale = potential_scale(a.amdp, shaping.scale)
    potential = made(scale=scale, bounds=bounds)
    if shaping.loudness:
        if explored is None or not explored.exploration.has_ground_steps:
            raise AbshapeError(f"shaping.loudness reads the ground steps of the exploration the AMDP was built from; "
                               f"solve {a.stage_id} has none: explore again, or use --set shaping.loudness=0")
        episodes = explored.exploration.ground_episodes()
        phi = [potential.along(e.obs) for e in episodes]
        factor = loudness_factor(phi, [e.terminated for e in episodes], [e.rewards for e in episodes], a.solve.gamma,
                                 shaping.loudness)
        if factor < 1:
            quiet = None if bounds is None else (bounds[0] * factor, bounds[1] * factor)
            potential = made(scale=scale * factor, bounds=quiet)
    return potential


def upsa_potential(preset: ControlPreset, upstream: Upstream) -> AMDPPotential:
    """UPSA's potential: the solved AMDP's values, revised with the learner's new transitions (§4.3),
    under the preset's shaping rules (``shaping.scale``, ``offset``, ``clip``)."""
    return abstraction_potential(upstream.need("abstraction"), revise=preset.shaping.revise, shaping=preset.shaping,
                                 explored=upstream.explored)


def mrl_potential(preset: ControlPreset, upstream: Upstream) -> MRLPotential:
    """MultiGrid RL's potential: coarse-tile values learned online by TD (§2.6.4, §4.4)."""
    cfg = preset.explore
    bounds = configured_bounds(cfg)
    if bounds is None:  # a chain built wrongly: the method's check refuses such a preset before any stage runs
        raise RuntimeError(f"MRL's tiles need bounds on every dimension of {cfg.env}")
    return MRLPotential(UniformPartition(*bounds, cfg.abstract_bins, cfg.names), gamma=preset.dqn.gamma,
                        alpha=preset.mrl.alpha)


def exploration_replay(env: PotentialShaping, explored: Explored) -> Batch:
    """Every ground step of an exploration as a transition the DQN replays (``dqn.replay_exploration``), its
    reward shaped as ``env`` shapes the learner's (the potential solved from this exploration, unrevised);
    an episode's last step is terminal where the episode terminated, and bootstraps where the time limit
    cut it."""
    exploration = explored.exploration
    if not exploration.has_ground_steps:
        raise AbshapeError(f"explore {explored.stage_id} was stored without its ground steps, which "
                           "dqn.replay_exploration=true replays: explore again, or give "
                           "--set dqn.replay_exploration=false")
    episodes = exploration.ground_episodes()
    return Batch(obs=np.concatenate([e.obs[:-1] for e in episodes]),
                 action=np.concatenate([e.actions for e in episodes]),
                 reward=np.concatenate([env.shaped_rewards(e.obs, e.rewards, e.terminated) for e in episodes]),
                 next_obs=np.concatenate([e.obs[1:] for e in episodes]),
                 terminated=np.concatenate([(np.arange(len(e.rewards)) == len(e.rewards) - 1) & e.terminated
                                            for e in episodes]))


def learner_config(preset: ControlPreset, explores: bool) -> DQNConfig:
    """The DQN configuration a seed's learner trains under: the preset's; for a method that ``explores``
    under ``dqn.exploration_in_budget``, the episodes the exploration left of the budget, its ε schedule
    going on from the exploration's last episode (ε is linear in the episode, so the schedule from
    ε(E) over the last N − E episodes is the whole schedule's from episode E on). The exploration counts
    for at most N − 1 of the N episodes: a budget no longer than the exploration leaves the learner one,
    at the schedule's last ε."""
    cfg = preset.dqn
    if not (explores and cfg.exploration_in_budget):
        return cfg
    explored = min(preset.explore.episodes, cfg.episodes - 1)
    return dataclasses.replace(cfg, episodes=cfg.episodes - explored, epsilon_start=epsilon_at(explored, cfg))


def sb3_learner_config(cfg: SB3Config, exploration_steps: int) -> SB3Config:
    """The SB3 configuration a seed's learner trains under: ``cfg``; for a method whose exploration took
    ``exploration_steps`` environment steps, under ``sb3.exploration_in_budget``, the steps it left of
    ``n_timesteps``, the ε schedule (linear in the step, falling over ``exploration_fraction`` of the
    budget) and ``learning_starts`` going on from the exploration's last step."""
    if not (exploration_steps and cfg.exploration_in_budget):
        return cfg
    spent = exploration_steps
    if spent >= cfg.n_timesteps:
        raise AbshapeError(f"the exploration took {spent:,} steps, all of sb3.n_timesteps={cfg.n_timesteps:,}, which "
                           "sb3.exploration_in_budget=true counts them in: give more steps, or "
                           "--set sb3.exploration_in_budget=false")
    left = cfg.n_timesteps - spent
    falling = cfg.exploration_fraction * cfg.n_timesteps  # the steps over which the whole schedule's ε falls
    done = min(spent / falling, 1.0)
    epsilon = cfg.exploration_initial_eps + done * (cfg.exploration_final_eps - cfg.exploration_initial_eps)
    # SB3's fraction lies in (0, 1]; a schedule already at its final ε is flat whatever the fraction
    fraction = (falling - spent) / left if spent < falling else 1.0
    return dataclasses.replace(cfg, n_timesteps=left, exploration_initial_eps=epsilon, exploration_fraction=fraction,
                               learning_starts=max(cfg.learning_starts - spent, 0))


def sb3_replay_schedule(cfg: SB3Config, steps: int) -> list[int]:
    """The gradient steps SB3's DQN would have made over ``steps`` environment steps of its own, as runs of
    updates between target-network syncs: ``[u1, u2, …]`` means u1 updates, a sync, u2 updates, a sync, …
    (a last run without a sync after it). SB3 syncs after every ``target_update_interval``-th step and, at
    the end of every ``train_freq`` steps past ``learning_starts``, makes ``gradient_steps`` updates (-1: as
    many as the rollout's steps); within one step the sync comes first. ``cfg`` is the whole budget's
    configuration (its ``learning_starts`` counted from step 0), for ``sb3.replay_updates = before``.

    Example:
        >>> sb3_replay_schedule(SB3Config(train_freq=4, gradient_steps=2, target_update_interval=6,
        ...                               learning_starts=4), 13)
        [0, 2, 2]
    """
    per_rollout = cfg.train_freq if cfg.gradient_steps == -1 else cfg.gradient_steps
    runs = [0]
    for step in range(1, steps + 1):
        if step % cfg.target_update_interval == 0:
            runs.append(0)
        if step % cfg.train_freq == 0 and step > cfg.learning_starts:
            runs[-1] += per_rollout
    return runs


def exploration_steps(upstream: Upstream) -> int:
    """The environment steps of the exploration a chain ran before its training (0 without one)."""
    explored = upstream.explored
    return int(explored.exploration.episode_length.sum()) if explored is not None else 0


def check_sb3_budget(preset: ControlPreset, upstream: Upstream) -> None:
    """Refuse, before the training stage is recorded, an SB3 learner whose exploration took its whole budget
    (:func:`sb3_learner_config`)."""
    if upstream.abstraction is not None:
        sb3_learner_config(preset.sb3, exploration_steps(upstream))


def batch_key(method_name: str, preset: AnyPreset) -> tuple | None:
    """What seeds must share to train in one batch (:func:`train_control`): the environment and the
    learner's whole DQN configuration (:func:`learner_config`); None for a method without a batched form.
    Seeds of different methods (plain, UPSA, MRL; any ω) may share a batch: each has its own environment
    and shaping wrapper."""
    if not isinstance(preset, ControlPreset):
        return None
    recipe = method(method_name).recipe(preset.env)
    return (preset.env, learner_config(preset, "explore" in recipe.upstream(preset))) if recipe.batched else None


def train_control(runs: list[SeedRun], checkpoints: list[Checkpoint | None],
                  reports: list[Report | None]) -> list[StageResult]:
    """The MLP DQN on a control task for each run's seed, shaped by its method's potential when it has one
    (from the run's preset and upstream), each continuing from its checkpoint and reporting to its report.
    One seed trains alone (:func:`train_dqn`); several (one :func:`batch_key`) train together, one batched
    update for all (:func:`train_dqn_batched`: bit for bit the same runs, at a fraction of the cost)."""
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    presets = [cast(ControlPreset, run.preset) for run in runs]  # batch_key: control tasks only
    configs = [learner_config(p, run.upstream.explored is not None) for run, p in zip(runs, presets)]
    cfg = configs[0]
    if any(c != cfg or p.env != presets[0].env for c, p in zip(configs, presets)):
        raise ValueError("seeds of one batch need one environment and one DQN configuration (batch_key)")
    potentials = []
    envs: list[gym.Env] = []
    replayed: list[Batch | None] = []
    sampled_shaping: list[SampledShaping | None] = []
    for run, preset in zip(runs, presets):
        shaper = method(run.method).recipe(preset.env).potential
        potential = resolve(shaper)(preset, run.upstream) if shaper else None
        shaping = preset.shaping
        env = make_env(preset.env, action_repeat=shaping.action_repeat)
        if potential is not None:
            env = PotentialShaping(env, potential, gamma=cfg.gamma, omega=shaping.omega, shape_on=shaping.shape_on,
                                   relabel=shaping.relabel)
        sampled_shaping.append(env.sampled_shaping if isinstance(env, PotentialShaping) and env.relabel else None)
        explored = run.upstream.explored
        replayed.append(exploration_replay(cast(PotentialShaping, env), explored)
                        if cfg.replay_exploration and explored is not None else None)
        envs.append(env)
        potentials.append(potential)
    # greedy evaluation episodes on the unshaped task, seeded apart from training (it changes no training step)
    eval_envs = [make_env(p.env, action_repeat=p.shaping.action_repeat) if cfg.eval_every else None for p in presets]
    ticks = [progress(report, f"{run.method} seed {run.seed}", cfg.episodes) for run, report in zip(runs, reports)]
    if len(runs) == 1:
        results = [train_dqn(envs[0], cfg, seed=runs[0].seed, on_episode=ticks[0], checkpoint=checkpoints[0],
                             eval_env=eval_envs[0], replayed=replayed[0], sampled_shaping=sampled_shaping[0])]
    else:
        def on_episode(i: int, done: int) -> None:
            tick = ticks[i]
            if tick is not None:
                tick(done)

        results = train_dqn_batched(envs, cfg, seeds=[run.seed for run in runs], on_episode=on_episode,
                                    checkpoints=checkpoints, eval_envs=eval_envs, replayed=replayed,
                                    sampled_shaping=sampled_shaping)
    share = (time.perf_counter() - t0) / len(runs)  # a batched seed's duration: its share of the batch
    batch = {"batch_seeds": len(runs)} if len(runs) > 1 else {}
    outs = [_dqn_result(result, (potential.summary() if potential else {}) | batch
                        | ({"replayed_steps": len(r.action)} if r is not None else {}))
            for result, potential, r in zip(results, potentials, replayed)]
    for out in outs:
        out.duration_s = share
    return outs


@_timed
def train_qlambda(preset: FlagPreset, seed: int, upstream: Upstream, report: Report | None) -> StageResult:
    """Watkins' Q(λ) on a Flag Collection map, unshaped or shaped by a solved AMDP (§3.3)."""
    env = make_env(preset.env, layout=preset.amdp.layout)
    if upstream.abstraction is not None:
        potential = abstraction_potential(upstream.abstraction, revise=False)
        env = PotentialShaping(env, potential, gamma=preset.qlambda.gamma, omega=preset.omega)
    label = f"qlambda {preset.amdp.abstraction}{preset.amdp.tile or ''} seed {seed}"
    result = qlambda(env, preset.qlambda, seed=seed, on_episode=progress(report, label, preset.qlambda.episodes))
    means = trailing_means(result.episode_return, 100)
    return StageResult(
        artifacts={"q_table.npz": npz_bytes(q=result.q)},
        metrics=long_metrics({"return": result.episode_return, "learner_return": result.learner_return,
                              "length": result.length, "time_s": result.time,
                              "env_steps": np.cumsum(result.length), "epsilon": result.epsilon}),
        summary={"episodes": preset.qlambda.episodes, "env_steps": int(result.length.sum()),
                 "train_seconds": float(result.time[-1]), "steps_per_s": float(result.length.sum() / result.time[-1]),
                 "best_mean_return_100": float(means.max()), "final_mean_return_100": float(means[-1])},
    )


@_timed
def train_sb3(preset: ControlPreset, seed: int, upstream: Upstream, report: Report | None) -> StageResult:
    """stable-baselines3's DQN at the preset's ``sb3`` values (rl-baselines3-zoo's where the zoo has the task):
    unshaped, or, where the chain solved an AMDP, shaped by UPSA's potential through
    :func:`abshape_cli.api.shaped` — the potential's γ checked against SB3's, the episode statistics recorded
    inside the shaping, so the returns logged are the task's own. A shaped learner trains under
    :func:`sb3_learner_config` (``sb3.exploration_in_budget``) and, under ``sb3.replay_exploration``, starts
    SB3's replay buffer with the exploration's steps (:func:`exploration_replay`)."""
    try:
        from stable_baselines3 import DQN
        from stable_baselines3.common.buffers import ReplayBuffer
        from stable_baselines3.common.callbacks import BaseCallback
        from stable_baselines3.common.utils import polyak_update
    except ImportError:
        raise AbshapeError("--method sb3dqn and sb3upsa train stable-baselines3's DQN, which is not installed: "
                           "pip install stable-baselines3") from None
    from abshape_cli.api import shaped

    torch.set_num_threads(1)
    potential = upsa_potential(preset, upstream) if upstream.abstraction is not None else None
    explored = upstream.explored if potential is not None else None
    spent = exploration_steps(upstream) if potential is not None else 0
    cfg = sb3_learner_config(preset.sb3, spent)
    env = make_env(preset.env)
    shaping = preset.shaping
    learner_env = (with_episode_statistics(env) if potential is None else
                   shaped(env, potential, gamma=cfg.gamma, omega=shaping.omega, shape_on=shaping.shape_on))
    replayed = (exploration_replay(cast(PotentialShaping, learner_env), explored)
                if cfg.replay_exploration and explored is not None else None)
    eval_env = make_env(preset.env)
    tick = progress(report, f"{'sb3upsa' if potential else 'sb3dqn'} seed {seed}", cfg.n_timesteps)
    episodes: dict[str, list[float]] = {"return": [], "length": [], "time_s": [], "eval_return": []}
    t0 = time.perf_counter()

    schedule = (sb3_replay_schedule(preset.sb3, len(replayed.action))
                if replayed is not None and cfg.replay_updates == "before" else [])

    class Record(BaseCallback):
        """Each episode's raw return and length (from the statistics inside the shaping), and every
        ``eval_every`` episodes the mean of ``eval_episodes`` greedy episodes on an unshaped copy; before the
        first step, the replayed steps' updates (``sb3.replay_updates = before``)."""

        def _on_training_start(self) -> None:  # after SB3's set-up of the run, before its first step
            model = cast(DQN, self.model)
            for k, updates in enumerate(schedule):
                if updates:
                    model.train(gradient_steps=updates, batch_size=cfg.batch_size)
                if k < len(schedule) - 1:  # SB3's target update (DQN._on_step)
                    polyak_update(model.q_net.parameters(), model.q_net_target.parameters(), model.tau)
                    polyak_update(model.batch_norm_stats, model.batch_norm_stats_target, 1.0)

        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                if "episode" not in info:
                    continue
                episodes["return"].append(float(info["episode"]["r"]))
                episodes["length"].append(float(info["episode"]["l"]))
                episodes["time_s"].append(time.perf_counter() - t0)
                done = len(episodes["return"])
                evaluated = np.nan
                if cfg.eval_every and done % cfg.eval_every == 0:
                    def act(obs) -> int:
                        return int(self.model.predict(obs, deterministic=True)[0])
                    evaluated = float(evaluate(act, eval_env, cfg.eval_episodes, eval_seed(seed, done)).mean())
                episodes["eval_return"].append(evaluated)
            if tick and (self.num_timesteps % 1000 == 0 or self.num_timesteps == cfg.n_timesteps):
                tick(self.num_timesteps)
            return True

    model = DQN("MlpPolicy", learner_env, learning_rate=cfg.learning_rate, batch_size=cfg.batch_size,
                buffer_size=cfg.buffer_size, learning_starts=cfg.learning_starts, gamma=cfg.gamma,
                target_update_interval=cfg.target_update_interval, train_freq=cfg.train_freq,
                gradient_steps=cfg.gradient_steps, exploration_fraction=cfg.exploration_fraction,
                exploration_initial_eps=cfg.exploration_initial_eps,
                exploration_final_eps=cfg.exploration_final_eps, policy_kwargs={"net_arch": list(cfg.net_arch)},
                seed=seed, device="cpu", verbose=0)
    if replayed is not None:  # terminal where the episode terminated; a time limit's last step bootstraps
        buffer = cast(ReplayBuffer, model.replay_buffer)  # made with the model
        for obs, action, reward, next_obs, terminated in zip(replayed.obs, replayed.action, replayed.reward,
                                                             replayed.next_obs, replayed.terminated):
            buffer.add(obs[None], next_obs[None], np.array([action]), np.array([reward]), np.array([terminated]),
                       [{}])
    model.learn(total_timesteps=cfg.n_timesteps, callback=Record())
    columns = {key: np.array(values) for key, values in episodes.items()}
    if not len(columns["return"]):
        raise AbshapeError(f"sb3.n_timesteps={cfg.n_timesteps} ended before the first episode; give more steps")
    means = trailing_means(columns["return"], 100)
    ran = columns["eval_return"][np.isfinite(columns["eval_return"])]
    seconds = time.perf_counter() - t0
    steps = float(columns["length"].sum())
    return StageResult(
        artifacts={"q_network.pt": torch_bytes(model.q_net.state_dict())},
        metrics=long_metrics({**columns, "env_steps": np.cumsum(columns["length"])}),
        summary={"episodes": len(columns["return"]), "env_steps": int(steps), "train_seconds": seconds,
                 "steps_per_s": steps / seconds, "best_mean_return_100": float(means.max()),
                 "final_mean_return_100": float(means[-1]),
                 **({"final_eval_return": float(ran[-1]), "best_eval_return": float(ran.max())} if len(ran) else {}),
                 **(potential.summary() if potential else {}),
                 **({"learner_timesteps": cfg.n_timesteps, "exploration_steps": spent}
                    if cfg != preset.sb3 else {}),
                 **({"replayed_steps": len(replayed.action), "replayed_updates": sum(schedule)}
                    if replayed is not None else {})},
    )


def _car_dqn(env, cfg: DQNConfig, seed: int, label: str, report: Report | None, checkpoint: Checkpoint | None, *,
             frames: bool, device: str) -> StageResult:
    torch.set_num_threads(1)
    result = train_dqn(env, cfg, seed=seed, frames=frames, device=device, checkpoint=checkpoint,
                       on_episode=progress(report, f"{label} seed {seed}", cfg.episodes))
    return _dqn_result(result, device=device)


@_timed
def train_abstract(preset: LPSAPreset, seed: int, upstream: Upstream, report: Report | None,
                   checkpoint: Checkpoint | None = None) -> StageResult:
    """Chapter 5's abstract agent: a DQN on the last 4 latent means (§5.11), on the CPU."""
    vae = upstream.need("vae")
    env = LatentObservations(make_env(preset.env), LatentEncoder(vae.weights, vae.latent))
    return _car_dqn(env, preset.abstract, seed, "abstract", report, checkpoint, frames=False, device="cpu")


@_timed
def train_cnn_dqn(preset: LPSAPreset, seed: int, upstream: Upstream, report: Report | None,
                  checkpoint: Checkpoint | None = None) -> StageResult:
    """Chapter 5's ground agent, unshaped: the CNN DQN on grey frame stacks (§5.12.1)."""
    env = ground_observations(make_env(preset.env))
    return _car_dqn(env, preset.ground, seed, "dqn", report, checkpoint, frames=True, device=preset.device)


@_timed
def train_lpsa(preset: LPSAPreset, seed: int, upstream: Upstream, report: Report | None,
               checkpoint: Checkpoint | None = None) -> StageResult:
    """LPSA (§5.12): the CNN DQN shaped by V(z) = max_a Q_abstract(z, a) over the VAE's latents."""
    vae, agent = upstream.need("vae"), upstream.need("abstract_agent")
    weights = [w.numpy() for w in agent.weights.values()]
    env = LatentShaping(make_env(preset.env), LatentEncoder(vae.weights, vae.latent), weights,
                        gamma=preset.ground.gamma, omega=preset.omega)
    return _car_dqn(ground_observations(env), preset.ground, seed, "lpsa", report, checkpoint, frames=True,
                    device=preset.device)


def compute_abstract_agent(preset: LPSAPreset, seed: int, upstream: Upstream, report: Report | None,
                           stage_id: str) -> tuple[StageResult, Upstream]:
    """LPSA's first stage: the abstract agent, trained (or reused) before the shaped ground agent."""
    out = train_abstract(preset, seed, upstream, report)
    weights = torch.load(io.BytesIO(out.artifacts["q_network.pt"]))
    return out, dataclasses.replace(upstream, abstract_agent=AbstractAgent(stage_id, weights))



@_timed
def train_world_models(preset: LPSAPreset, seed: int, upstream: Upstream, report: Report | None,
                       checkpoint: Checkpoint | None = None, *,
                       executor: Callable[[], Executor] | None = None) -> StageResult:
    """World Models' C (§5.5.1, §5.13.1): CMA-ES over the linear controller on [z, h], on the real
    CarRacing without the early stop. Each episode is one task of ``executor`` (started on first use; none:
    here, one after another), with a stalled or lost episode run again once and then scored a failure.
    ``checkpoint``: the state to resume from, and where a generation's end is saved when one is due
    (:func:`controller_checkpoint`)."""
    cfg, vae, mdn = preset.controller, upstream.need("vae"), upstream.need("mdn")
    torch.set_num_threads(1)
    hidden = int(mdn.weights["lstm.weight_hh_l0"].shape[1])
    evaluate = EpisodeEvaluator(vae.weights, vae.latent, mdn.weights, env_id=preset.env, max_steps=cfg.max_steps)
    tick = progress(report, f"worldmodels seed {seed}", cfg.generations)

    def on_generation(generation, state) -> None:
        if tick:
            tick(generation.generation + 1)
        if checkpoint is not None and checkpoint.due():
            checkpoint.save(controller_checkpoint(generation.generation, cfg.generations, state()))

    resumed = checkpoint.state if checkpoint is not None else None
    tasks = TaskMap(executor, failed_episode, task_timeout_s=cfg.episode_timeout_s) if executor else None
    map_fn: MapFn = tasks or map
    try:
        result = train_controller(evaluate, controller_size(vae.latent, hidden), cfg, seed=seed, map_fn=map_fn,
                                  on_generation=on_generation, state=resumed["cma"] if resumed else None)
    except BaseException:
        if tasks:
            tasks.close(stop=True)
        raise
    if tasks:
        tasks.close()
    return _controller_result(result, vae.latent, hidden)


def controller_checkpoint(generation: int, generations: int, state: bytes) -> dict:
    """What a World Models run keeps at the end of ``generation`` (of ``generations``): a plain dict,
    ``cma`` the pickled run (the strategy with its generator, the best member, every generation's scores
    and returns), from which :func:`~abshape_cli.agents.world_models.train_controller` goes on exactly as
    if never stopped. Its progress, ``episode`` of ``episodes`` as every checkpoint says it, counts
    generations here."""
    return {"episode": generation + 1, "episodes": generations, "generation": generation, "cma": state}


def _controller_result(result: ControllerResult, latent: int, hidden: int) -> StageResult:
    g = result.generations
    returns = np.concatenate([np.concatenate([members.ravel(), mean])
                              for members, mean in zip(result.member_returns, result.mean_returns)])
    played = result.member_returns[0].size + result.mean_returns[0].size
    seconds = float(g.time[-1])
    return StageResult(
        artifacts={"controller.npz": npz_bytes(best=result.best, mean=result.mean, latent=np.array(latent),
                                               hidden=np.array(hidden)),
                   "cma_state.pkl": result.state},
        metrics=long_metrics({"return": returns, "generation": np.repeat(np.arange(len(g.best)), played),
                              "generation_best": g.best, "generation_mean": g.mean, "generation_cma_mean": g.cma_mean,
                              "generation_sigma": g.sigma, "generation_failures": g.failures,
                              "generation_episodes": g.episodes, "generation_env_steps": g.env_steps,
                              "generation_time_s": g.time}),
        summary={"generations": len(g.best), "episodes": int(g.episodes[-1]), "env_steps": int(g.env_steps[-1]),
                 "train_seconds": seconds, "steps_per_s": float(g.env_steps[-1] / seconds),
                 "episodes_per_s": float(g.episodes[-1] / seconds), "parameters": int(result.best.size),
                 "best_score": _finite(result.best_score), "first_generation_best": _finite(g.best[0]),
                 "final_generation_best": _finite(g.best[-1]), "first_cma_mean": _finite(g.cma_mean[0]),
                 "final_cma_mean": _finite(g.cma_mean[-1]), "failed_members": int(g.failures.sum())},
    )


def _finite(value: float) -> float | None:
    """A summary's number, or None where it is NaN (no CMA-mean episodes; every member failed)."""
    return float(value) if np.isfinite(value) else None
